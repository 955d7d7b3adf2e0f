"""The periodic chute (jaxchute/periodic.py): its lists, base, collisions across the periodic
boundaries and a short run through the command line."""

from __future__ import annotations

import subprocess
import sys

import h5py
import jax.numpy as jnp
import numpy as np
import pytest

from jaxchute import driver, neighbors, periodic, periodic_bed, validation
from jaxchute.chunk import trajectory
from jaxchute.config import ConfigError, load_config
from jaxchute.insertion import Inflow
from jaxchute.model import FROZEN_MASS, build, case_inputs, make_particles

CONFIG = "configs/periodic.toml"
SPHERE = ['species=[{name = "sphere", diameter = 0.003, mass_fraction = 1.0}]']


def test_periodic_list_holds_every_nearest_image_pair():
    """The list of a box periodic along x and z holds exactly the pairs closer than the cutoff
    by their nearest images (brute force), each once, in canonical order."""
    rng = np.random.default_rng(1)
    grid = neighbors.Grid(np.array([-0.01, 0.0, 0.0]), np.array([0.02, 0.015, 0.03]), 0.004, 0.001, (True, False, True))
    n = 400
    position = grid.origin + rng.random((n, 3)) * grid.size
    fn = neighbors.neighbor_fn(grid)
    nbrs = neighbors.allocate(fn, grid, jnp.asarray(position), 20 * n, 200)
    assert not neighbors.overflowed(nbrs)
    idx = np.asarray(nbrs.idx)
    listed = {(int(i), int(j)) for i, j in idx.T if i < n}
    assert len(listed) == int(np.sum(idx[0] < n))  # each pair once
    gap = position[:, None] - position[None]
    for a in (0, 2):
        gap[..., a] -= grid.size[a] * np.round(gap[..., a] / grid.size[a])
    close = np.sum(gap**2, axis=-1) < grid.cutoff**2
    expected = {(i, j) for i, j in zip(*np.nonzero(np.triu(close, 1)))}
    across = {(i, j) for i, j in expected if np.any(np.abs(position[i] - position[j])[[0, 2]] > 2 * grid.cutoff)}
    assert across  # the check does see pairs across the boundaries
    assert listed == expected


def test_base_spheres_do_not_overlap_and_cover_the_floor():
    cfg = load_config(CONFIG)
    base = periodic_bed.base_positions(cfg, np.random.default_rng(0))
    p = cfg.periodic
    assert len(base) == periodic_bed.n_base(cfg)
    assert np.all(base[:, 1] == 0) and np.all(np.abs(base[:, 0]) <= p.width / 2) and np.all(base[:, 2] < p.length)
    gap = base[:, None] - base[None]
    gap[..., 0] -= p.width * np.round(gap[..., 0] / p.width)
    gap[..., 2] -= p.length * np.round(gap[..., 2] / p.length)
    dist = np.sqrt(np.sum(gap**2, axis=-1)) + np.eye(len(base))
    assert dist.min() >= p.base_diameter * (1 - 1e-12)
    coverage = len(base) * np.pi * p.base_diameter**2 / 4 / (p.width * p.length)
    assert coverage == pytest.approx(p.base_coverage, rel=0.01)  # rounding to whole spheres


def _collision(axis, across, v_rel=0.5):
    """Two 3 mm spheres colliding head-on along `axis` (0: x, 2: z), with their contact point on
    the periodic boundary (`across`) or in the middle of the box, high above the base, no
    gravity (float64): their restitution and velocities after every step."""
    two = ["periodic.n_particles=2", "periodic.base_coverage=0.01", "run.precision=float64", "run.record_every=1"]
    cfg = load_config(CONFIG, [*SPHERE, *two])
    model = build(cfg)
    base = periodic_bed.inflow(cfg, 0)
    r = validation.RADIUS
    gap = 0.000213  # m: 42.6 steps of approach, so that they never just touch at a step (a knife edge of rounding)
    half = r + gap / 2
    period = cfg.periodic.width if axis == 0 else cfg.periodic.length
    lo = -cfg.periodic.width / 2 if axis == 0 else 0.0
    a, b = np.array([0.0, 0.02, cfg.periodic.length / 2]), np.array([0.0, 0.02, cfg.periodic.length / 2])
    contact_at = lo if across else lo + period / 2
    a[axis], b[axis] = contact_at - half, contact_at + half
    a[axis] += period if across else 0.0  # its image in the box
    velocity = np.zeros((2, 3))
    velocity[0, axis], velocity[1, axis] = v_rel / 2, -v_rel / 2
    nb = model.domain.n_frozen
    inflow = Inflow(
        np.zeros(nb + 2, int),
        np.concatenate([base.diameter[:nb], [2 * r, 2 * r]]),
        np.zeros(nb + 2),
        np.concatenate([base.position[:nb], [a, b]]),
        np.concatenate([np.zeros((nb, 3)), velocity]),
    )
    inputs = case_inputs(model, 0.0)._replace(gravity=np.zeros(3))
    n_steps = int(round((3 * gap / v_rel + 0.002) / cfg.run.dt))
    (run,), _ = driver.run(model, [driver.Case(inputs, inflow)], observe=trajectory, last_step=n_steps)
    assert run.fault is None
    v = np.asarray(run.series["velocity"])[:, nb:]
    x = np.asarray(run.series["position"])[:, nb:]
    assert np.all((x[:, :, axis] >= lo) & (x[:, :, axis] < lo + period))  # wrapped into the box
    return (v[-1, 1, axis] - v[-1, 0, axis]) / v_rel, v


