"""Neighbour lists: canonical order, the contact state's remap after a rebuild, overflow recovery
(a run that overflowed and regrew its lists gives the same bits as one that never did), the
rebuild test."""

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxchute import driver, in_play, neighbors
from jaxchute._jaxmd import partition
from jaxchute.config import load_config
from jaxchute.insertion import make_inflow
from jaxchute.model import build, case_inputs, initial_state
from jaxchute.room import Capacities
from jaxchute.state import FLOWING

# The same small float64 case as tests/test_run.py, so that one pytest session builds (and, once
# an engine's compiled chunk is reused across inflows, compiles) its cached engine once.
SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.toml"
OVERRIDES = ['run.precision="float64"', "run.dt=2e-5", "run.t_end=0.08", "run.record_every=500", "chute.length=0.09"]


@pytest.fixture(scope="module")
def config():
    return load_config(SMALL, OVERRIDES)


# ---------------------------------------------------------------------------- remap_pairs


def _history(idx, n, rng):
    """A distinct history vector per listed pair (2, P); garbage at the padding places, which
    must never be carried anywhere."""
    h = np.full((idx.shape[1], 3), 999.0)
    for p, (i, j) in enumerate(idx.T):
        if i < n:
            h[p] = [100 * i + j, -(100 * i + j), 0.5 + i + 10 * j] + rng.normal(size=3) * 1e-3
    return h


def _expected(history, old_idx, new_idx, n):
    """Each pair's history at its new place; zero for new pairs."""
    old = {(i, j): history[p] for p, (i, j) in enumerate(old_idx.T) if i < n}
    out = np.zeros((new_idx.shape[1], 3))
    for p, (i, j) in enumerate(new_idx.T):
        if i < n and (i, j) in old:
            out[p] = old[(i, j)]
    return out


def _flat(pairs, room, n):
    """A flat list (2, room) of `pairs`, padded with (n, n)."""
    idx = np.full((2, room), n, np.int32)
    idx[:, : len(pairs)] = np.array(pairs, np.int32).T
    return idx


def _remap(history, old_idx, new_idx, n):
    return np.asarray(
        neighbors.remap_pairs({"history": jnp.asarray(history)}, jnp.asarray(old_idx), jnp.asarray(new_idx), n)[
            "history"
        ]
    )


@pytest.mark.parametrize(
    "old_pairs, new_pairs, room",
    [
        # (0, 2) moves to the front, (0, 1) disappears, (2, 3) moves on, (1, 3) is new
        ([(0, 1), (0, 2), (2, 3)], [(0, 2), (1, 3), (2, 3)], 5),
        # the room shrinks: the survivors change places, the rest disappear
        ([(0, 1), (0, 2), (0, 3), (1, 2), (2, 3)], [(0, 3), (1, 2)], 2),
    ],
)
def test_remap_follows_each_pair(old_pairs, new_pairs, room):
    n = 4
    old_idx, new_idx = _flat(old_pairs, 6, n), _flat(new_pairs, room, n)
    history = _history(old_idx, n, np.random.default_rng(0))
    got = _remap(history, old_idx, new_idx, n)
    assert got.shape == (room, 3)
    np.testing.assert_array_equal(got, _expected(history, old_idx, new_idx, n))
    # and spelled out for the first case
    if room == 5:
        np.testing.assert_array_equal(got[0], history[1])  # (0, 2): place 1 -> 0
        np.testing.assert_array_equal(got[1], 0.0)  # (1, 3) is new
        np.testing.assert_array_equal(got[2], history[2])  # (2, 3): place 2 -> 2
        np.testing.assert_array_equal(got[3:], 0.0)  # padding


def test_remap_carries_every_field_of_the_contact_state():
    """Contact state is a pytree: every per-pair field (here a vector and a scalar one) follows
    its pair, from place 1 of the old list to place 1 of the new one, behind a new pair."""
    n = 4
    old_idx, new_idx = _flat([(0, 1), (1, 2)], 3, n), _flat([(0, 3), (1, 2)], 3, n)
    pair = {"history": jnp.asarray([[1.0, 2, 3], [4, 5, 6], [0, 0, 0]]), "spring": jnp.asarray([[7.0], [8.0], [0.0]])}
    got = neighbors.remap_pairs(pair, jnp.asarray(old_idx), jnp.asarray(new_idx), n)
    np.testing.assert_array_equal(np.asarray(got["history"]), [[0, 0, 0], [4, 5, 6], [0, 0, 0]])
    np.testing.assert_array_equal(np.asarray(got["spring"]), [[0.0], [8.0], [0.0]])


