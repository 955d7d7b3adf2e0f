"""The LAMMPS deck of a periodic chute (jaxchute/lammps.py, `jaxchute export-lammps`)."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

from jaxchute import contact, lammps, periodic_bed
from jaxchute.config import ConfigError, load_config

CONFIG = "configs/periodic.toml"
LMP = shutil.which("lmp")


@pytest.mark.parametrize("e", [0.3, 0.5, 0.9, 0.97])
def test_tsuji_restitution_gives_liggghts_damping(e):
    """LAMMPS's tsuji damping alpha(e_L) sqrt(m* 4/3 E* a) at the deck's e_L is LIGGGHTS's
    2 sqrt(5/6) |beta(e)| sqrt(m* 2 E* a), for any m*, E*, a (the bisection is exact to 1e-15;
    the engine's beta is computed in the default float32: 1e-6)."""
    e_l = lammps.tsuji_restitution(e)
    m, E, a = 1.3e-5, 2.9e6, 4e-5
    lammps_damping = lammps.tsuji_alpha(e_l) * math.sqrt(m * 4 / 3 * E * a)
    beta = float(contact.damping_beta(e))  # the engine's, float32 here: rel=1e-6
    liggghts_damping = 2 * math.sqrt(5 / 6) * abs(beta) * math.sqrt(m * 2 * E * a)
    assert lammps_damping == pytest.approx(liggghts_damping, rel=1e-6)


def test_tangential_damping_factor_is_liggghts_ratio():
    """x_t = gamma_t / gamma_n = sqrt(S_t / S_n) = sqrt(8 G* a / (2 E* a))."""
    E, nu = 5e6, 0.45
    g = contact.effective_shear_modulus(E, nu, E, nu)
    e = contact.effective_youngs_modulus(E, nu, E, nu)
    assert lammps.tangential_damping_factor(E, nu) == pytest.approx(math.sqrt(8 * g / (2 * e)), rel=1e-14)


def test_deck_and_data(tmp_path):
    cfg = load_config(CONFIG, ["periodic.n_particles=150"])
    bed = periodic_bed.inflow(cfg, 0)
    deck = lammps.write_deck(cfg, bed, tmp_path, 100, dump_every=50).read_text()
    assert "boundary p f p" in deck and "pair_style granular" in deck and "run 100" in deck
    e_l = lammps.tsuji_restitution(cfg.material.restitution)
    assert f"hertz/material 5000000 {e_l:.10g} 0.45 tangential mindlin NULL" in deck
    data = (tmp_path / "data.periodic").read_text().splitlines()
    assert f"{len(bed)} atoms" in data and "3 atom types" in data
    atoms = data[data.index("Atoms # sphere") + 2 : data.index("Velocities") - 1]
    types = np.array([int(row.split()[1]) for row in atoms])
    assert np.sum(types == 3) == periodic_bed.n_base(cfg) and np.all(types[: periodic_bed.n_base(cfg)] == 3)


def test_export_refusals():
    with pytest.raises(ConfigError, match="periodic.enabled = false"):
        lammps.check_exportable(load_config(None))
    with pytest.raises(ConfigError, match=r"wall\.youngs_modulus"):
        lammps.check_exportable(load_config(CONFIG, ["wall.youngs_modulus=1e7"]))


def test_export_lammps_command(tmp_path):
    out = tmp_path / "deck"
    cmd = [sys.executable, "-m", "jaxchute", "export-lammps", CONFIG, "--out", str(out)]
    done = subprocess.run(cmd + ["--set", "periodic.n_particles=150"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert (out / "in.periodic").is_file() and "lmp -in in.periodic" in done.stdout
    bad = subprocess.run(cmd + ["--start", str(tmp_path / "none.h5")], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "--start" in bad.stderr and "no such file" in bad.stderr


@pytest.mark.skipif(LMP is None, reason="LAMMPS (lmp) is not installed")
def test_lammps_runs_the_deck(tmp_path):
    """LAMMPS reads the deck and runs it: every sphere is still there, the base has not moved."""
    cfg = load_config(CONFIG, ["periodic.n_particles=150"])
    bed = periodic_bed.inflow(cfg, 0)
    lammps.write_deck(cfg, bed, tmp_path, 200, dump_every=200)
    done = subprocess.run(
        [LMP, "-in", "in.periodic", "-log", "log.lammps"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stdout[-2000:]
    seconds, steps, atoms = lammps.loop_time(done.stdout)
    assert steps == 200 and atoms == len(bed)
    last = lammps.read_dump(tmp_path / "dump.periodic")[-1]
    assert last["step"] == 200 and len(last["id"]) == cfg.periodic.n_particles
    # the flowing spheres fell under gravity from rest: v_y = -g cos(theta) t before any contact
    t = 200 * cfg.run.dt
    assert np.median(last["velocity"][:, 1]) == pytest.approx(-9.81 * math.cos(math.radians(24)) * t, rel=1e-6)