@pytest.mark.parametrize("axis", [0, 2])
def test_collision_across_a_periodic_boundary_is_the_collision_inside_the_box(axis):
    """Nearest images make the boundary invisible: the collision through it has the restitution
    of the same collision in the middle of the box to round-off (float64: positions near the
    boundary round differently, ~1e-16 m; 1e-9 keeps a wide margin and sees any missed step of
    contact, which costs ~1e-6), that of the theory to the validation's tolerance, and conserves
    momentum."""
    across, v = _collision(axis, across=True)
    inside, _ = _collision(axis, across=False)
    assert across == pytest.approx(inside, rel=1e-9)
    assert across == pytest.approx(0.9, rel=validation.TOLERANCES["restitution_vs_theory"])
    assert np.max(np.abs(v[:, 0] + v[:, 1])) < 1e-12


def test_periodic_config_errors():
    with pytest.raises(ConfigError, match=r"periodic\.width = 0\.005 m is shorter than three"):
        load_config(CONFIG, ["periodic.width=0.005"])
    with pytest.raises(ConfigError, match="periodic.enabled = true with collection.enabled = true"):
        load_config(CONFIG, ["collection.enabled=true"])
    with pytest.raises(ConfigError, match=r"periodic\.base_coverage"):
        load_config(CONFIG, ["periodic.base_coverage=0.6"])


def test_periodic_run_writes_profiles(tmp_path):
    """A short run through `jaxchute run`: /periodic holds the series and profiles, which add up
    (every flowing particle in one bin; the flux is the bins' momentum over the period)."""
    out = tmp_path / "p.h5"
    cmd = [sys.executable, "-m", "jaxchute", "run", CONFIG, "--out", str(out)]
    cmd += ["--set", "periodic.n_particles=150", "--set", "run.t_end=0.02", "--set", "run.record_every=200"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "periodic chute at 24 deg" in done.stdout
    cfg = load_config(CONFIG, ["periodic.n_particles=150"])
    with h5py.File(out) as f:
        g = f["periodic"]
        assert g.attrs["n_particles"] == 150 and g.attrs["completed"]
        series, profiles, steady = g["series"], g["profiles"], g["steady"]
        assert series["time"].shape == (10,)
        assert profiles["solid_fraction"].shape == (10, periodic.n_bins(cfg))
        assert profiles["concentration"].shape == (10, periodic.n_bins(cfg), 2)
        assert steady["velocity"].shape == (periodic.n_bins(cfg), 3)
        # total solid volume in the bins: every flowing particle once
        bin_volume = cfg.periodic.profile_bin * cfg.periodic.width * cfg.periodic.length
        volume = np.sum(profiles["solid_fraction"][-1]) * bin_volume
        diameters = periodic_bed.inflow(cfg, 0).diameter[periodic_bed.n_base(cfg) :]
        assert volume == pytest.approx(np.sum(np.pi / 6 * diameters**3), rel=1e-5)  # float32 sums
        assert np.all(series["velocity_mean"][-1][1] < 0)  # the bed is falling onto the base


def test_periodic_model_is_frozen_on_the_base():
    cfg = load_config(CONFIG, ["periodic.n_particles=150"])
    model = build(cfg)
    assert model.n == 150 + periodic_bed.n_base(cfg) and model.domain.n_frozen == periodic_bed.n_base(cfg)
    assert model.domain.grid.periodic == (True, False, True)
    particles = make_particles(model, periodic_bed.inflow(cfg, 0))
    mass = np.asarray(particles.mass)
    own = cfg.material.density * np.pi / 6 * cfg.periodic.base_diameter**3
    assert mass[: model.domain.n_frozen] == pytest.approx(FROZEN_MASS * own, rel=1e-6)  # float32
    assert np.all(mass[model.domain.n_frozen :] < 1e-3)