def test_a_pair_is_stored_the_same_way_whatever_its_cells():
    """Two particles side by side along x, before and after the one behind overtakes the other
    across a cell boundary: the list stores their pair as (0, 1) both times (canonical order),
    so the remap keeps its history as it is."""
    grid = neighbors.Grid(
        origin=np.array([-0.03, -0.03, -0.1]), size=np.array([0.06, 0.05, 0.3]), cutoff=0.004, skin=0.001
    )
    fn = neighbors.neighbor_fn(grid)
    cell = grid.size[0] / np.floor(grid.size[0] / grid.cutoff)
    edge = grid.origin[0] + 5 * cell  # a cell boundary along x
    before = np.array([[edge - 0.0005, 0.0, 0.0], [edge + 0.0015, 0.0, 0.0]])  # 0 in the cell before 1's
    after = np.array([[edge + 0.0005, 0.0, 0.0], [edge - 0.0015, 0.0, 0.0]])  # and now 1 before 0
    old = neighbors.allocate(fn, grid, jnp.asarray(before), 4, 10)
    new = neighbors.allocate(fn, grid, jnp.asarray(after), 4, 10)
    assert tuple(np.asarray(old.idx)[:, 0]) == (0, 1) and tuple(np.asarray(new.idx)[:, 0]) == (0, 1)
    history = np.zeros((4, 3))
    history[0] = [1e-6, 2e-6, -3e-6]
    got = _remap(history, old.idx, new.idx, 2)
    np.testing.assert_array_equal(got[0], history[0])
    np.testing.assert_array_equal(got[1:], 0.0)


def test_history_survives_a_regrown_list(config):
    """What overflow recovery does: a larger list built on the same positions and the history
    remapped onto it keeps every pair's value."""
    model = build(config)
    capacities = Capacities.initial(model)
    particles, state, _ = initial_state(model, make_inflow(config, seed=0), capacities)
    n = model.n
    nbrs = neighbors.allocate(
        model.neighbor_fn, model.domain.grid, state.position, *capacities.list_sizes(n), particles.radius
    )
    old_idx = np.asarray(nbrs.idx)
    assert np.any(old_idx[0] < n), "the waiting column should have neighbours"
    new = neighbors.allocate(
        model.neighbor_fn,
        model.domain.grid,
        state.position,
        2 * old_idx.shape[1] + 1,
        2 * int(nbrs.cell_list_capacity),
        particles.radius,
    )
    new_idx = np.asarray(new.idx)
    assert not neighbors.overflowed(nbrs) and not neighbors.overflowed(new)
    assert _listed(old_idx, n) == _listed(new_idx, n)
    history = _history(old_idx, n, np.random.default_rng(1))
    got = _remap(history, nbrs.idx, new.idx, n)
    np.testing.assert_array_equal(got, _expected(history, old_idx, new_idx, n))


# ---------------------------------------------------------------------------- overflow recovery


@pytest.mark.slow
def test_forced_overflow_gives_the_same_run(config):
    model, inflow = build(config), make_inflow(config, seed=0)
    case = driver.Case(case_inputs(model, 30.0), inflow)
    (plain,), _ = driver.run(model, [case])
    assert plain.n_overflows == 0
    # Room for 8 pairs in every subset's list: the dense inflow overflows it (a sure overflow, and
    # a few regrowths, each a new compilation).
    tight = dataclasses.replace(Capacities.initial(model), pairs=tuple((s, 8) for s in in_play.sizes(model.n)))
    (grown,), capacities = driver.run(model, [case], capacities=tight)
    assert grown.n_overflows > 0
    assert any(capacities.list_sizes(size)[0] > 8 for size in in_play.sizes(model.n))
    # The lists hold the same touching pairs in canonical order (and are rebuilt at other
    # steps): every force sum runs in the same order, so the runs are the same to the last bit.
    assert int(grown.state.step) == int(plain.state.step)
    assert np.sum(np.asarray(plain.state.status) == FLOWING) > 0
    for key in ("status", "position", "velocity", "spin", "exit_time", "exit_velocity"):
        np.testing.assert_array_equal(
            np.asarray(getattr(grown.state, key)), np.asarray(getattr(plain.state, key)), err_msg=key
        )
    assert grown.series.keys() == plain.series.keys()
    for key in plain.series:
        np.testing.assert_array_equal(grown.series[key], plain.series[key], err_msg=key)


