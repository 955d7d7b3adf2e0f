"""Whole runs on a small float64 case: particle accounting, determinism and seeds, the inflow,
interpolated exits, a fault that stops a run, and one compilation per case shape."""

import dataclasses
import gc
import math
import os
import re
import subprocess
import sys
import weakref
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxchute import driver, in_play
from jaxchute import engine as sim
from jaxchute.chunk import PROGRAMS
from jaxchute.config import ConfigError, load_config
from jaxchute.insertion import make_inflow
from jaxchute.model import build, case_inputs, initial_state
from jaxchute.room import Capacities
from jaxchute.state import EXITED, FLOWING
from jaxchute.step import advance

# The same case as tests/test_neighbors.py (one cached engine per pytest session): the small
# chute cut to 9 cm, 4000 steps of 2e-5 s; at 45 degrees about 20 of the 150 particles exit.
SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.toml"
OVERRIDES = ['run.precision="float64"', "run.dt=2e-5", "run.t_end=0.08", "run.record_every=500", "chute.length=0.09"]
COUNTS = ("n_inserted", "n_exited", "n_lost", "n_in_chute")


@pytest.fixture(scope="module")
def config():
    return load_config(SMALL, OVERRIDES)


@pytest.fixture(scope="module")
def runs(config):
    """Seed 0 at 45 degrees twice, then seed 1 at 60 degrees, all through `simulate`."""
    return {
        "a": sim.simulate(config, angle_deg=45.0, seed=0),
        "a again": sim.simulate(config, angle_deg=45.0, seed=0),
        "b": sim.simulate(config, angle_deg=60.0, seed=1),
    }


def _mass_balance(series):
    for key in COUNTS:
        assert key in series, key
    inserted, exited, lost, in_chute = (np.asarray(series[k]) for k in COUNTS)
    np.testing.assert_array_equal(inserted, exited + lost + in_chute)
    assert np.all(np.diff(inserted) >= 0) and np.all(np.diff(exited) >= 0) and np.all(np.diff(lost) >= 0)


# ---------------------------------------------------------------------------- accounting


@pytest.mark.parametrize("name", ["a", "b"])
def test_mass_balance_at_every_sample(runs, config, name):
    r = runs[name]
    series = r.series
    _mass_balance(series)
    n_samples = math.ceil(config.run.t_end / config.run.dt / config.run.record_every)
    assert len(series["time"]) >= n_samples
    np.testing.assert_allclose(series["time"], series["step"] * config.run.dt, rtol=1e-12)
    # the results are those of the last sample's state
    assert (r.n_inserted, r.n_exited, r.n_lost) == tuple(int(series[k][-1]) for k in COUNTS[:3])
    assert r.n_inserted == config.insertion.n_particles  # all in within ~0.03 s
    assert r.n_exited > 0 and len(r.exit_time) == r.n_exited
    assert r.completed == (series["n_in_chute"][-1] == 0)


