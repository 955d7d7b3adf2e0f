"""One time step of velocity Verlet with spins (LIGGGHTS `fix nve/sphere`), in two halves:

    advance:   v += dt/2 F/m;  w += dt/2 T/I;  x += dt v;  release, exit, loss
    (the caller rebuilds the neighbour list here when it must)
    interact:  forces and torques at the new x;  v += dt/2 F/m;  w += dt/2 T/I

Splitting the step at the rebuild lets a batch of cases decide one rebuild for all of them.
Forces act on FLOWING particles only; every pair is computed from both sides (i, k) and (j, k'),
which keeps each particle's sum a gather (no scatter) and the pair forces exactly opposite.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from jaxchute import chute, contact
from jaxchute.neighbors import Grid, compact
from jaxchute.state import EXITED, FLOWING, LOST, WAITING, Particles, State


@dataclass(frozen=True, eq=False)
class Model:
    """The static description of a case (everything but the angle and the inflow)."""

    dt: float
    pipe_radius: float
    length: float
    grid: Grid
    pair_material: contact.Material   # (S, S) arrays, by species pair
    wall_material: contact.Material   # (S,) arrays, by species (particle against wall)
    max_speed: float                  # m/s; faster means a blow-up
    dtype: object


def _cross(a, b):
    return jnp.cross(a, b)


def advance(state: State, particles: Particles, model: Model) -> State:
    """First half kick and drift; then release, exit (time interpolated in the step) and loss."""
    dt = model.dt
    half = 0.5 * dt
    velocity = state.velocity + half * state.force / particles.mass[:, None]
    spin = state.spin + half * state.torque / particles.inertia[:, None]
    position = state.position + dt * velocity
    step = state.step + 1

    status = jnp.where((state.status == WAITING) & (step >= particles.release_step), FLOWING, state.status)
    flowing = status == FLOWING
    z_old, z_new = state.position[:, 2], position[:, 2]
    exits = flowing & (z_new >= model.length)
    fraction = (model.length - z_old) / jnp.where(exits, z_new - z_old, 1.0)
    exit_time = jnp.where(exits, (state.step + fraction) * dt, state.exit_time)
    exit_velocity = jnp.where(exits[:, None], velocity, state.exit_velocity)
    lo = model.grid.origin
    hi = model.grid.origin + model.grid.size
    outside = jnp.any((position < lo) | (position >= hi), axis=-1)
    lost = flowing & ~exits & (chute.over_the_rim(position, model.pipe_radius) | outside)
    status = jnp.where(exits, EXITED, jnp.where(lost, LOST, status))

    gone = (exits | lost)[:, None]
    return state.set(
        position=jnp.where(gone, particles.parking, position),
        velocity=jnp.where(gone, 0.0, velocity),
        spin=jnp.where(gone, 0.0, spin),
        status=status, exit_time=exit_time, exit_velocity=exit_velocity, step=step)


def _pick(material: contact.Material, *index):
    return contact.Material(*(field[index] for field in material))


def pair_forces(state: State, particles: Particles, idx, model: Model, capacity: int):
    """Force (N, 3), torque (N, 3) and new history (N, K, 3) of the particle-particle contacts,
    and whether more than `capacity` slots were touching.

    Only a few of the K slots of a row touch at any time, so the touching slots are first
    gathered into a list of `capacity` contacts and the contact law runs on that list.
    A WAITING particle is an obstacle moving at the insertion velocity, as in LIGGGHTS's
    insert/stream: it pushes FLOWING particles and is not pushed (`interact` drops its force);
    two waiting particles never interact.
    """
    n, k = idx.shape
    solid = state.status <= FLOWING
    waiting = state.status == WAITING
    valid = idx < n
    partner = jnp.where(valid, idx, 0)
    gap = state.position[:, None, :] - state.position[partner]
    reach = particles.radius[:, None] + particles.radius[partner]
    pair = valid & solid[:, None] & solid[partner] & ~(waiting[:, None] & waiting[partner])
    touching = pair & (jnp.sum(gap * gap, axis=-1) < reach**2)

    slot, n_touching = compact(touching, capacity)
    live = slot < n * k
    slot = jnp.where(live, slot, 0)
    i, j = slot // k, partner.ravel()[slot]
    gap = state.position[i] - state.position[j]                    # from j to i
    dist2 = jnp.sum(gap * gap, axis=-1)
    dist = jnp.sqrt(jnp.where(live, dist2, 1.0))
    normal = gap / dist[:, None]
    r_i, r_j = particles.radius[i], particles.radius[j]
    overlap = jnp.where(live, r_i + r_j - dist, 0.0)
    lever_i = r_i - 0.5 * overlap
    lever_j = r_j - 0.5 * overlap
    rolling = lever_i[:, None] * state.spin[i] + lever_j[:, None] * state.spin[j]
    velocity = state.velocity[i] - state.velocity[j] - _cross(rolling, normal)
    m_i, m_j = particles.mass[i], particles.mass[j]
    material = _pick(model.pair_material, particles.species[i], particles.species[j])
    history = state.pair_history.reshape(n * k, 3)[slot]
    f_normal, f_tangent, history = contact.hertz_history(
        overlap, normal, velocity, history, r_i * r_j / (r_i + r_j), m_i * m_j / (m_i + m_j),
        material, model.dt)
    force = jax.ops.segment_sum(f_normal + f_tangent, i, num_segments=n, indices_are_sorted=True)
    torque = jax.ops.segment_sum(-lever_i[:, None] * _cross(normal, f_tangent), i, num_segments=n,
                                 indices_are_sorted=True)
    new_history = jnp.zeros((n * k, 3), history.dtype).at[jnp.where(live, slot, n * k)].set(history, mode="drop")
    return force, torque, new_history.reshape(n, k, 3), n_touching > capacity


def wall_forces(state: State, particles: Particles, model: Model):
    """Force, torque and new wall history (N, 2, 3) of the half-pipe and end-wall contacts."""
    flowing = state.status == FLOWING
    radius = particles.radius
    pipe = chute.pipe_contact(state.position, radius, model.pipe_radius, model.length)
    end = chute.end_wall_contact(state.position, radius, model.pipe_radius)
    overlap = jnp.stack([pipe[0], end[0]], axis=1)                 # (N, 2)
    overlap = jnp.where(flowing[:, None], overlap, 0.0)
    normal = jnp.stack([pipe[1], end[1]], axis=1)                  # (N, 2, 3), wall -> particle
    lever = radius[:, None] - 0.5 * jnp.maximum(overlap, 0.0)
    velocity = state.velocity[:, None, :] - _cross(lever[..., None] * state.spin[:, None, :], normal)
    material = _pick(model.wall_material, particles.species[:, None])
    f_normal, f_tangent, history = contact.hertz_history(
        overlap, normal, velocity, state.wall_history, radius[:, None], particles.mass[:, None],
        material, model.dt)
    force = jnp.sum(f_normal + f_tangent, axis=1)
    torque = jnp.sum(-lever[..., None] * _cross(normal, f_tangent), axis=1)
    return force, torque, history


def interact(state: State, particles: Particles, idx, gravity, model: Model, capacity: int) -> State:
    """Forces at the current positions (half-step velocities), then the second half kick.
    `capacity`: room for this many touching neighbour slots (twice the pair contacts)."""
    flowing = (state.status == FLOWING)[:, None]
    f_pair, t_pair, pair_history, overflow = pair_forces(state, particles, idx, model, capacity)
    f_wall, t_wall, wall_history = wall_forces(state, particles, model)
    force = jnp.where(flowing, f_pair + f_wall + particles.mass[:, None] * gravity, 0.0)
    torque = jnp.where(flowing, t_pair + t_wall, 0.0)
    half = 0.5 * model.dt
    velocity = state.velocity + half * force / particles.mass[:, None]
    spin = state.spin + half * torque / particles.inertia[:, None]

    speed2 = jnp.sum(velocity * velocity, axis=-1)
    bad = flowing[:, 0] & ~(jnp.all(jnp.isfinite(state.position), axis=-1) & (speed2 <= model.max_speed**2))
    first = (state.fault_step < 0) & jnp.any(bad)
    worst = jnp.argmax(bad).astype(jnp.int32)
    return state.set(
        velocity=velocity, spin=spin, force=force, torque=torque,
        pair_history=pair_history, wall_history=wall_history,
        contact_overflow=state.contact_overflow | overflow,
        fault_step=jnp.where(first, state.step, state.fault_step),
        fault_particle=jnp.where(first, worst, state.fault_particle),
        # a diagnostic with no derivative: sqrt'(0) of a parked particle would put NaN into grad
        fault_speed=jnp.where(first, jax.lax.stop_gradient(jnp.sqrt(speed2[worst])), state.fault_speed))