# ---------------------------------------------------------------------------- needs_rebuild


def test_needs_rebuild_at_the_skin_apart():
    grid = neighbors.Grid(
        origin=np.array([-0.05, -0.05, -0.1]), size=np.array([0.1, 0.1, 0.5]), cutoff=0.004, skin=0.001
    )
    start = np.array([[0.0, -0.01, 0.1], [0.01, 0.0, 0.2], [0.0, 0.05, 0.3]])
    reference = jnp.asarray(start - grid.origin)  # lists keep positions relative to the box
    direction = np.array([1.0, -2.0, 2.0]) / 3.0  # a unit vector, not along an axis

    def need(displacement, movable):
        position = jnp.asarray(start + displacement)
        return bool(neighbors.needs_rebuild(position, reference, jnp.asarray(movable), grid))

    movable = np.array([True, True, False])
    still = np.zeros_like(start)
    assert not need(still, movable)
    # moving together, by many skins, changes no distance
    assert not need(still + 7.3 * grid.skin * direction, movable)
    # two movable particles: a rebuild once they have moved a skin apart (from any common shift)
    for shift in (0.0, 5.0 * grid.skin):
        just_under, just_over = still + shift * direction, still + shift * direction
        just_under[0] += 0.999 * grid.skin * direction
        just_over[0] += 1.001 * grid.skin * direction
        assert not need(just_under, movable)
        assert need(just_over, movable)
    # a parked (non-movable) particle may move anywhere: it touches nothing
    far = still.copy()
    far[2] = [0.3, 0.2, -0.4]
    assert not need(far, movable)
    assert need(far, np.array([True, True, True]))


def _pairs_within(position, distance):
    gap = np.linalg.norm(position[:, None] - position[None], axis=-1)
    i, j = np.nonzero(np.triu(gap < distance, 1))
    return set(zip(i.tolist(), j.tolist()))


def _listed(idx, n):
    """The pairs (i < j) of a flat list (2, P), and how many entries it has (a pair listed twice
    counts twice)."""
    pairs = [(min(i, j), max(i, j)) for i, j in np.asarray(idx).T if i < n]
    return set(pairs), len(pairs)


