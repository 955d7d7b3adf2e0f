"""export-liggghts of a config with [fill]: insert/pack of the fill's region, the settle until
the kinetic energy per particle is below fill.settle_ke (or for fill.settle_max_time), and the run
proper and the meshes' motions timed from the settle's end, as jaxchute's. The decks that run in
LIGGGHTS (a few seconds each) are skipped where `liggghts` is not on PATH."""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from jaxchute.cli import main
from jaxchute.config import load_config
from jaxchute.liggghts import read_thermo, write_deck
from jaxchute.packing import count

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DRUM_BOX = [  # 60 beads in a box in the drum's lower half (the drum: radius 25 mm, 0 <= z <= 20 mm)
    "fill.enabled=true",
    "fill.n_particles=60",
    "fill.lower=[-0.012, -0.02, 0.002]",
    "fill.upper=[0.012, -0.004, 0.018]",
]


def drum(overrides=(), start=None):
    """configs/drum.toml with `overrides`, its meshes starting to turn at `start` s (default 0.8)."""
    cfg = load_config(CONFIGS / "drum.toml", list(overrides))
    if start is None:
        return cfg
    return dataclasses.replace(cfg, mesh_motion=tuple(dataclasses.replace(m, start=start) for m in cfg.mesh_motion))


def test_fill_deck_inserts_the_region_and_settles_before_the_run(tmp_path):
    cfg = drum([*DRUM_BOX, "fill.settle_ke=2e-9", "fill.settle_max_time=0.3"])
    deck = write_deck(cfg, 0.0, 0, tmp_path / "box").read_text()
    assert "region fillR block -0.012 0.012 -0.02 -0.004 0.002 0.018 units box" in deck
    assert re.search(
        r"fix ins all insert/pack seed \d+ distributiontemplate pdd insert_every once overlapcheck yes all_in yes &\n"
        r"    vel constant 0.0 0.0 0.0 region fillR particles_in_region 60\n",
        deck,
    )
    assert "all insert/stream" not in deck and "ins_dump.txt id" not in deck
    settle_steps = round(0.3 / cfg.run.dt)
    assert f"variable settled equal (v_keatom<2e-09)||(step>={settle_steps})" in deck
    assert "thermo_style    custom step atoms ke\nthermo_modify   lost ignore norm yes\n" in deck
    # the settle comes before the run proper's loop; the run proper's length and time count from its end
    assert deck.index("label settleloop") < deck.index("label runloop")
    assert f"variable nstepmax equal round(${{TMAX}}/{cfg.run.dt!r})+${{nfill}}" in deck
    assert "variable time   equal step*dt-v_tfill" in deck
    # the meshes turn from mesh_motion.start after the settle's end
    omega = 2 * math.pi * 20.0 / 60.0
    assert f"variable omega_mesh0_drum_shell equal v_filled*(step*dt-v_tfill>=0.8)*{omega!r}" in deck
    assert deck.index("variable filled equal 0") < deck.index("variable omega_mesh0_drum_shell")

    # a solid fraction in a cylinder along y: volumefraction_region, the cylinder's axis ends
    cyl = drum(
        [
            "fill.enabled=true",
            'fill.region="cylinder"',
            'fill.axis="y"',
            "fill.centre=[0.0, -0.01, 0.01]",
            "fill.radius=0.008",
            "fill.length=0.012",
            "fill.solid_fraction=0.2",
        ]
    )
    deck = write_deck(cyl, 0.0, 0, tmp_path / "cylinder").read_text()
    assert "region fillR cylinder y 0.0 0.01 0.008 -0.016 -0.004 units box" in deck
    assert "region fillR particles_in_region" not in deck and "region fillR volumefraction_region 0.2\n" in deck


