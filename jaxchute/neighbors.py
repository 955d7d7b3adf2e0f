"""Neighbour lists (jax-md `NeighborList`s of format OrderedSparse: a flat list of pairs, each
pair once) and the tangential history that rides on them.

The list holds every pair closer than its reach once, as idx[:, p] = (i, j), i < j, sorted by
(i, j), padded at the end with (N, N). The reach is r_i + r_j + skin given the radii, else the
grid's cutoff 2 r_max + skin (a 2 mm / 3 mm mixture's list is about half as long with the radii:
a step tests every entry). The list stays valid while no particle that can still touch anything
has moved more than skin / 2 since the last build, relative to their common shift. The rebuild
decision (`needs_rebuild`) is taken outside the list so that a batch of cases can decide once
for all of them (docs/design.md).

A flat list, not a Dense (N, K) one: a step tests every entry for contact, and K must hold the
most crowded particle's partners (29 in the 15 degree paper case, where the mean is 3), so a
Dense list made a step test ten times more slots than there are pairs; a flat list's room
follows the number of pairs (`max_occupancy` is that room).

The lists are built here by a sort over cells instead of jax-md's cell list: jax-md's build
scans 27 cells of fixed capacity per particle, computes each distance twice and packs the rows
with a cumsum, XLA's slowest operation on CPU; it took 7-16 ms per rebuild of the paper case, a
third of a run (experiments/tools/profile_step.py). `build` sorts the particles by cell (z, then y,
then x; with periodic axes, `_axes`), so that each row of three cells along x is one contiguous range of the sorted
particles, and scans only half of the 3 x 3 rows around a particle's cell (the half shell: each
pair found once).

Every pair is stored as (lower id, higher id), the list sorted by both (canonical order): the
contact list of a step, and so the order in which forces are summed, depends only on which
pairs touch, never on when the list was built or which other pairs it holds.

The contact state of a pair (e.g. its tangential history, the displacement of i relative to j)
lives at the pair's place p in the list; `remap_pairs` carries it to the pair's new place after
a rebuild.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxchute import _jaxmd  # jax-md's partition, loaded when a list is first built
from jaxchute.state import map_pairs, open_contacts

# The half shell: of the 3 x 3 rows of cells (dz, dy) around a particle's cell, those with
# dz > 0, or dz = 0 and dy > 0; in its own row (0, 0), only the particles after it in cell order.
# A pair in two different rows is found from the one whose offset to the other is listed here.
HALF_SHELL = ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1))
COMPACT_ROW = 8  # `compact` cuts a flat mask into rows of this many entries


class Grid(NamedTuple):
    """The box the list's cells cover (m): lower corner and size; cutoff and skin (m);
    `periodic` (3,) bool: the axes along which the box is one period (the periodic chute's x and
    z; never y, which `needs_rebuild`'s stale references rely on)."""

    origin: np.ndarray
    size: np.ndarray
    cutoff: float
    skin: float
    periodic: tuple = (False, False, False)


def minimum_image(gap, grid: Grid):
    """`gap` (..., 3) m between two points, wrapped to the nearest image along the periodic axes."""
    if not any(grid.periodic):
        return gap
    return jnp.stack([_wrapped(gap[..., a], grid, a) for a in range(3)], axis=-1)


def component_gap(a, b, grid: Grid, axis: int):
    """a - b (m) along `axis`, to the nearest image if the axis is periodic."""
    return _wrapped(a - b, grid, axis)


def _wrapped(d, grid: Grid, axis: int):
    """One component of a gap, to the nearest image if `axis` is periodic."""
    if not grid.periodic[axis]:
        return d
    period = jnp.asarray(grid.size[axis], d.dtype)
    return d - period * jnp.round(d / period)


def wrap(position, grid: Grid):
    """Positions (..., 3) m of a step moved into the box along its periodic axes: by one period
    where a particle crossed a face (no particle goes a period in a step; `domain.max_speed`),
    unchanged inside (lo + mod(x - lo, size) rounded every coordinate, and its fmod was ~2 %
    of a step of the dense bed)."""
    if not any(grid.periodic):
        return position
    lo, size = jnp.asarray(grid.origin, position.dtype), jnp.asarray(grid.size, position.dtype)
    shift = jnp.where(position < lo, size, jnp.where(position >= lo + size, -size, 0.0))
    return position + jnp.where(jnp.asarray(grid.periodic), shift, 0.0)


def _axes(grid: Grid):
    """(fast, middle, slow): the cells' order. Rows of three cells along the fast axis are
    contiguous ranges of the sorted particles, which a periodic axis would break at its ends: the
    fast axis is the first that is not periodic (x in the study's chute, y in the periodic one)."""
    fast = next(a for a in range(3) if not grid.periodic[a])
    return (fast, *(a for a in range(3) if a != fast))


def _cells(grid: Grid):
    """(cells per side (3,), cell sides (3,) m): the most cells whose every side is >= cutoff."""
    dims = np.maximum(np.floor(np.asarray(grid.size) / grid.cutoff).astype(np.int64), 1)
    return dims, np.asarray(grid.size) / dims


def running_count(mask, axis):
    """Inclusive prefix count of mask along `axis`, unrolled over that (short) axis: XLA's CPU
    cumsum is several times slower."""
    count = mask.astype(jnp.int32)
    total = [jnp.take(count, 0, axis=axis)]
    for i in range(1, mask.shape[axis]):
        total.append(total[-1] + jnp.take(count, i, axis=axis))
    return jnp.stack(total, axis=axis)


def neighbor_fn(grid: Grid):
    """(allocate, update) of each-pair-once flat lists for positions given relative to
    grid.origin (m): `allocate(position, max_pairs, row_capacity, radius=None)`,
    `update(position, nbrs, radius=None)`; with `radius` (N,) m, a pair's reach is its radii
    plus the skin, else the grid's cutoff.

    A list's `max_occupancy` is its room for pairs and its `cell_list_capacity` the most
    particles a row of three cells may hold (the window scanned per row of the half shell);
    running out of either sets jax-md's NEIGHBOR_LIST_OVERFLOW or CELL_LIST_OVERFLOW code, which
    stays set until the list is allocated anew.
    """
    dims, cell = _cells(grid)
    fast, mid, slow = _axes(grid)
    n_fast, n_mid, n_slow = (int(dims[a]) + 2 for a in (fast, mid, slow))  # one empty cell around the box
    n_cells = n_fast * n_mid * n_slow
    if any(grid.periodic[a] and dims[a] < 3 for a in range(3)):
        raise ValueError(f"a periodic axis of the grid needs at least 3 cells, not {dims}")
    cutoff2 = grid.cutoff**2

    def shell_rows(c):
        """(N, 5) the middle cell of each row of the half shell around cells c (N, 3): the offsets
        (d_slow, d_mid) of HALF_SHELL, wrapped around along periodic axes."""
        rows = []
        for d_slow, d_mid in HALF_SHELL:
            r_slow, r_mid = c[:, slow] + d_slow, c[:, mid] + d_mid
            if grid.periodic[slow]:
                r_slow = (r_slow - 1) % int(dims[slow]) + 1
            if grid.periodic[mid]:
                r_mid = (r_mid - 1) % int(dims[mid]) + 1
            rows.append((r_slow * n_mid + r_mid) * n_fast + c[:, fast])
        return jnp.stack(rows, axis=1)

    def build(position, max_pairs, row_capacity, error, radius):
        n, p, w = position.shape[0], max_pairs, row_capacity
        key_type = jnp.int32 if n_cells * n < 2**31 else jnp.int64
        c = (
            jnp.clip(
                jnp.floor(position / jnp.asarray(cell, position.dtype)).astype(jnp.int32),
                0,
                jnp.asarray(dims - 1, jnp.int32),
            )
            + 1
        )
        cid = (c[:, slow] * n_mid + c[:, mid]) * n_fast + c[:, fast]
        key = jnp.sort(cid.astype(key_type) * n + jnp.arange(n, dtype=key_type))  # one int sort
        order = (key % n).astype(jnp.int32)  # particle at each sorted place
        sorted_cid = (key // n).astype(jnp.int32)
        place = jnp.arange(n, dtype=jnp.int32)
        rank = jnp.zeros(n, jnp.int32).at[order].set(place)
        # first and last sorted place of each cell (n and -1 where empty): a row of three cells
        # along x is the sorted range from its first cell's first place to its last cell's last
        first = jnp.full(n_cells, n, jnp.int32).at[sorted_cid].min(place)
        last = jnp.full(n_cells, -1, jnp.int32).at[sorted_cid].max(place)
        row = shell_rows(c)  # (N, 5): middle cell of each row
        lo = jnp.minimum(jnp.minimum(first[row - 1], first[row]), first[row + 1])
        hi = jnp.maximum(jnp.maximum(last[row - 1], last[row]), last[row + 1]) + 1
        lo = lo.at[:, 0].set(rank + 1)  # own row: later particles only
        window_overflow = jnp.any(hi - lo > w)
        # candidates (W, N, 5): the window axis first, so that the prefix below runs over whole
        # (N, 5) planes (as the minor axis it made the stack the build's slowest step)
        slot = lo[None] + jnp.arange(w, dtype=jnp.int32)[:, None, None]
        inside = slot < hi[None]
        columns = [position, place[:, None].astype(position.dtype)]
        if radius is not None:
            columns.append(radius[:, None].astype(position.dtype))
        table = jnp.concatenate(columns, axis=1)[order]
        other = jax.lax.optimization_barrier(table[jnp.minimum(slot, n - 1)])  # (W, N, 5, 4 or 5)
        dist2 = sum(_wrapped(position[None, :, None, a] - other[..., a], grid, a) ** 2 for a in range(3))
        if radius is None:
            reach2 = cutoff2
        else:  # each pair's radii plus the skin
            reach2 = (radius.astype(position.dtype)[None, :, None] + other[..., 4] + grid.skin) ** 2
        near = inside & (dist2 < reach2)
        # the place of each near candidate in the flat list: particle i's pairs follow those of
        # the particles before it; within them, prefix counts along the window of each of the 5
        # rows (W steps), then across the rows (5 steps)
        within = running_count(near, axis=0)  # (W, N, 5)
        per_row = within[-1]
        before = jnp.concatenate([jnp.zeros((n, 1), jnp.int32), jnp.cumsum(per_row, axis=1)[:, :-1]], axis=1)
        occupancy = before[:, -1] + per_row[:, -1]  # pairs of each particle i
        start = jnp.cumsum(occupancy) - occupancy
        total = start[-1] + occupancy[-1]
        at = jnp.where(near, start[None, :, None] + before[None] + within - 1, p).ravel()
        partner = other[..., 3].astype(jnp.int32).ravel()
        j = jnp.full((p,), n, jnp.int32).at[at].set(partner, mode="drop")
        flat = jnp.arange(p, dtype=jnp.int32)
        i = jnp.where(flat < total, jnp.searchsorted(start, flat, side="right").astype(jnp.int32) - 1, n)
        # canonical order: each pair as (lower id, higher id), sorted by both; so the touching
        # pairs, and with them every force sum, come in one order whenever the list was built
        i, j = canonical(i, j, n)
        error = error.update(_jaxmd.partition.PEC.CELL_LIST_OVERFLOW, window_overflow)
        error = error.update(_jaxmd.partition.PEC.NEIGHBOR_LIST_OVERFLOW, total > p)
        return flat_list(jnp.stack([i, j]), position, error, int(w), int(p), update)

    # jitted: run op by op, a first build of the paper case took 5.4 s, most of a short run's setup
    @functools.partial(jax.jit, static_argnums=(1, 2))
    def allocate(position, max_pairs, row_capacity, radius=None):
        error = _jaxmd.partition.PartitionError(jnp.zeros((), jnp.uint8))
        return build(position, int(max_pairs), int(row_capacity), error, radius)

    def update(position, nbrs, radius=None, **_):
        return build(position, nbrs.max_occupancy, nbrs.cell_list_capacity, nbrs.error, radius)

    return _jaxmd.partition.NeighborListFns(allocate, update)


def flat_list(idx, reference_position, error, row_capacity: int, max_pairs: int, update_fn):
    """A list of pairs idx (2, P) in this module's flat format (jax-md's OrderedSparse, no cell
    list kept), built at `reference_position` (N, 3) m, with room for `max_pairs` pairs and
    `row_capacity` particles per row of cells; `update_fn` rebuilds it."""
    return _jaxmd.partition.NeighborList(
        idx=idx,
        reference_position=reference_position,
        error=error,
        cell_list_capacity=row_capacity,
        max_occupancy=max_pairs,
        format=_jaxmd.partition.OrderedSparse,
        cell_size=None,
        cell_list_fn=None,
        update_fn=update_fn,
    )


def allocate(fn, grid: Grid, position, max_pairs, row_capacity, radius=None):
    """A list with room for `max_pairs` pairs and `row_capacity` particles per row of three
    cells, built on `position` (m) (with `radius` (N,) m: each pair's reach its radii plus the
    skin). The sizes are set, not inferred from the start (which is sparse): see
    `row_capacity_estimate`; overflow recovery handles the rest."""
    return fn.allocate(jnp.asarray(position) - grid.origin, max_pairs, row_capacity, radius)


def row_capacity_estimate(grid: Grid, smallest_radius, solid_fraction=0.35):
    """Particles per row of three cells of the smallest spheres at `solid_fraction`:
    solid_fraction * (three cells / sphere volume). A start: the lists grow on overflow, and an
    engine keeps what it learned for its next runs."""
    sphere = 4.0 / 3.0 * np.pi * smallest_radius**3
    return int(np.ceil(solid_fraction * 3 * float(np.prod(_cells(grid)[1])) / sphere)) + 2


def needs_rebuild(position, reference, movable, grid: Grid):
    """True once a movable particle has moved more than skin/2 since the list was built,
    relative to the movable particles' common shift.

    The list stays valid while every pair's distance has changed by less than the skin, and
    |d_i - d_j| <= |d_i - c| + |d_j - c| for the displacements d since the build and any vector c.
    Here c is the midrange of the displacements (per component), so a chute flow that moves as
    a whole rebuilds only when it shears or spreads by the skin, not whenever it has advanced
    by half of it. Along periodic axes a displacement is taken to its nearest image.
    """
    moved = minimum_image(position - grid.origin - reference, grid)
    big = jnp.asarray(jnp.inf, moved.dtype)
    low = jnp.min(jnp.where(movable[:, None], moved, big), axis=0)
    high = jnp.max(jnp.where(movable[:, None], moved, -big), axis=0)
    shift = jnp.where(jnp.any(movable), 0.5 * (low + high), 0.0)
    apart = jnp.sum((moved - shift) ** 2, axis=-1)
    return jnp.any(movable & (apart > (grid.skin / 2) ** 2))


def compact(mask, capacity):
    """The flat indices (row * K + column, ascending) of the True entries of mask (N, K) or (P,),
    in an array of `capacity` filled with mask.size past the last one; and how many there are.

    Same as jnp.nonzero(mask.ravel(), size=capacity), 2-3x faster on CPU: the prefix sum along
    the (short) rows is unrolled, only the (N,) row totals go through cumsum (a flat mask is
    cut into rows of COMPACT_ROW).
    """
    if mask.ndim == 1:
        size = mask.shape[0]
        rows = -(-size // COMPACT_ROW)
        padded = jnp.pad(mask, (0, rows * COMPACT_ROW - size)).reshape(rows, COMPACT_ROW)
        out, count = compact(padded, capacity)
        return jnp.minimum(out, size), count
    n, k = mask.shape
    within = running_count(mask, axis=1)  # inclusive prefix per row
    row_total = within[:, -1]
    row_start = jnp.cumsum(row_total) - row_total
    place = jnp.where(mask, row_start[:, None] + within - 1, capacity)
    flat = jnp.arange(n * k, dtype=jnp.int32)
    out = jnp.full((capacity,), n * k, jnp.int32).at[place.ravel()].set(flat, mode="drop")
    return out, row_start[-1] + row_total[-1]


def canonical(i, j, n):
    """Pairs (i, j) (P,) of n particles, the padding (n, n), as (lower, higher), sorted by both:
    one sort of one integer per pair, lower * (n + 1) + higher. (A sort on the two keys,
    lax.sort(num_keys=2), cost 5-6 times more on this project's CPU: experiments/tools/list_build_cost.py.)"""
    key_type = jnp.int32 if (n + 1) ** 2 < 2**31 else jnp.int64
    key = jnp.sort(jnp.minimum(i, j).astype(key_type) * (n + 1) + jnp.maximum(i, j))
    return (key // (n + 1)).astype(jnp.int32), (key % (n + 1)).astype(jnp.int32)


def _pair_key(i, j, n):
    """One integer per unordered pair {i, j} of n particles."""
    key_type = jnp.int32 if n * n < 2**31 else jnp.int64
    return jnp.minimum(i, j).astype(key_type) * n + jnp.maximum(i, j)


def remap_pairs(pair, old_idx, new_idx, n, capacity=None):
    """A contact state `pair` ({name: (P_old, ...)}, aligned with old_idx (2, P_old)) aligned
    with new_idx (2, P_new) instead, lists of n particles in canonical order (i < j).

    A pair found in both lists keeps its values; a new pair starts from zero. Only places with
    a non-zero state (open contacts, at most `capacity`; default all) are carried, in the old
    list's order, which is that of their pairs (canonical: `build`, `in_play.gather` and
    `scatter` and `model.fit` keep it), and each looks itself up in the new list, which is in
    canonical order too (O(capacity log P_new); no sort; the open contacts are a few of the
    pairs, and a search of each new pair among them cost 4-5 x as many steps).
    """
    p_old = old_idx.shape[1]
    capacity = max(1, p_old if capacity is None else min(capacity, p_old))  # at least one place to look up
    slot, _ = compact(open_contacts(pair), capacity)  # ascending places: ascending pairs, then padding
    live = slot < p_old
    slot = jnp.where(live, slot, 0)
    i, j = old_idx[0, slot], old_idx[1, slot]
    live = live & (i < n) & (j < n)
    key = _pair_key(i, j, n)
    key = jnp.where(live, key, jnp.iinfo(key.dtype).max)
    new_key = _pair_key(*new_idx, n)  # ascending; its padding (n, n) above every live pair's key
    p_new = new_key.shape[0]
    at = jnp.minimum(jnp.searchsorted(new_key, key), p_new - 1)  # each open contact's place in the new list
    where = jnp.where(live & (new_key[at] == key), at, p_new)

    def carry(x):
        return jnp.zeros((p_new, *x.shape[1:]), x.dtype).at[where].set(x[slot], mode="drop")

    return map_pairs(carry, pair)


def rebuild(fn_update, nbrs, pair, position, grid: Grid, capacity=None, radius=None):
    """Rebuild `nbrs` on `position` (with `radius`: reach by pair, see `allocate`) and carry the
    contact state `pair` (at most `capacity` open contacts) to the new places."""
    new = fn_update(position - grid.origin, nbrs, radius=radius)
    return new, remap_pairs(pair, nbrs.idx, new.idx, position.shape[0], capacity)


def overflowed(nbrs):
    """True if the list ran out of room for pairs, or of room in a row of cells, since it was allocated."""
    return jax.device_get(nbrs.did_buffer_overflow)