def _clustered(rng, grid, n):
    """n positions in the grid, half of them packed in a small ball (crowded cells)."""
    lo, size = grid.origin, grid.size
    spread = lo + rng.random((n // 2, 3)) * size
    ball = lo + size / 2 + rng.normal(size=(n - n // 2, 3)) * 1.5 * grid.cutoff
    return np.concatenate([spread, np.clip(ball, lo, lo + size * (1 - 1e-9))])


@pytest.mark.parametrize("seed", [pytest.param(0, marks=pytest.mark.slow), 1])
def test_list_holds_every_pair_once_and_flags_overflow(seed):
    grid = neighbors.Grid(
        origin=np.array([-0.03, -0.03, -0.1]), size=np.array([0.06, 0.05, 0.3]), cutoff=0.004, skin=0.001
    )
    fn = neighbors.neighbor_fn(grid)
    rng = np.random.default_rng(seed)
    position = _clustered(rng, grid, 400)
    want = _pairs_within(position, grid.cutoff)
    assert len(want) > 400
    nbrs = neighbors.allocate(fn, grid, jnp.asarray(position), 30 * len(position), 200)
    assert not neighbors.overflowed(nbrs)
    got, entries = _listed(np.asarray(nbrs.idx), len(position))
    assert got == want and entries == len(want)  # every pair, and once only
    # rebuilt on moved positions by update(), the list is that of the new positions
    moved = np.clip(
        position + rng.normal(size=position.shape) * grid.skin, grid.origin, grid.origin + grid.size * (1 - 1e-9)
    )
    rebuilt = fn.update(jnp.asarray(moved) - grid.origin, nbrs)
    assert _listed(np.asarray(rebuilt.idx), len(moved))[0] == _pairs_within(moved, grid.cutoff)
    # canonical: each pair as (lower, higher), sorted by both, the padding (n, n) last
    i, j = np.asarray(nbrs.idx)[:, :entries]
    assert np.all(i < j) and np.all(np.diff(i.astype(np.int64) * len(position) + j) > 0)
    assert np.all(np.asarray(nbrs.idx)[:, entries:] == len(position))
    # too little room for the pairs, or too small a window over a row of cells: the overflow codes
    short = neighbors.allocate(fn, grid, jnp.asarray(position), entries - 1, 200)
    assert int(short.error.code) == partition.PEC.NEIGHBOR_LIST_OVERFLOW
    narrow = neighbors.allocate(fn, grid, jnp.asarray(position), 30 * len(position), 3)
    assert int(narrow.error.code) & partition.PEC.CELL_LIST_OVERFLOW
    # the codes stay set through later updates, until a list is allocated anew
    assert int(fn.update(jnp.asarray(position) - grid.origin, short).error.code) & partition.PEC.NEIGHBOR_LIST_OVERFLOW


def test_list_with_radii_holds_each_pair_within_its_radii_plus_the_skin():
    """Given the radii (a 2 mm / 3 mm mixture), the list holds exactly the pairs closer than
    r_i + r_j + skin, once each, on a first build and on a rebuild of moved positions."""
    grid = neighbors.Grid(
        origin=np.array([-0.03, -0.03, -0.1]), size=np.array([0.06, 0.05, 0.3]), cutoff=0.004, skin=0.001
    )
    fn = neighbors.neighbor_fn(grid)
    rng = np.random.default_rng(3)
    position = _clustered(rng, grid, 400)
    radius = np.where(rng.random(400) < 0.5, 0.001, 0.0015)

    def within_reach(x):
        gap = np.linalg.norm(x[:, None] - x[None], axis=-1)
        i, j = np.nonzero(np.triu(gap < radius[:, None] + radius[None] + grid.skin, 1))
        return set(zip(i.tolist(), j.tolist()))

    want = within_reach(position)
    assert 0 < len(want) < 0.8 * len(_pairs_within(position, grid.cutoff))  # shorter than the cutoff's
    nbrs = neighbors.allocate(fn, grid, jnp.asarray(position), 30 * len(position), 200, jnp.asarray(radius))
    assert not neighbors.overflowed(nbrs)
    got, entries = _listed(np.asarray(nbrs.idx), len(position))
    assert got == want and entries == len(want)
    moved = np.clip(
        position + rng.normal(size=position.shape) * grid.skin, grid.origin, grid.origin + grid.size * (1 - 1e-9)
    )
    rebuilt = fn.update(jnp.asarray(moved) - grid.origin, nbrs, radius=jnp.asarray(radius))
    assert _listed(np.asarray(rebuilt.idx), len(moved))[0] == within_reach(moved)


@pytest.mark.slow
def test_list_stays_valid_until_a_rebuild_is_needed():
    """Between rebuilds the list must hold every pair that can touch (closer than 2 r_max =
    cutoff - skin): random common shifts plus random relative moves, checked against brute force."""
    grid = neighbors.Grid(
        origin=np.array([-0.03, -0.03, -0.1]), size=np.array([0.06, 0.05, 0.3]), cutoff=0.004, skin=0.001
    )
    fn = neighbors.neighbor_fn(grid)
    rng = np.random.default_rng(2)
    position = _clustered(rng, grid, 300)
    nbrs = neighbors.allocate(fn, grid, jnp.asarray(position), 30 * len(position), 200)
    listed = _listed(np.asarray(nbrs.idx), len(position))[0]
    movable = jnp.ones(len(position), bool)
    valid_cases = 0
    for _trial in range(40):
        shift = rng.normal(size=3) * 3 * grid.skin
        jitter = rng.normal(size=position.shape) * grid.skin * rng.uniform(0.05, 0.4)
        moved = position + shift + jitter
        if not bool(neighbors.needs_rebuild(jnp.asarray(moved), nbrs.reference_position, movable, grid)):
            valid_cases += 1
            assert _pairs_within(moved, grid.cutoff - grid.skin) <= listed
    assert valid_cases >= 5  # the loop did test lists that were kept


@pytest.mark.parametrize("density", [0.0, 0.05, 0.5, 1.0])
@pytest.mark.parametrize("shape", [(50, 7), (347,)])
def test_compact_equals_nonzero(density, shape):
    """The contact-list compaction is jnp.nonzero(mask.ravel(), size=capacity), overflow included
    (a flat mask as well, whose size is no multiple of its rows)."""
    rng = np.random.default_rng(1)
    mask = jnp.asarray(rng.random(shape) < density)
    for capacity in (10, 340, 400):
        got, count = neighbors.compact(mask, capacity)
        (want,) = jnp.nonzero(mask.ravel(), size=capacity, fill_value=mask.size)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        assert int(count) == int(mask.sum())


@pytest.mark.parametrize("n", [50, 60_000])  # one int32 key per pair, and int64 ((n + 1)^2 >= 2^31)
def test_canonical_order_is_the_lexicographic_order_of_lower_higher(n):
    """`canonical` (one integer key per pair) orders pairs as a sort on (lower, higher) does,
    the padding (n, n) last."""
    rng = np.random.default_rng(n)
    a, b = rng.integers(0, n, 500), rng.integers(0, n, 500)
    keep = a != b
    a, b = np.concatenate([a[keep], np.full(40, n)]), np.concatenate([b[keep], np.full(40, n)])
    shuffle = rng.permutation(len(a))
    i, j = neighbors.canonical(jnp.asarray(a[shuffle], jnp.int32), jnp.asarray(b[shuffle], jnp.int32), n)
    lower, higher = np.minimum(a, b), np.maximum(a, b)
    order = np.lexsort((higher, lower))
    np.testing.assert_array_equal(np.asarray(i), lower[order])
    np.testing.assert_array_equal(np.asarray(j), higher[order])


def test_wrap_moves_by_one_period_only_where_a_particle_crossed_a_face():
    """Periodic axes x and z of a box from -0.03 to 0.03 (x) and 0 to 0.06 (z): a particle inside
    keeps its coordinates bit for bit, one just past a face comes back a period away, y (not
    periodic) is never touched."""
    grid = neighbors.Grid(
        np.array([-0.03, -0.01, 0.0]), np.array([0.06, 0.05, 0.06]), 0.004, 0.001, periodic=(True, False, True)
    )
    position = jnp.asarray(
        [
            [0.0123456789, 0.02, 0.0312345678],  # inside
            [0.0300001, 0.5, -0.0000002],  # past x's upper face and z's lower one; y far out, left alone
            [-0.0300003, -0.2, 0.0600004],  # past x's lower face and z's upper one
            [-0.03, 0.0, 0.06],  # on the lower face (inside) and on the upper face (outside)
        ],
        jnp.float64,
    )
    wrapped = np.asarray(neighbors.wrap(position, grid))
    np.testing.assert_array_equal(wrapped[0], np.asarray(position[0]))
    np.testing.assert_allclose(wrapped[1], [0.0300001 - 0.06, 0.5, 0.06 - 0.0000002], rtol=0, atol=1e-15)
    np.testing.assert_allclose(wrapped[2], [0.06 - 0.0300003, -0.2, 0.0000004], rtol=0, atol=1e-15)
    np.testing.assert_allclose(wrapped[3], [-0.03, 0.0, 0.0], rtol=0, atol=1e-15)
    lo, hi = np.array([-0.03, 0.0]), np.array([0.03, 0.06])
    assert np.all((wrapped[:, [0, 2]] >= lo) & (wrapped[:, [0, 2]] < hi))
