"""The particles in play in a chunk, and the subset of the particles a chunk runs on.

A step costs in proportion to the particles it holds, whether they flow or not: 0.10 ms for
250, 0.38 ms for 1000 and 0.55-0.68 ms for 2000 on this 2-core CPU
(experiments/tools/step_cost_by_phase.py). Most of a run's particles are out of play most of the
time: early on they wait far behind the insertion face, at the end they are parked past the
exit. So each chunk runs on a subset:

- in play: every FLOWING and FROZEN particle, and every WAITING one that a flowing particle could reach
  during the chunk (below);
- the subset: those, filled up with other particles (parked ones first, then waiting ones) to
  the smallest of a few sizes (`sizes`) that holds them, so that a run compiles a chunk once per
  size, not once per count. Fillers are simulated like every other particle; they touch nothing.

Which waiting particles a flowing one can reach. A waiting particle moves at the insertion
velocity; with v_z > 0 it is never farther along z during a chunk than where it is at the
chunk's end, z_end. It is in play if z_end + r >= cut, cut being SLACK behind the lowest z - r
of the flowing particles (or the insertion face, if lower) at the chunk's start. `limit`, the
largest z_end + r of the waiting particles out of play, is then below every flowing particle's
z - r at the start, and a flowing particle j touches a waiting particle i only if
z_j - r_j < z_i + r_i. So while every flowing particle keeps z - r >= limit, no particle out of
play is touched: the chunk checks this at every step (`reached`), and the caller reruns a chunk
that fails it with every waiting particle in play. Particles out of play are left out of the
rebuild criterion as well (they touch nothing, so their list entries may go stale).

The subset's neighbour list is built at its chunk's first step: between chunks only the open
contacts (the pairs with a contact state) are kept, in the list of every particle
(`gather`, `scatter`). One build per chunk of ~2000 steps, against a rebuild every ~60 steps
in a flow.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxchute import neighbors
from jaxchute._jaxmd import partition
from jaxchute.state import (
    EXITED,
    FLOWING,
    FROZEN,
    LOST,
    WAITING,
    Particles,
    State,
    map_pairs,
    open_contacts,
    waiting_position,
)

SLACK = 0.002  # m; flowing particles rarely go back 2 mm in a chunk
# compiled sizes, as fractions of all particles: each costs a compilation (~5 s on this
# project's 2-core CPU), more than a size of 1/4 saved on the study's case (2.3 s of its steps at
# 30 degrees, against 6.3 s of its first run), and sizes of 1/8 and 3/4 before it
# (docs/measurements.md, "First results fast")
FRACTIONS = (1 / 2, 1)
ALIGN = 32  # sizes are multiples of this (or all particles)
STALE = 1e3  # m: spacing of the far references of `stale` rows


class Subset(NamedTuple):
    """One chunk's subset of a case (host arrays).

    index (M,): the particles held, ascending; in_play (M,): which of them are in play;
    limit: the largest z + r (m) a waiting particle out of play reaches in the chunk (-inf: none);
    outside (4,): how many of the particles not held are WAITING, FLOWING, EXITED, LOST.
    """

    index: np.ndarray
    in_play: np.ndarray
    limit: float
    outside: np.ndarray


def sizes(n):
    """The compiled subset sizes of a case of n particles, ascending (the last is n)."""
    return tuple(sorted({min(n, ALIGN * int(np.ceil(f * n / ALIGN))) for f in FRACTIONS}))


def size_for(count, n):
    """The smallest of `sizes(n)` that holds `count` particles."""
    return next(s for s in sizes(n) if s >= count)


def in_play(status, z, velocity_z, radius, horizon, face_z, everyone=False):
    """(N,) bool: the particles a chunk of `horizon` s must simulate; `everyone`: every waiting one
    too (the rerun after `reached`). Host arrays: status, z (m), v_z (m/s), radius (m) per particle."""
    flowing, waiting = status == FLOWING, status == WAITING
    touchable = flowing | (status == FROZEN)
    if everyone or np.any(velocity_z[waiting] <= 0):
        return touchable | waiting
    z_end = z + velocity_z * horizon
    cut = min(face_z, np.min(z[flowing] - radius[flowing], initial=np.inf)) - SLACK
    return touchable | (waiting & (z_end + radius >= cut))


def choose(status, z, velocity_z, radius, horizon, play, size):
    """The `Subset` of `size` particles holding those in `play` (N,), filled up with parked
    particles first (no neighbours), then with the waiting ones nearest the face."""
    waiting = status == WAITING
    z_end = z + velocity_z * horizon
    if play.sum() > size:
        raise ValueError(f"{int(play.sum())} particles in play do not fit a subset of {size}")
    # order of preference: in play, parked, then waiting by z_end descending
    group = np.where(play, 0, np.where(waiting, 2, 1))
    order = np.lexsort((-np.where(waiting, z_end, 0.0), group))
    index = np.sort(order[:size])
    held = np.zeros(len(status), bool)
    held[index] = True
    out = waiting & ~play
    limit = float(np.max(z_end[out] + radius[out], initial=-np.inf))
    return Subset(
        index.astype(np.int32),
        play[index],
        limit,
        np.bincount(status[~held], minlength=4)[[WAITING, FLOWING, EXITED, LOST]],
    )


def subsets(status, z, velocity_z, radius, horizon, face_z, everyone=False, active=None):
    """The `Subset`s of a batch of cases (host arrays (C, N)) for a chunk of `horizon` s: one
    size for all, the smallest of `sizes` that holds the particles in play of every case;
    `active` (C,) bool: the cases whose results count (default all; the others have nothing
    in play). Returns a Subset of (C, ...) arrays."""
    active = np.ones(len(status), bool) if active is None else active
    plays = [in_play(*case, horizon, face_z, everyone) & on for *case, on in zip(status, z, velocity_z, radius, active)]
    size = size_for(max(int(p.sum()) for p in plays), status.shape[1])
    chosen = [choose(*case, horizon, play, size) for *case, play in zip(status, z, velocity_z, radius, plays)]
    return Subset(*(np.stack(field) for field in zip(*chosen)))


def reached(state: State, particles: Particles, limit):
    """True if a flowing particle could touch a waiting particle out of play (z - r < limit)."""
    return jnp.any((state.status == FLOWING) & (state.position[:, 2] - particles.radius < limit))


def gather(state: State, particles: Particles, nbrs, index, max_pairs, row_capacity):
    """The rows `index` (M,) of a state and its particles, and a list of the subset with room
    for `max_pairs` pairs and `row_capacity` particles per row of cells. The list holds the open
    contacts among the rows (pairs with a contact state, renumbered into the subset) and `stale`
    references: the first step rebuilds it and carries their state over. It overflows if more
    contacts are open than it has room for."""
    n, m = state.position.shape[0], index.shape[0]
    place = jnp.full(n + 1, m, jnp.int32).at[index].set(jnp.arange(m, dtype=jnp.int32))
    pair = place[nbrs.idx]  # (2, P), m where not held
    open_ = (pair[0] < m) & (pair[1] < m) & open_contacts(state.pair)
    slot, count = neighbors.compact(open_, max_pairs)
    live = slot < open_.shape[0]
    slot = jnp.where(live, slot, 0)
    idx = jnp.where(live[None], pair[:, slot], m)
    contacts = map_pairs(lambda x: jnp.where(live.reshape((-1,) + (1,) * (x.ndim - 1)), x[slot], 0.0), state.pair)

    def rows(x):
        return x[index] if x.ndim else x

    part = jax.tree_util.tree_map(rows, state.set(pair=None))
    # a held particle out of play may have moved on since its facets were found: find them again
    part = part.set(facet_reference=stale(m, state.facet_reference.dtype, width=state.facet_reference.shape[-1]))
    error = partition.PartitionError(jnp.zeros((), jnp.uint8)).update(
        partition.PEC.NEIGHBOR_LIST_OVERFLOW, count > max_pairs
    )
    part_nbrs = nbrs.set(
        idx=idx,
        reference_position=stale(m, nbrs.reference_position.dtype),
        error=error,
        max_occupancy=int(max_pairs),
        cell_list_capacity=int(row_capacity),
    )
    return part.set(pair=contacts), jax.tree_util.tree_map(rows, particles), part_nbrs


def stale(n, dtype, xp=jnp, width: int = 3):
    """Reference positions (N, width) that make every row they are given rebuild at the next
    step: rows STALE m apart, far beyond any skin (neighbors.needs_rebuild). `xp`: jax.numpy
    (traced) or numpy (on the host, no compilation)."""
    return -STALE * xp.arange(1, n + 1, dtype=dtype)[:, None] * xp.ones(width, dtype)


def no_pairs(update_fn, n, max_pairs, row_capacity, dtype):
    """The list of every particle at a run's start (host arrays): room for `max_pairs` pairs and
    `row_capacity` particles per row of cells, no pair in it (no contact is open yet: each
    chunk builds its subset's list at its first step, `gather`), `stale` references. Nothing
    to compile or build (a built list of 10^6 particles took most of a run's start-up)."""
    return neighbors.flat_list(
        np.full((2, int(max_pairs)), n, np.int32),
        stale(n, dtype, np),
        partition.PartitionError(np.zeros((), np.uint8)),
        int(row_capacity),
        int(max_pairs),
        update_fn,
    )


def scatter(state: State, nbrs, part: State, part_nbrs, index, particles: Particles, dt):
    """`state` and its list `nbrs` with the subset `part` and its list (rows `index`) put back:
    the subset's pairs renumbered to all particles, with their contact state, in the room of
    `nbrs` (which must hold them: `Capacities.list_sizes`), and `stale` references. The
    particles not held touch nothing (their contact state is zero); the waiting ones among them
    move on to `waiting_position` at the subset's step (of `dt` s), the parked ones stay."""
    n, m = state.position.shape[0], index.shape[0]
    room, held = nbrs.idx.shape[1], part_nbrs.idx.shape[1]
    if held > room:
        raise ValueError(f"a subset's list of {held} pairs does not fit the list of all particles ({room})")
    waiting = (state.status == WAITING)[:, None]
    moved = waiting_position(particles, state.velocity, part.step, dt)
    state = state.set(position=jnp.where(waiting, moved, state.position))

    def put(full, rows):
        return full.at[index].set(rows) if full.ndim else rows

    merged = jax.tree_util.tree_map(put, state.set(pair=None), part.set(pair=None))
    merged = merged.set(
        fault_particle=jnp.where(
            part.fault_particle >= 0, index[jnp.maximum(part.fault_particle, 0)], part.fault_particle
        ),
        pair=map_pairs(lambda x: jnp.pad(x, ((0, room - held),) + ((0, 0),) * (x.ndim - 1)), part.pair),
    )
    pair = jnp.where(part_nbrs.idx < m, index[jnp.minimum(part_nbrs.idx, m - 1)], n)
    return merged, nbrs.set(
        idx=jnp.pad(pair, ((0, 0), (0, room - held)), constant_values=n),
        reference_position=stale(n, nbrs.reference_position.dtype),
        error=part_nbrs.error,
    )