def test_same_seed_gives_identical_numbers(runs):
    a, b = runs["a"], runs["a again"]
    for key in (
        "n_inserted",
        "n_exited",
        "n_lost",
        "segregation_intensity",
        "segregation_intensity_weighted",
        "segregation_noise_floor",
    ):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    for key in ("exit_time", "exit_species", "exit_velocity", "exit_release_time"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert a.series.keys() == b.series.keys()
    for key in a.series:
        np.testing.assert_array_equal(a.series[key], b.series[key], err_msg=key)


def test_different_seeds_differ(runs, config):
    inflow0, inflow1 = make_inflow(config, seed=0), make_inflow(config, seed=1)
    assert not np.array_equal(inflow0.release_time, inflow1.release_time)
    assert not np.array_equal(inflow0.position, inflow1.position)
    b = runs["b"]
    assert b.seed == 1 and b.angle_deg == 60.0
    # seed 1's run released seed 1's particles: every exit's release time is one of seed 1's
    assert b.n_exited > 0
    assert np.all(np.isin(b.exit_release_time, inflow1.release_time))
    assert not np.all(np.isin(b.exit_release_time, inflow0.release_time))
    assert not np.array_equal(runs["a"].exit_time[:5], b.exit_time[:5])


def test_a_run_compiles_once_per_subset_size(runs, config):
    """Seed and angle are data: the runs at another seed and angle use the same Model and reuse
    its compiled chunks, one per subset size of particles in play (in_play.sizes) that the runs
    needed."""
    model = build(config)
    assert model is build(
        dataclasses.replace(
            config,
            chute=dataclasses.replace(config.chute, angle_deg=60.0),
            insertion=dataclasses.replace(config.insertion, seed=1),
        )
    )
    compiled = PROGRAMS.programs(model)
    assert compiled, "the runs compiled no chunk"
    assert {size for size, *_ in compiled} <= set(in_play.sizes(model.n))
    assert all(chunk._cache_size() == 1 for chunk in compiled.values())


def test_a_dropped_model_takes_its_programs_with_it(config):
    """The process's programs do not keep a model alive: its compiled chunks close over it, and
    on a CPU each holds memory maps (a process keeping every model it ran reached the kernel's
    limit of 65530 maps and crashed in XLA)."""
    model = dataclasses.replace(build(config))  # a Model of its own, outside build's cache
    case = driver.Case(case_inputs(model, 45.0), make_inflow(config, seed=0), "45 deg")
    (run,), _ = driver.run(model, [case], last_step=1000)
    assert run.fault is None and PROGRAMS.programs(model), "the run compiled no chunk"
    dropped = weakref.ref(model)
    del model, case, run
    gc.collect()
    assert dropped() is None, "a dropped Model is still alive"


def test_importing_jaxchute_changes_no_jax_setting():
    """Only jaxchute.configure() (the command line calls it) switches on float64 and the cache."""
    code = (
        "import jax, jaxchute, jaxchute.engine, jaxchute.sweep, jaxchute.gradients, jaxchute.estimators; "
        "print(jax.config.jax_enable_x64, jax.config.jax_compilation_cache_dir)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.stdout.split() == ["False", "None"], out.stdout


@pytest.mark.slow
def test_compiled_chunks_are_kept_on_disk(tmp_path):
    """A run writes its compiled chunks to $JAXCHUTE_CACHE_DIR, so a later process loads them;
    an empty JAXCHUTE_CACHE_DIR writes nothing (not even under the default ~/.cache)."""
    code = (
        "import sys, jaxchute; jaxchute.configure(); from jaxchute.config import load_config; "
        "jaxchute.simulate(load_config(sys.argv[1], sys.argv[2:]))"
    )
    argv = [sys.executable, "-c", code, str(SMALL), *OVERRIDES, "run.t_end=0.01"]
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(JAXCHUTE_CACHE_DIR=str(tmp_path / "xla"), JAX_PLATFORMS="cpu")
    cwd = Path(__file__).resolve().parents[1]
    subprocess.run(argv, env=env, check=True, capture_output=True, cwd=cwd)
    assert any(p.name.startswith("jit_") for p in (tmp_path / "xla").rglob("*"))
    env.update(JAXCHUTE_CACHE_DIR="", HOME=str(tmp_path / "home"))
    subprocess.run(argv, env=env, check=True, capture_output=True, cwd=cwd)
    assert not (tmp_path / "home").exists()


# ---------------------------------------------------------------------------- the inflow


@pytest.fixture(scope="module")
def paper():
    """The paper case with the column inflow (the stream's tests: tests/test_insertion.py)."""
    return load_config(None, ['insertion.mode="column"'])


@pytest.fixture(scope="module")
def paper_inflow(paper):
    assert paper.insertion.n_particles == 2000
    return make_inflow(paper, seed=0)


def test_inflow_honours_the_mass_fractions(paper, paper_inflow):
    inflow = paper_inflow
    assert len(inflow) == 2000
    diameters = np.array([s.diameter for s in paper.species])
    np.testing.assert_array_equal(inflow.diameter, diameters[inflow.species])
    mass = paper.material.density * np.pi / 6 * diameters**3  # one particle, by species
    by_species = np.bincount(inflow.species, minlength=len(diameters)) * mass
    fractions = np.array([s.mass_fraction for s in paper.species])
    assert np.all(np.abs(by_species - fractions * by_species.sum()) <= mass.max())


def test_inflow_column_has_no_overlaps(paper, paper_inflow):
    inflow = paper_inflow
    ins = paper.insertion
    assert np.all(np.diff(inflow.release_time) >= 0) and inflow.release_time[0] > 0
    np.testing.assert_allclose(inflow.position[:, 2], paper.chute.insertion_z)
    np.testing.assert_allclose(inflow.velocity, np.broadcast_to(ins.velocity, inflow.velocity.shape))
    start = inflow.position - inflow.release_time[:, None] * inflow.velocity  # where each is at t = 0
    radius = inflow.diameter / 2
    assert np.all(start[:, 2] <= paper.chute.insertion_z - radius + 1e-12)
    assert np.all(start[:, 0] - radius >= ins.face_x[0] - 1e-12) and np.all(
        start[:, 0] + radius <= ins.face_x[1] + 1e-12
    )
    assert np.all(start[:, 1] - radius >= ins.face_y[0] - 1e-12) and np.all(
        start[:, 1] + radius <= ins.face_y[1] + 1e-12
    )
    below_rim = start[:, 1] < 0
    assert np.all(np.hypot(start[below_rim, 0], start[below_rim, 1]) + radius[below_rim] <= paper.chute.radius + 1e-12)
    closest = np.inf
    for lo in range(0, len(start), 250):  # all pairs, in blocks
        d = np.linalg.norm(start[lo : lo + 250, None, :] - start[None, :, :], axis=-1)
        gap = d - radius[lo : lo + 250, None] - radius[None, :]
        gap[np.arange(len(gap)), np.arange(lo, lo + len(gap))] = np.inf
        closest = min(closest, gap.min())
    assert closest >= 0.0


def test_inflow_mean_mass_rate(paper, paper_inflow):
    inflow = paper_inflow
    mass = paper.material.density * np.pi / 6 * inflow.diameter**3
    rate = paper.insertion.mass_rate
    # the whole stream passes the face in one column's crossing time
    assert mass.sum() / inflow.release_time[-1] == pytest.approx(rate, rel=0.05)
    # and steadily: the slope of the mass released so far over the middle 80 % of the stream
    t, released = inflow.release_time, np.cumsum(mass)
    middle = (t > np.quantile(t, 0.1)) & (t < np.quantile(t, 0.9))
    assert np.polyfit(t[middle], released[middle], 1)[0] == pytest.approx(rate, rel=0.05)


def test_a_face_too_small_for_the_mass_rate_is_a_config_error():
    # caught when the config is loaded, before anything is simulated (or jax imported)
    with pytest.raises(ConfigError) as e:
        load_config(None, ["insertion.face_x=[-0.005,0.005]"])
    assert "insertion.face_x" in str(e.value) and "insertion.mass_rate" in str(e.value)
    assert "0.1" in str(e.value)


# ---------------------------------------------------------------------------- exits


def test_exit_times_are_interpolated_within_the_step(runs, config):
    r = runs["a"]
    dt = config.run.dt
    t = r.exit_time
    assert np.all(np.isfinite(t)) and np.all(np.diff(t) >= 0)
    assert np.all(t > r.exit_release_time)
    steps = t / dt
    assert np.all(np.abs(steps - np.round(steps)) > 1e-6), "exit times on the dt grid: not interpolated"
    # A particle marked at step s has exit_time in ((s - 1) dt, s dt]: so by each sample, the exits
    # with exit_time <= the sample's time are exactly those counted as exited then.
    series = r.series
    for time, n_exited in zip(series["time"], series["n_exited"]):
        assert np.sum(t <= time + 1e-12) == n_exited
    assert np.all(r.exit_velocity[:, 2] > 0), "an exit speed is not downstream"
    assert np.all(np.isfinite(r.exit_velocity))


def test_advance_interpolates_the_crossing(config):
    model = build(config)
    particles, state, _ = initial_state(model, make_inflow(config, seed=0), Capacities.initial(model))
    dt, length = config.run.dt, config.chute.length
    v = np.array([0.1, -0.2, 1.5])
    position = np.asarray(state.position).copy()
    velocity = np.asarray(state.velocity).copy()
    status = np.asarray(state.status).copy()
    position[0] = [0.0, -0.02, length - 0.3 * dt * v[2]]  # crosses 0.3 of the way into the step
    position[1] = [0.0, -0.02, length - 1.2 * dt * v[2]]  # crosses in the next step
    velocity[:2] = v
    status[:2] = FLOWING
    f = lambda a: jnp.asarray(a, model.dtype)  # noqa: E731
    state = state.set(
        position=f(position), velocity=f(velocity), status=jnp.asarray(status), step=jnp.asarray(7, jnp.int32)
    )
    one = advance(state, particles, model)
    assert int(one.status[0]) == EXITED and int(one.status[1]) == FLOWING
    assert float(one.exit_time[0]) == pytest.approx(7.3 * dt, rel=1e-9)
    assert 7 * dt < float(one.exit_time[0]) <= int(one.step) * dt
    np.testing.assert_allclose(np.asarray(one.exit_velocity[0]), v)
    np.testing.assert_allclose(np.asarray(one.position[0]), np.asarray(particles.parking[0]))
    two = advance(one, particles, model)
    assert int(two.status[1]) == EXITED
    assert float(two.exit_time[1]) == pytest.approx(8.2 * dt, rel=1e-9)
    assert float(two.exit_time[0]) == float(one.exit_time[0])  # set once


# ---------------------------------------------------------------------------- a fault


@pytest.mark.slow
def test_a_fault_stops_the_run_and_keeps_what_came_before(config):
    # 0.7 m/s: more than twice the insertion speed, reached ~0.055 s after the first release
    # (the fall to the floor), so several samples come before the fault; chunks of 4 records
    # (2000 steps), so that the last record before the fault is inside a chunk.
    model = build(config)
    model = dataclasses.replace(model, domain=dataclasses.replace(model.domain, max_speed=0.7))
    record_every = model.record_every
    (run,), capacities = driver.run(model, [driver.Case(case_inputs(model, 30.0), make_inflow(config, seed=0))])
    r = sim.collect(config, run, capacities)
    state, particles, series = run.state, run.particles, run.series

    assert r.completed is False
    assert run.fault and r.message == run.fault and r.extra_attrs["fault"]
    m = re.search(r"particle (\d+) blew up at step (\d+) \(t = ([0-9.eE+-]+) s\)", r.message)
    assert m, r.message
    particle, step, t = int(m.group(1)), int(m.group(2)), float(m.group(3))
    assert 0 <= particle < model.n
    assert t == pytest.approx(step * config.run.dt, abs=1e-6)
    assert t < config.run.t_end
    # the kept series and state are those of the last record before the fault (not of the last
    # chunk boundary before it: 4 records a chunk)
    assert len(series["time"]) >= 2
    last = int(series["step"][-1])
    assert last < step <= last + record_every
    assert last % (model.records_per_chunk * record_every) != 0  # not a chunk boundary
    assert int(state.step) == last
    np.testing.assert_array_equal(series["step"], record_every * np.arange(1, len(series["step"]) + 1))
    _mass_balance(series)
    assert (r.n_inserted, r.n_exited, r.n_lost) == tuple(int(series[k][-1]) for k in COUNTS[:3])
    # the particle had been released; before the fault every speed was within the limit
    assert float(particles.release_time[particle]) < t
    flowing = np.asarray(state.status) == FLOWING
    assert np.all(np.linalg.norm(np.asarray(state.velocity)[flowing], axis=1) <= 0.7)


def test_public_simulate_stays_the_function():
    """jaxchute.simulate is the function, also after the engine module has been imported."""
    import jaxchute
    import jaxchute.engine

    assert jaxchute.simulate is jaxchute.engine.simulate
    assert jaxchute.simulate is jaxchute.simulate
