"""The pytrees a run carries: `Particles` (fixed per case) and `State` (what each step changes).

Contact state is generic: `State.pair` holds the contact law's per-pair fields, one row per
pair of the neighbour list (P, ...), and `State.wall` the same per particle and wall
(N, W, ...). Rebuilds, subsets and padding handle every field alike (`map_pairs`), so a new
state variable of a contact law is one more entry of its `state_sizes`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


def pytree(cls):
    """`cls` as a frozen dataclass registered as a JAX pytree whose leaves are its fields, in
    order, with `set(**changes)`: a copy with those fields replaced (`dataclasses.replace`).
    The project's own (jax-md's decorator would import all of jax-md, ~7 s: docs/measurements.md)."""

    def replaced(self, **changes):
        return dataclasses.replace(self, **changes)

    cls.set = replaced
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


# Particle status. A WAITING particle moves at the insertion velocity, touches nothing and is
# released (FLOWING) when it crosses the insertion face; EXITED and LOST particles are parked;
# a FROZEN particle (the periodic chute's rough base) never moves: FLOWING particles touch it
# as a sphere of infinite mass.
WAITING, FLOWING, EXITED, LOST, FROZEN = 0, 1, 2, 3, 4


@pytree
class Particles:
    """Per particle (N,): radius (m), mass (kg), moment of inertia (kg m^2), species index,
    the step at which it is released and its release time (s), its place at t = 0 (N, 3) (m)
    and its parking place (N, 3) (m) once it has left."""

    radius: jnp.ndarray
    mass: jnp.ndarray
    inertia: jnp.ndarray
    species: jnp.ndarray
    release_step: jnp.ndarray
    release_time: jnp.ndarray
    origin: jnp.ndarray
    parking: jnp.ndarray


@pytree
class State:
    """Everything that changes from step to step.

    position, velocity, spin (rad/s), force (N), torque (N m): (N, 3) at the end of a step.
    pair: the contact law's state per pair of the neighbour list, {name: (P, ...)}
        (Hertz with history: "history", the tangential displacement (m) of the pair's first
        particle relative to its second).
    wall: the same per particle and wall, {name: (N, W, ...)}.
    status: (N,) WAITING / FLOWING / EXITED / LOST / FROZEN.
    exit_time (s), exit_velocity (m/s), exit_position (m): set when a particle crosses the exit
        plane (domain.py; a chute's z = L).
    step: steps done. n_rebuilds: neighbour-list builds so far.
    fault_step, fault_particle, fault_speed: first step, particle and its speed (m/s) with a NaN
        or a runaway speed (-1: none).
    contact_peak: the most touching pairs in a step since the chunk began: the room the pairs'
        contact list needs. Above its room the list overflowed (it stays at the first such
        step's count: the steps past it miss contacts).
    wall_peak: the same of the walls' contact lists: the most particles touching one listed
        wall, or a mesh's touching candidate pairs, in a step.
    list_peak: the most pairs a neighbour list held after a rebuild since the chunk began: the
        room the lists need (an overflowing list sets its error code instead).
    facets: (N, K) int32, a mesh wall's candidate facets per particle, ascending, padded with
        the facet count T (mesh.py; K = 0 without a mesh); their contact state is the last K
        slots of `wall`. facet_reference: (N, 3) m, the positions they were found at.
    facet_peak: the most facets one particle had within reach at a build since the chunk
        began (above K: the candidates overflowed). facet_pair_peak: the most candidate pairs
        (particle, facet) of flowing particles in a step since the chunk began (their room:
        `Capacities.facet_pair_room`). facet_spill_peak: the most particles in the facet
        table's wide cells at a build since the chunk began (their room: `Capacities.facet_spill`).
    """

    position: jnp.ndarray
    velocity: jnp.ndarray
    spin: jnp.ndarray
    force: jnp.ndarray
    torque: jnp.ndarray
    pair: dict
    wall: dict
    status: jnp.ndarray
    exit_time: jnp.ndarray
    exit_velocity: jnp.ndarray
    exit_position: jnp.ndarray
    step: jnp.ndarray
    n_rebuilds: jnp.ndarray
    fault_step: jnp.ndarray
    fault_particle: jnp.ndarray
    fault_speed: jnp.ndarray
    contact_peak: jnp.ndarray
    wall_peak: jnp.ndarray
    list_peak: jnp.ndarray
    facets: jnp.ndarray
    facet_reference: jnp.ndarray
    facet_peak: jnp.ndarray
    facet_pair_peak: jnp.ndarray
    facet_spill_peak: jnp.ndarray


def map_pairs(fn, pair: dict) -> dict:
    """`fn` applied to every per-pair field (P, ...) of a contact state."""
    return jax.tree_util.tree_map(fn, pair)


def open_contacts(pair: dict):
    """(P,) True where any per-pair field is non-zero: a contact that carries state."""
    flags = [jnp.any(x.reshape(x.shape[0], -1) != 0, axis=-1) for x in jax.tree_util.tree_leaves(pair)]
    return jnp.any(jnp.stack(flags), axis=0)


def waiting_position(particles: Particles, velocity, step, dt):
    """Where a waiting particle is after `step` steps of `dt` s: its place at t = 0 moved at its
    (constant) insertion velocity. One closed form wherever a run moves a waiting particle, so
    that its place does not depend on how many steps it was moved at a time."""
    elapsed = step.astype(particles.origin.dtype) * jnp.asarray(dt, particles.origin.dtype)
    return particles.origin + elapsed * velocity
