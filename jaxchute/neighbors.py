"""Neighbour lists (jax-md Dense, in free space) and the tangential history that rides on them.

jax-md decides rebuilds itself inside `lax.cond`; here the decision is taken outside
(`needs_rebuild`) so that a batch of cases can decide once for all of them (design.md, part 7),
and the list is built with `dr_threshold = 0`, which makes jax-md's `update` always rebuild.
The list holds every pair closer than `cutoff = 2 r_max + skin`; it stays valid while no
particle that can still touch anything has moved more than skin / 2 since the last build.

The history of a pair contact lives in the slot (i, k) of the list where partner idx[i, k]
sits; `remap_history` carries each value to the partner's new slot after a rebuild.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import partition, space


class Grid(NamedTuple):
    """The box the list's cell grid covers (m): lower corner and size; cutoff and skin (m)."""

    origin: np.ndarray
    size: np.ndarray
    cutoff: float
    skin: float


def neighbor_fn(grid: Grid):
    """jax-md's Dense neighbour-list functions for positions given relative to grid.origin.

    jax-md's `allocate` makes new cell-list functions at every call and a list carries them as
    static pytree data, so lists of two allocations would look different to `jax.jit` and every
    new inflow would recompile the run. They depend only on the box and the cutoff, fixed here:
    every list of this neighbor_fn carries the first one's.
    """
    displacement, _ = space.free()
    fns = partition.neighbor_list(
        displacement, jnp.asarray(grid.size), grid.cutoff, dr_threshold=0.0,
        capacity_multiplier=1.0, format=partition.Dense)
    shared = []

    def allocate(position, extra_capacity=0, **kwargs):
        nbrs = fns.allocate(position, extra_capacity, **kwargs)
        if nbrs.cell_list_fn is not None:
            shared[:] = shared or [nbrs.cell_list_fn]
            nbrs = dataclasses.replace(nbrs, cell_list_fn=shared[0])
        return nbrs

    return partition.NeighborListFns(allocate, fns.update)


def allocate(fn, grid: Grid, position, max_neighbors, cell_capacity):
    """A list with room for `max_neighbors` partners per particle and `cell_capacity`
    particles per cell, built on `position` (m). The sizes are set, not inferred from the
    start (which is sparse): see `capacity_estimate`; overflow recovery handles the rest."""
    sized = fn.allocate(jnp.asarray(position) - grid.origin)
    sized = dataclasses.replace(sized, max_occupancy=int(max_neighbors), cell_list_capacity=int(cell_capacity))
    return fn.update(jnp.asarray(position) - grid.origin, sized)


def capacity_estimate(grid: Grid, smallest_radius, solid_fraction=0.35):
    """(neighbours, particles per cell) of the smallest spheres at `solid_fraction`:
    solid_fraction * (volume / sphere volume). A start: the lists grow on overflow, and an
    engine keeps what it learned for its next runs."""
    sphere = 4.0 / 3.0 * np.pi * smallest_radius**3
    neighbours = solid_fraction * 4.0 / 3.0 * np.pi * grid.cutoff**3 / sphere
    cell = float(np.min(grid.size / np.floor(grid.size / grid.cutoff)))
    per_cell = solid_fraction * cell**3 / sphere
    return int(np.ceil(neighbours)), int(np.ceil(per_cell)) + 2


def needs_rebuild(position, reference, movable, grid: Grid):
    """True once a movable particle has moved more than skin/2 since the list was built."""
    moved = jnp.sum((position - grid.origin - reference) ** 2, axis=-1)
    return jnp.any(movable & (moved > (grid.skin / 2) ** 2))


def compact(mask, capacity):
    """The flat indices (row * K + column, ascending) of the True entries of mask (N, K), in an
    array of `capacity` filled with N * K past the last one; and how many there are.

    Same as jnp.nonzero(mask.ravel(), size=capacity), 2-3x faster on CPU: the prefix sum along
    the (short) rows is unrolled, only the (N,) row totals go through cumsum.
    """
    n, k = mask.shape
    count = mask.astype(jnp.int32)
    within = [count[:, 0]]
    for column in range(1, k):
        within.append(within[-1] + count[:, column])
    within = jnp.stack(within, axis=1)                              # inclusive prefix per row
    row_total = within[:, -1]
    row_start = jnp.cumsum(row_total) - row_total
    place = jnp.where(mask, row_start[:, None] + within - 1, capacity)
    flat = jnp.arange(n * k, dtype=jnp.int32)
    out = jnp.full((capacity,), n * k, jnp.int32).at[place.ravel()].set(flat, mode="drop")
    return out, row_start[-1] + row_total[-1]


def remap_history(history, old_idx, new_idx, capacity=None):
    """history (N, K_old, 3) aligned with old_idx (N, K_old) -> aligned with new_idx (N, K_new).

    A partner found in both lists keeps its value; a new partner starts from zero. Only slots
    with a non-zero history (open contacts, at most `capacity`; default all slots) are looked
    up, each against its row of the new list: O(capacity K_new), not O(N K_old K_new).
    """
    n, k_old = old_idx.shape
    k_new = new_idx.shape[1]
    capacity = n * k_old if capacity is None else capacity
    slot, _ = compact(jnp.any(history != 0, axis=-1), capacity)
    live = slot < n * k_old
    slot = jnp.where(live, slot, 0)
    row, partner = slot // k_old, old_idx.ravel()[slot]
    same = new_idx[row] == partner[:, None]                       # (capacity, K_new)
    found = live & (partner < n) & jnp.any(same, axis=-1)
    target = jnp.where(found, row * k_new + jnp.argmax(same, axis=-1), n * k_new)
    values = history.reshape(n * k_old, 3)[slot]
    return jnp.zeros((n * k_new, 3), history.dtype).at[target].set(values, mode="drop").reshape(n, k_new, 3)


def rebuild(fn_update, nbrs, history, position, grid: Grid, capacity=None):
    """Rebuild `nbrs` on `position` and carry `history` (at most `capacity` open contacts) to the new slots."""
    new = fn_update(position - grid.origin, nbrs)
    return new, remap_history(history, nbrs.idx, new.idx, capacity)


def overflowed(nbrs):
    """True if the list or its cell list ran out of room since it was allocated."""
    return jax.device_get(nbrs.did_buffer_overflow)
