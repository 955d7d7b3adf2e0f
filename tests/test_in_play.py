"""The particles in play (jaxchute/in_play.py): which particles a chunk holds, the round trip of
a subset through gather and scatter, and runs on subsets equal to runs on every particle, also
when a flowing particle reaches behind the particles in play and the chunk is rerun.
"""

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxchute import driver, in_play, neighbors
from jaxchute.chunk import Programs, _CompiledAhead
from jaxchute.config import load_config
from jaxchute.insertion import make_inflow
from jaxchute.model import build, case_inputs, initial_state
from jaxchute.room import Capacities
from jaxchute.state import EXITED, FLOWING, LOST, WAITING, waiting_position

SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.toml"
# tests/test_sweep.py's tiny float64 case run longer: 60 particles, 9 cm chute, face at 7 cm, 4000 steps
OVERRIDES = [
    'run.precision="float64"',
    "run.dt=2e-5",
    "run.t_end=0.08",
    "run.record_every=500",
    "chute.length=0.09",
    "chute.insertion_z=0.07",
    "insertion.n_particles=60",
]


def test_sizes_are_few_aligned_and_end_at_all_particles():
    assert in_play.sizes(2000) == (1024, 2000)
    assert in_play.sizes(100) == (64, 100)
    assert in_play.sizes(60) == (32, 60)
    assert in_play.size_for(1, 2000) == 1024 and in_play.size_for(1025, 2000) == 2000
    assert in_play.size_for(2000, 2000) == 2000


def _column():
    """12 particles: 3 flowing near the face (z = 0.07 m), 6 waiting behind it in a column
    moving at 0.1 m/s, 2 exited, 1 lost."""
    status = np.array([FLOWING] * 3 + [WAITING] * 6 + [EXITED] * 2 + [LOST])
    z = np.array([0.071, 0.074, 0.080, 0.069, 0.067, 0.064, 0.060, 0.050, 0.040, 2.0, 2.1, 2.2])
    radius = np.full(12, 0.001)
    velocity_z = np.where(status == WAITING, 0.1, 0.0)
    return status, z, velocity_z, radius


def test_in_play_holds_the_flowing_and_the_waiting_within_reach():
    status, z, velocity_z, radius = _column()
    horizon = 0.01  # s: the column moves 1 mm
    play = in_play.in_play(status, z, velocity_z, radius, horizon, face_z=0.07)
    # cut = lowest flowing z - r (0.070) - SLACK (0.002) = 0.068; a waiting particle is in play
    # if z + 0.001 (the chunk's travel) + r >= 0.068: particles 3 and 4, not 5 (0.066)
    np.testing.assert_array_equal(play, [1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0])
    assert in_play.in_play(status, z, velocity_z, radius, horizon, 0.07, everyone=True).sum() == 9

    sub = in_play.choose(status, z, velocity_z, radius, horizon, play, size=9)
    # the 5 in play, then the 3 parked (fillers without neighbours), then the waiting one
    # nearest the face; the waiting 6-8 stay out
    np.testing.assert_array_equal(sub.index, [0, 1, 2, 3, 4, 5, 9, 10, 11])
    np.testing.assert_array_equal(sub.in_play, [1, 1, 1, 1, 1, 0, 0, 0, 0])
    assert sub.limit == pytest.approx(0.064 + 0.001 + 0.001)  # particle 5 at the chunk's end
    assert sub.limit < 0.070 - in_play.SLACK  # below every flowing z - r
    np.testing.assert_array_equal(sub.outside, [3, 0, 0, 0])  # waiting, flowing, exited, lost
    # a larger subset takes the waiting nearest the face next
    np.testing.assert_array_equal(
        in_play.choose(status, z, velocity_z, radius, horizon, play, 10).index, [0, 1, 2, 3, 4, 5, 6, 9, 10, 11]
    )
    with pytest.raises(ValueError, match="5 particles in play do not fit a subset of 4"):
        in_play.choose(status, z, velocity_z, radius, horizon, play, 4)


@pytest.fixture(scope="module")
def config():
    return load_config(SMALL, OVERRIDES)


def _listed(model, state, particles, capacities):
    """A list built on the waiting column of `state` (in_play.no_pairs starts a run with none)."""
    return neighbors.allocate(
        model.neighbor_fn, model.domain.grid, state.position, *capacities.list_sizes(model.n), particles.radius
    )


