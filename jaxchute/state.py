"""The pytrees a run carries: `Particles` (fixed per case) and `State` (what each step changes)."""
from __future__ import annotations

import jax.numpy as jnp
from jax_md import dataclasses

# Particle status. A WAITING particle moves at the insertion velocity, touches nothing and is
# released (FLOWING) when it crosses the insertion face; EXITED and LOST particles are parked.
WAITING, FLOWING, EXITED, LOST = 0, 1, 2, 3


@dataclasses.dataclass
class Particles:
    """Per particle (N,): radius (m), mass (kg), moment of inertia (kg m^2), species index,
    the step at which it is released, its parking place (N, 3) (m) once it has left."""

    radius: jnp.ndarray
    mass: jnp.ndarray
    inertia: jnp.ndarray
    species: jnp.ndarray
    release_step: jnp.ndarray
    release_time: jnp.ndarray
    parking: jnp.ndarray


@dataclasses.dataclass
class State:
    """Everything that changes from step to step.

    position, velocity, spin (rad/s), force (N), torque (N m): (N, 3) at the end of a step.
    pair_history: (P, 3) tangential displacement (m) per pair of the neighbour list (neighbors.py).
    wall_history: (N, 2, 3) the same for the half-pipe and the end wall.
    status: (N,) WAITING / FLOWING / EXITED / LOST.
    exit_time (s), exit_velocity (m/s): set when a particle crosses z = L.
    step: steps done. n_rebuilds: neighbour-list builds so far.
    fault_step, fault_particle, fault_speed: first step, particle and its speed (m/s) with a NaN
        or a runaway speed (-1: none).
    contact_overflow: True once more slots touched than the contact list holds.
    """

    position: jnp.ndarray
    velocity: jnp.ndarray
    spin: jnp.ndarray
    force: jnp.ndarray
    torque: jnp.ndarray
    pair_history: jnp.ndarray
    wall_history: jnp.ndarray
    status: jnp.ndarray
    exit_time: jnp.ndarray
    exit_velocity: jnp.ndarray
    step: jnp.ndarray
    n_rebuilds: jnp.ndarray
    fault_step: jnp.ndarray
    fault_particle: jnp.ndarray
    fault_speed: jnp.ndarray
    contact_overflow: jnp.ndarray