def test_fill_deck_times_a_plug_removal_from_the_settle(tmp_path):
    """The hopper's plug is removed at remove_at after the settle's end (its step plus the settle's)."""
    hopper = load_config(
        CONFIGS / "hopper.toml",
        [
            "fill.enabled=true",
            'fill.region="cylinder"',
            "fill.centre=[0.0, 0.0, 0.03]",
            "fill.radius=0.025",
            "fill.length=0.05",
            "fill.n_particles=500",
        ],
    )
    deck = write_deck(hopper, 90.0, 0, tmp_path).read_text()
    step = round(1.0 / hopper.run.dt)
    assert f"variable nremove{step} equal {step}+${{nfill}}\nrun ${{nremove{step}}} upto\nunfix walls\n" in deck


def test_cli_exports_a_fill(tmp_path, capsys):
    out = tmp_path / "deck"
    assert (
        main(
            [
                "export-liggghts",
                str(CONFIGS / "drum.toml"),
                *(a for o in DRUM_BOX for a in ("--set", o)),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "insert/pack" in (out / "in.chute").read_text()


needs_liggghts = pytest.mark.skipif(shutil.which("liggghts") is None, reason="liggghts is not on PATH")


def run_liggghts(deck: Path, tmax: float) -> str:
    """LIGGGHTS's screen output of the deck run to TMAX = tmax s after the settle."""
    proc = subprocess.run(
        ["liggghts", "-in", deck.name, "-var", "TMAX", repr(tmax), "-echo", "none", "-nocite"],
        cwd=deck.parent,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0 and "ERROR" not in proc.stdout, proc.stdout[-2000:]
    return proc.stdout


@needs_liggghts
def test_fill_deck_runs_in_liggghts(tmp_path):
    """A settle that reaches settle_ke ends at the first check (2000 steps: beads falling from rest
    for 0.02 s have a kinetic energy per particle near 1e-7 J, below 1e-3); one that does not ends
    at settle_max_time. The run proper then runs TMAX from the settle's end, its thermo time from
    0, the drum turning from mesh_motion.start after it (its omega printed at the end)."""
    dt = drum().run.dt
    for settle_ke, max_time, settled_steps in ((1e-3, 0.1, 2000), (1e-30, 0.005, round(0.005 / dt))):
        cfg = drum([*DRUM_BOX, f"fill.settle_ke={settle_ke}", f"fill.settle_max_time={max_time}"], start=0.001)
        deck = write_deck(cfg, 0.0, 0, tmp_path / f"ke{settle_ke:g}")
        deck.write_text(deck.read_text() + 'print "OMEGA ${omega_mesh0_drum_shell}"\n')
        screen = run_liggghts(deck, 0.002)
        assert "inserted 60 particle templates" in screen
        assert re.search(rf"SETTLED t=\S+ steps={settled_steps} atoms=60 ", screen)
        series = read_thermo(deck.parent / "log.liggghts")
        assert series["step"][0] == settled_steps and series["time"][0] == 0.0
        assert series["step"][-1] == settled_steps + round(0.002 / dt) and series["n_in_chute"][-1] == 60
        omega = float(re.search(r"OMEGA (\S+)", screen).group(1))
        assert omega == pytest.approx(2 * math.pi * 20.0 / 60.0, rel=1e-12)


@needs_liggghts
def test_fill_deck_fills_the_solid_fraction_in_liggghts(tmp_path):
    """volumefraction_region: LIGGGHTS inserts as many beads as jaxchute's packing.count (the
    region's volume times the fraction over the mixture's mean volume), within 3 % (its region
    volume is a Monte Carlo estimate; its mean volume that of its size classes)."""
    cfg = drum(
        [
            *DRUM_BOX[:1],
            "fill.solid_fraction=0.15",
            *DRUM_BOX[2:],
            "fill.settle_ke=1e-3",
            "fill.settle_max_time=0.02",
        ]
    )
    deck = write_deck(cfg, 0.0, 0, tmp_path)
    screen = run_liggghts(deck, 0.0)
    inserted = int(re.search(r"inserted (\d+) particle templates", screen).group(1))
    assert inserted == pytest.approx(count(cfg), rel=0.03)