def test_gather_then_scatter_gives_the_state_back(config):
    model = build(config)
    capacities = Capacities.initial(model)
    particles, state, _ = initial_state(model, make_inflow(config, seed=0), capacities)
    n = model.n
    nbrs = _listed(model, state, particles, capacities)  # pairs to carry (a run starts with none)
    rng = np.random.default_rng(0)
    status = np.asarray(state.status).copy()
    status[rng.choice(n, 20, replace=False)] = FLOWING
    full_idx = np.asarray(nbrs.idx)
    entries = int(np.sum(full_idx[0] < n))
    history = rng.normal(size=state.pair["history"].shape)
    history[rng.random(len(history)) < 0.5] = 0.0  # half the pairs are not touching
    history[entries:] = 0.0  # nor is the padding
    state = state.set(
        status=jnp.asarray(status), spin=jnp.asarray(rng.normal(size=(n, 3))), pair={"history": jnp.asarray(history)}
    )
    # the ends of some listed pairs, and others at random
    ends = np.unique(full_idx[:, : min(entries, 10)])
    others = rng.choice(np.setdiff1d(np.arange(n), ends), 32 - len(ends), replace=False)
    index = np.sort(np.concatenate([ends, others])).astype(np.int32)
    # the open contacts among the rows, renumbered into the subset
    held = {int(i): k for k, i in enumerate(index)}
    open_ = {
        (held[i], held[j]): history[p]
        for p, (i, j) in enumerate(full_idx.T)
        if i in held and j in held and np.any(history[p] != 0)
    }
    assert len(open_) >= 2
    pairs, cells = capacities.list_sizes(32)
    part, part_particles, part_nbrs = in_play.gather(state, particles, nbrs, jnp.asarray(index), pairs, cells)
    np.testing.assert_array_equal(np.asarray(part.position), np.asarray(state.position)[index])
    np.testing.assert_array_equal(np.asarray(part_particles.radius), np.asarray(particles.radius)[index])
    assert part_nbrs.idx.shape == (2, pairs) and part.pair["history"].shape == (pairs, 3)
    got = {
        (int(i), int(j)): np.asarray(part.pair["history"])[p]
        for p, (i, j) in enumerate(np.asarray(part_nbrs.idx).T)
        if i < 32
    }
    assert got.keys() == open_.keys()
    for pair, value in open_.items():
        np.testing.assert_array_equal(got[pair], value)
    assert np.all(np.abs(np.asarray(part_nbrs.reference_position)) >= in_play.STALE)  # the first step rebuilds
    assert not neighbors.overflowed(part_nbrs)
    # a list with less room than the open contacts overflows
    _, _, small = in_play.gather(state, particles, nbrs, jnp.asarray(index), len(open_) - 1, cells)
    assert neighbors.overflowed(small)

    part = part.set(step=part.step + 100)  # the chunk did 100 steps
    back, back_nbrs = in_play.scatter(state, nbrs, part, part_nbrs, jnp.asarray(index), particles, config.run.dt)
    out = np.setdiff1d(np.arange(n), index)
    np.testing.assert_array_equal(np.asarray(back.spin), np.asarray(state.spin))
    # the waiting particles not held are where 100 steps at the insertion velocity take them
    # from t = 0: the closed form every step uses, to the bit
    waiting_out = out[status[out] == WAITING]
    moved = np.asarray(back.position)[waiting_out] - np.asarray(state.position)[waiting_out]
    np.testing.assert_allclose(moved, 100 * config.run.dt * np.asarray(state.velocity)[waiting_out], rtol=1e-12)
    np.testing.assert_array_equal(
        np.asarray(back.position)[waiting_out],
        np.asarray(waiting_position(particles, state.velocity, part.step, config.run.dt))[waiting_out],
    )
    np.testing.assert_array_equal(np.asarray(back.position)[index], np.asarray(state.position)[index])
    # the list of all particles comes back with the subset's pairs in their numbers, and their histories
    assert back_nbrs.idx.shape == nbrs.idx.shape and back.pair["history"].shape == state.pair["history"].shape
    back_pairs = {
        (int(i), int(j)): np.asarray(back.pair["history"])[p]
        for p, (i, j) in enumerate(np.asarray(back_nbrs.idx).T)
        if i < n
    }
    assert back_pairs.keys() == {(int(index[i]), int(index[j])) for i, j in open_}
    for (i, j), value in open_.items():
        np.testing.assert_array_equal(back_pairs[(int(index[i]), int(index[j]))], value)
    assert np.all(np.abs(np.asarray(back_nbrs.reference_position)) >= in_play.STALE)


