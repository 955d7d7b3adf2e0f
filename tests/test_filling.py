"""Filling ([fill]): the packing (packing.py), the settle and its saved state (filling.py), the
run that goes on from it, and their bad inputs."""

import math
from pathlib import Path

import numpy as np
import pytest
import stl

from jaxchute import driver, filling, packing
from jaxchute.cli import main
from jaxchute.config import ConfigError, load_config
from jaxchute.engine import case_config
from jaxchute.model import build, case_inputs, resumed_state
from jaxchute.results import load_results
from jaxchute.room import Capacities

SMALL = str(Path(__file__).resolve().parents[1] / "configs" / "small.toml")
W, H = 0.016, 0.04  # m: the test box's floor (x, z) and height (y)


def box_stl(path, lower, upper):
    """A closed box [lower, upper] (m) as 12 triangles in an STL file (numpy-stl)."""
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    corner = np.array([[(lo, hi)[(k >> a) & 1][a] for a in range(3)] for k in range(8)])
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1)]
    faces += [(2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    box = stl.mesh.Mesh(np.zeros(len(faces), dtype=stl.mesh.Mesh.dtype))
    for k, f in enumerate(faces):
        box.vectors[k] = corner[list(f)]
    box.save(str(path))
    return path


def fill_overrides(mesh):
    """200 beads of the paper mixture filling the whole of a closed mesh box, gravity along -y
    (angle 0), float64. The restitution is lowered to 0.5 so that the bed comes to rest within
    a fifth of a second; the packing fraction of a poured bed of frictional beads depends little
    on it."""
    return [
        'chute.walls="mesh"',
        f'chute.mesh=["{mesh}"]',
        "chute.angle_deg=0",
        "run.dt=2.5e-5",
        "run.t_end=0.05",
        'run.precision="float64"',
        "material.restitution=0.5",
        "wall.restitution=0.5",
        "fill.enabled=true",
        "fill.n_particles=200",
        f"fill.lower=[{-W / 2}, 0.0, 0.0]",
        f"fill.upper=[{W / 2}, {H}, {W}]",
        "fill.settle_ke=1e-10",
        "fill.settle_max_time=0.5",
    ]


def min_gap(position, radius):
    """The smallest surface gap (m) between any two spheres (negative: an overlap)."""
    d = np.linalg.norm(position[:, None] - position[None], axis=-1) - (radius[:, None] + radius[None])
    return float(np.min(d[np.triu_indices(len(radius), 1)]))


# ------------------------------------------------------------------------------ the packing


@pytest.mark.parametrize(
    "region",
    [
        ['fill.region="box"', "fill.lower=[-0.01, 0.0, 0.0]", "fill.upper=[0.01, 0.02, 0.03]"],
        ['fill.region="cylinder"', "fill.centre=[0.0, 0.01, 0.02]", 'fill.axis="x"', "fill.radius=0.01"]
        + ["fill.length=0.03"],
    ],
    ids=["box", "cylinder"],
)
def test_the_packing_reaches_its_fraction_without_overlap_inside_its_region(region):
    cfg = load_config(SMALL, ["fill.enabled=true", "fill.solid_fraction=0.3", *region])
    inflow = packing.packed_inflow(cfg)
    r = inflow.diameter / 2
    reg = packing.region_of(cfg.fill)
    # the count follows the expected mix; the fraction reached is the target within one bead's volume
    one_bead = 4 / 3 * math.pi * r.max() ** 3 / reg.volume
    assert abs(packing.solid_fraction(reg, r) - 0.3) < one_bead
    assert len(inflow) > 300 and min_gap(inflow.position, r) >= 0
    c = inflow.position
    if reg.kind == "box":
        assert np.all(c - r[:, None] >= reg.lower) and np.all(c + r[:, None] <= reg.upper)
    else:  # about the x axis through the centre
        d = c - reg.centre
        assert np.all(np.hypot(d[:, 1], d[:, 2]) + r <= reg.radius) and np.all(np.abs(d[:, 0]) + r <= reg.length / 2)
    # the species by their mass fractions (0.3 small, 0.7 large), within one bead of each
    mass = r**3
    large = inflow.species == 1
    assert abs(mass[large].sum() / mass.sum() - 0.7) < mass.max() / mass.sum()
    assert np.all(np.diff(inflow.diameter) <= 0)  # placed largest first, as insert/pack does
    assert np.all(inflow.velocity == 0) and np.all(inflow.release_time == 0)


def test_a_fraction_that_random_addition_cannot_reach_is_a_clear_error():
    with pytest.raises(
        ConfigError, match=r"fill\.solid_fraction = 0\.5 is out of range; allowed: 0 <= solid_fraction < 0\.38"
    ):
        load_config(SMALL, ["fill.enabled=true", "fill.solid_fraction=0.5"])
    # below RSA's 0.384 but above what it reaches in a region of a few beads' width (walls)
    cfg = load_config(SMALL, ["fill.enabled=true", "fill.solid_fraction=0.37", "fill.upper=[0.01, 0.02, 0.02]"])
    with pytest.raises(ConfigError, match=r"fill\.solid_fraction: random sequential addition jammed after \d+ of \d+"):
        packing.packed_inflow(cfg)


@pytest.mark.parametrize(
    "overrides, words",
    [
        (["fill.enabled=true"], "exactly one of them > 0"),
        (["fill.enabled=true", "fill.solid_fraction=0.2", "fill.n_particles=10"], "exactly one of them > 0"),
        (['fill.region="sphere"'], 'fill.region = "sphere" is out of range; allowed: region one of "box", "cylinder"'),
        (["fill.enabled=true", "fill.n_particles=10", "fill.upper=[0.01, 0.002, 0.02]"], "upper - lower > the largest"),
        (["fill.enabled=true", "fill.n_particles=10", 'fill.region="cylinder"', "fill.radius=0.001"], "2 radius"),
        (["fill.enabled=true", "fill.n_particles=10", "periodic.enabled=true"], "periodic.enabled = true"),
        (['fill.axis="w"'], "fill.axis"),
        (["fill.settle_ke=0"], "fill.settle_ke = 0 is out of range"),
        (["fill.enabled=true", "fill.n_particles=10", "fill.settle_max_time=1e6"], "fewer than 2147483648 steps"),
    ],
)
def test_bad_fill_keys_are_one_line_naming_the_key(overrides, words):
    with pytest.raises(ConfigError) as e:
        load_config(SMALL, overrides)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_bad_fill_input_on_the_command_line_exits_2_with_one_line(tmp_path, capsys):
    assert main(["fill", SMALL, "--out", str(tmp_path / "s.h5")]) == 2  # no [fill]
    assert main(["fill", SMALL, "--set", "fill.enabled=true", "--out", str(tmp_path / "s.h5")]) == 2
    assert (
        main(
            [
                "optimise",
                SMALL,
                "--set",
                "fill.enabled=true",
                "--set",
                "fill.n_particles=5",
                "--out",
                str(tmp_path / "o.h5"),
            ]
        )
        == 2
    )
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith("jaxchute: error: fill.") for line in lines)
    assert "nothing to fill" in lines[0] and "optimise does not fill yet" in lines[2]


# ------------------------------------------------------------------------------ the settle


@pytest.fixture(scope="module")
def settled(tmp_path_factory):
    """(config, Settled, state file) of the test box's fill, settled once for the module."""
    folder = tmp_path_factory.mktemp("fill")
    mesh = box_stl(folder / "box.stl", (-W / 2, 0.0, 0.0), (W / 2, H, W))
    cfg = case_config(load_config(SMALL, [*fill_overrides(mesh), f'fill.state="{folder / "settled.h5"}"']), 0.0, 0)
    s = filling.settle(cfg)
    path = filling.write_state(cfg.fill.state, s, cfg, "test")
    return cfg, s, path


def core_solid_fraction(position, radius, lower, upper, rng, n=100_000):
    """The solid fraction of the box [lower, upper] (m): the share of n random points inside a sphere."""
    points = rng.uniform(lower, upper, (n, 3))
    inside = np.zeros(n, bool)
    for c, r in zip(position, radius):
        inside |= np.sum((points - c) ** 2, axis=1) < r**2
    return float(inside.mean())


def test_the_settled_bed_rests_as_deep_as_its_mass_at_a_random_packing(settled):
    """At rest: the mean kinetic energy per bead below fill.settle_ke (an rms speed of 3 mm/s).
    The bed's core (a largest diameter clear of the walls, the floor and its top) packs between
    random loose packing of frictional spheres (0.55, Onoda & Liniger 1990) and random close
    packing (0.64, Scott & Kilgour 1969); a 2:3 mm mixture packs no denser than 0.65, and 100000
    points give the fraction to +-0.002. Mass conservation: a bed of uniform fraction phi and
    height h has its beads' volume-weighted mean height at h / 2 and holds V = phi A h; the
    measured h = 2 * mean height stands above V / (phi_core A) by the looser layers at the floor,
    the side walls and the rough top, which together stay below one largest diameter."""
    cfg, s, _ = settled
    info = s.info
    assert info["at_rest"] and info["kinetic_energy"] < cfg.fill.settle_ke and info["n_lost"] == 0
    assert 0 < info["time_s"] < cfg.fill.settle_max_time
    p, r = s.inflow.position, s.inflow.diameter / 2
    volume = 4 / 3 * math.pi * np.sum(r**3)
    # no resting overlap deeper than Hertz's under the whole bed's weight on one contact of two
    # small beads (5.7e-5 m): a packing that overlapped or a bed that did not settle would
    weight = cfg.material.density * volume * 9.81
    e_star = cfg.material.youngs_modulus / (2 * (1 - cfg.material.poisson_ratio**2))
    hertz = (3 * weight / (4 * e_star * math.sqrt(r.min() / 2))) ** (2 / 3)
    assert min_gap(p, r) > -hertz
    d_large = 2 * r.max()
    height = 2 * np.sum(r**3 * p[:, 1]) / np.sum(r**3)
    lower = np.array([-W / 2, 0.0, 0.0]) + d_large
    upper = np.array([W / 2, height, W]) - d_large
    phi = core_solid_fraction(p, r, lower, upper, np.random.default_rng(0))
    assert 0.55 <= phi <= 0.64, phi
    uniform = volume / (phi * W * W)
    assert uniform <= height <= uniform + d_large, (height, uniform)
    assert np.all(p[:, 1] + r < 0.5 * H)  # fallen from the packed region, which filled the box


def test_the_saved_state_reloads_and_a_run_from_it_goes_on_as_the_settle_would(settled):
    """The state file gives back every array of the settled state bit for bit; a run from it
    (the run proper, at t = 0) starts at the settled places and takes the steps the settle would
    have taken next: the same bits as one uninterrupted run of the settle's steps and more."""
    cfg, s, path = settled
    back = filling.read_state(path, cfg)
    assert back.info == s.info and np.array_equal(back.inflow.diameter, s.inflow.diameter)
    for k in ("position", "velocity", "spin", "force", "torque", "status", "facets", "pairs"):
        assert np.array_equal(back.start[k], s.start[k]), k
    assert np.array_equal(back.start["pair"]["history"], s.start["pair"]["history"])
    assert np.array_equal(back.start["wall"]["history"], s.start["wall"]["history"])
    assert s.start["pairs"].shape[1] > len(s.inflow)  # the open contacts of a resting bed are carried

    model = build(cfg)
    inputs = case_inputs(model, cfg.chute.angle_deg)
    room = Capacities.initial(model).holding(s.start["pairs"].shape[1], s.start["facets"].shape[1])
    _, state, _ = resumed_state(model, back.inflow, room, back.start)
    assert np.array_equal(np.asarray(state.position), s.start["position"]) and int(state.step) == 0

    k = 2000
    (from_file,), _ = driver.run(model, [driver.Case(inputs, back.inflow, start=back.start)], last_step=k)
    (in_memory,), _ = driver.run(model, [driver.Case(inputs, s.inflow, start=s.start)], last_step=k)
    (whole,), _ = driver.run(model, [driver.Case(inputs, packing.packed_inflow(cfg))], last_step=s.info["n_steps"] + k)
    for run in (in_memory, whole):
        assert np.array_equal(np.asarray(run.state.position), np.asarray(from_file.state.position))
        assert np.array_equal(np.asarray(run.state.wall["history"]), np.asarray(from_file.state.wall["history"]))


def test_a_state_file_gives_each_case_its_own_and_refuses_what_it_cannot_read(settled):
    cfg, s, path = settled
    found, read = filling.settled_state(cfg)
    assert read and np.array_equal(found.start["position"], s.start["position"])
    other = case_config(cfg, 0.0, 1)  # another seed: another packing, not in the file
    assert filling.read_state(path, other) is None
    assert list(filling.read_groups(path)) == [s.info["config_hash"]]
    bad = path.parent / "not_a_state.h5"
    bad.write_text("no")
    with pytest.raises(ConfigError, match=r"fill\.state = .*: not a settled state"):
        filling.read_state(bad, cfg)


def test_fill_run_and_sweep_from_the_state_file_on_the_command_line(settled, tmp_path, capsys):
    """`jaxchute fill` writes the settled state (here cut short by fill.settle_max_time); `run`
    with fill.state naming it starts from it, and for another seed settles that case and adds it
    to the file; a `sweep` of both then fills nothing and gives the runs' results."""
    cfg, _, _ = settled
    sets = [x for o in fill_overrides(cfg.chute.mesh[0]) + ["fill.settle_max_time=0.05"] for x in ("--set", o)]
    state = tmp_path / "settled.h5"
    assert main(["fill", SMALL, *sets, "--out", str(state)]) == 0
    out = capsys.readouterr().out
    assert "fill: 200 particles packed" in out and "NOT at rest at fill.settle_max_time = 0.05 s" in out
    sets += ["--set", f'fill.state="{state}"']
    assert main(["run", SMALL, *sets, "--out", str(tmp_path / "r0.h5")]) == 0
    assert f"0 deg seed 0: starts from the settled fill in {state}" in capsys.readouterr().err
    assert main(["run", SMALL, *sets, "--seed", "1", "--out", str(tmp_path / "r1.h5")]) == 0
    assert "0 deg seed 1: fill: 200 particles packed" in capsys.readouterr().err
    assert len(filling.read_groups(state)) == 2  # seed 0's kept, seed 1's added
    assert main(["sweep", SMALL, *sets, "--angles", "0", "--seeds", "0,1", "--out", str(tmp_path / "sw.h5")]) == 0
    err = capsys.readouterr().err
    assert all(f"seed {k}: starts from the settled fill" in err for k in (0, 1))
    runs = [load_results(tmp_path / f"r{k}.h5").runs[0] for k in (0, 1)]
    for one, in_sweep in zip(runs, load_results(tmp_path / "sw.h5").runs):
        assert one.n_inserted == 200 and one.n_lost == 0 and one.n_exited == 0
        assert np.array_equal(one.series["velocity_mean"], in_sweep.series["velocity_mean"])
    assert not np.array_equal(runs[0].series["velocity_mean"], runs[1].series["velocity_mean"])


def test_a_run_from_a_fill_interrupted_and_resumed_equals_the_uninterrupted_one(settled, tmp_path, monkeypatch):
    """Ctrl-C after the first chunk of a run that started from the settled fill: `resume` (which
    takes the state from the checkpoint and the fill's particles from their packing) writes the
    results of the run that never stopped."""
    from jaxchute import checkpoint

    cfg, _, path = settled
    sets = [x for o in fill_overrides(cfg.chute.mesh[0]) + [f'fill.state="{path}"'] for x in ("--set", o)]
    sets += ["--set", "run.t_end=0.1"]  # two chunks
    monkeypatch.chdir(tmp_path)
    assert main(["run", SMALL, *sets, "--out", "whole.h5"]) == 0
    calls = {"n": 0}
    real = checkpoint.Checkpointer.due

    def due(self):
        calls["n"] += 1
        if calls["n"] == 2:  # the boundary after the first chunk
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(checkpoint.Checkpointer, "due", due)
    assert main(["run", SMALL, *sets, "--set", "run.checkpoint_every=1e-9", "--out", "cut.h5"]) == 130
    monkeypatch.setattr(checkpoint.Checkpointer, "due", real)
    assert main(["resume", "cut.h5.checkpoint"]) == 0
    whole, cut = (load_results(tmp_path / f).runs[0] for f in ("whole.h5", "cut.h5"))
    assert whole.series.keys() == cut.series.keys() and len(whole.series["time"]) == 20
    for key in whole.series:
        np.testing.assert_array_equal(whole.series[key], cut.series[key], err_msg=key)


def test_a_region_out_of_the_domain_is_refused(settled):
    cfg, _, _ = settled
    domain = build(cfg).domain
    filling.check_region(cfg, domain)  # the test box's own region is inside
    wide = load_config(SMALL, [*fill_overrides(cfg.chute.mesh[0]), "fill.lower=[-0.05, 0.0, 0.0]"])
    with pytest.raises(ConfigError, match=r"fill\.lower, fill\.upper: the region .* reaches out of the domain's box"):
        filling.check_region(wide, build(wide).domain)