def _run(config, fractions=None, slack=None, monkeypatch=None, compile_ahead=False):
    """A driver run at 45 degrees in chunks of one record (500 steps: the subsets follow the
    flow closely), on a Model of its own (with its own compiled chunks)."""
    if fractions is not None:
        monkeypatch.setattr(in_play, "FRACTIONS", fractions)
    if slack is not None:
        monkeypatch.setattr(in_play, "SLACK", slack)
    model = dataclasses.replace(build(config), records_per_chunk=1)
    programs = Programs()
    (run,), _ = driver.run(
        model,
        [driver.Case(case_inputs(model, 45.0), make_inflow(config, seed=0))],
        programs=programs,
        compile_ahead=compile_ahead,
    )
    monkeypatch.undo()
    return model, programs, run


@pytest.fixture(scope="module")
def all_particles(config):
    mp = pytest.MonkeyPatch()
    return _run(config, fractions=(1,), monkeypatch=mp)


# Runs on subsets hold the same touching pairs as runs on every particle, but their lists are
# rebuilt at other steps (the criterion watches only particles in play) and hold other pairs:
# with canonical lists every force is summed in the same order, so the runs are the same to the
# last bit. A contact missed, or one with a particle out of play, would change a velocity by
# F dt / m ~ 1e-2 m/s within one step.


def _assert_same_run(a, b):
    s0, s1 = a.state, b.state
    np.testing.assert_array_equal(np.asarray(s1.status), np.asarray(s0.status))
    assert int(s1.step) == int(s0.step)
    for key in ("position", "velocity", "spin", "exit_time", "exit_velocity"):
        np.testing.assert_array_equal(np.asarray(getattr(s1, key)), np.asarray(getattr(s0, key)), err_msg=key)
    for key in a.series:
        np.testing.assert_array_equal(b.series[key], a.series[key], err_msg=key)


def test_runs_on_subsets_equal_the_run_on_every_particle(config, all_particles, monkeypatch):
    model, programs, out = _run(config, monkeypatch=monkeypatch)
    sizes = {key[0] for key in programs.programs(model)}
    assert min(sizes) < model.n, sizes  # the run did hold fewer particles
    assert {key[0] for key in all_particles[1].programs(all_particles[0])} == {model.n}
    assert np.sum(np.asarray(out.state.status) == EXITED) > 0
    _assert_same_run(all_particles[2], out)


def test_programs_compiled_ahead_give_the_same_run(config, all_particles, monkeypatch):
    """With the larger sizes' programs compiled in the background the run is the same, and
    each program is compiled once."""
    model, programs, out = _run(config, monkeypatch=monkeypatch, compile_ahead=True)
    compiled = programs.programs(model)
    assert any(isinstance(p, _CompiledAhead) for p in compiled.values())  # one was ready when needed
    assert all(p._cache_size() == 1 for p in compiled.values())
    _assert_same_run(all_particles[2], out)


def test_a_flowing_particle_within_reach_reruns_the_chunk(config, all_particles, monkeypatch):
    """With the cut 2 cm ahead of the flowing particles (SLACK < 0), waiting particles they
    touch are out of play: the chunk must see it and be rerun with every waiting one in play."""
    _, _, out = _run(config, slack=-0.02, monkeypatch=monkeypatch)
    assert out.n_reach_reruns > 0
    _assert_same_run(all_particles[2], out)


def test_a_run_starts_from_a_list_of_no_pairs(config, all_particles, monkeypatch):
    """A run's first list holds no pair (in_play.no_pairs): each chunk builds its subset's list
    at its first step, so starting from a list built on the waiting column gives the same run
    to the last bit."""
    model = build(config)
    _, state, nbrs = initial_state(model, make_inflow(config, seed=0), Capacities.initial(model))
    assert np.all(np.asarray(nbrs.idx) == model.n)
    assert np.all(np.abs(np.asarray(nbrs.reference_position)) >= in_play.STALE)

    def built(model, inflow, capacities, host=False):
        particles, state, _ = initial_state(model, inflow, capacities, host=host)
        listed = _listed(model, state, particles, capacities)
        assert np.any(np.asarray(listed.idx[0]) < model.n), "the waiting column should have neighbours"
        return particles, state, listed

    monkeypatch.setattr(driver, "initial_state", built)
    _, _, out = _run(config, fractions=(1,), monkeypatch=monkeypatch)
    _assert_same_run(all_particles[2], out)
