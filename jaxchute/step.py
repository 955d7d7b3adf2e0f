"""One time step of velocity Verlet with spins (LIGGGHTS `fix nve/sphere`), in two halves:

    advance:   v += dt/2 F/m;  w += dt/2 T/I;  x += dt v;  release, exit, loss
    (the caller rebuilds the neighbour list here when it must)
    interact:  forces and torques at the new x;  v += dt/2 F/m;  w += dt/2 T/I

Splitting the step at the rebuild lets a batch of cases decide one rebuild for all of them.
Forces act on FLOWING particles only. The neighbour list holds each pair once (neighbors.py):
the law runs once per touching pair, and its force is added to one particle and subtracted from
the other, so pair forces are exactly opposite.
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
    """Force (N, 3), torque (N, 3) and new history (P, 3) of the particle-particle contacts of
    the pairs idx (2, P) (neighbors.py), and whether more than `capacity` pairs were touching.

    Only a few of the listed pairs touch at any time, so the touching pairs are first gathered
    into a list of `capacity` contacts and the contact law runs on that list.
    A WAITING particle is an obstacle moving at the insertion velocity, as in LIGGGHTS's
    insert/stream: it pushes FLOWING particles and is not pushed (`interact` drops its force);
    two waiting particles never interact.
    """
    n, p = state.position.shape[0], idx.shape[1]
    # 1 waiting, 2 flowing, 0 gone: a pair interacts where the product is at least 2
    kind = jnp.where(state.status == WAITING, 1.0, jnp.where(state.status == FLOWING, 2.0, 0.0))
    reach_table = jnp.concatenate([state.position, particles.radius[:, None], kind[:, None]], axis=1)
    valid = idx[0] < n
    end_i, end_j = jax.lax.optimization_barrier((reach_table[jnp.minimum(idx[0], n - 1)],
                                                 reach_table[jnp.minimum(idx[1], n - 1)]))   # (P, 5) each
    dist2 = sum((end_i[:, a] - end_j[:, a]) ** 2 for a in range(3))   # by component: faster on CPU
    reach = end_i[:, 3] + end_j[:, 3]
    touching = valid & (end_i[:, 4] * end_j[:, 4] >= 2.0) & (dist2 < reach**2)

    slot, n_touching = compact(touching, capacity)
    live = slot < p
    slot = jnp.where(live, slot, 0)
    i = jnp.where(live, idx[0, slot], n - 1)                       # padding: the last particle, so i stays sorted
    j = jnp.where(live, idx[1, slot], n - 1)
    body_table = jnp.concatenate([state.position, state.velocity, state.spin,
                                  particles.radius[:, None], particles.mass[:, None]], axis=1)
    t_i, t_j = jax.lax.optimization_barrier((body_table[i], body_table[j]))   # one gather of rows per side
    p_i, v_i, w_i, r_i, m_i = t_i[:, 0:3], t_i[:, 3:6], t_i[:, 6:9], t_i[:, 9], t_i[:, 10]
    p_j, v_j, w_j, r_j, m_j = t_j[:, 0:3], t_j[:, 3:6], t_j[:, 6:9], t_j[:, 9], t_j[:, 10]
    gap = p_i - p_j                    # from j to i
    dist2 = jnp.sum(gap * gap, axis=-1)
    dist = jnp.sqrt(jnp.where(live, dist2, 1.0))
    normal = gap / dist[:, None]
    overlap = jnp.where(live, r_i + r_j - dist, 0.0)
    lever_i = r_i - 0.5 * overlap
    lever_j = r_j - 0.5 * overlap
    rolling = lever_i[:, None] * w_i + lever_j[:, None] * w_j
    velocity = v_i - v_j - _cross(rolling, normal)
    material = _pick(model.pair_material, particles.species[i], particles.species[j])
    history = state.pair_history[slot]
    f_normal, f_tangent, history = contact.hertz_history(
        overlap, normal, velocity, history, r_i * r_j / (r_i + r_j), m_i * m_j / (m_i + m_j),
        material, model.dt)
    # On j the force is -F, at the lever arm lever_j along +normal: its torque is -lever_j n x Ft.
    f_pair = f_normal + f_tangent
    n_cross_t = _cross(normal, f_tangent)
    force = (jax.ops.segment_sum(f_pair, i, num_segments=n, indices_are_sorted=True)
             - jax.ops.segment_sum(f_pair, j, num_segments=n))
    torque = -(jax.ops.segment_sum(lever_i[:, None] * n_cross_t, i, num_segments=n, indices_are_sorted=True)
               + jax.ops.segment_sum(lever_j[:, None] * n_cross_t, j, num_segments=n))
    new_history = jnp.zeros((p, 3), history.dtype).at[jnp.where(live, slot, p)].set(history, mode="drop")
    return force, torque, new_history, n_touching > capacity


def wall_forces(state: State, particles: Particles, model: Model, capacity: int):
    """Force, torque and new wall history (N, 2, 3) of the half-pipe and end-wall contacts, and
    whether more than `capacity` particles touched the half-pipe.

    Few particles touch a wall at a time (81 of 2000 in the paper case's flow at 30 degrees), so
    the particles touching the half-pipe are gathered into a list of `capacity` contacts, as the
    pairs are. The end wall z = 0 is evaluated only in steps where a flowing particle is within
    its radius of it (in a batch of cases, jax turns the `lax.cond` into both branches).
    """
    n = state.position.shape[0]
    flowing = state.status == FLOWING
    radius = particles.radius

    def one_wall(overlap, normal, history, who):
        """The law on the contacts of particles `who` (normal: wall -> particle)."""
        r, spin = radius[who], state.spin[who]
        lever = r - 0.5 * jnp.maximum(overlap, 0.0)
        velocity = state.velocity[who] - _cross(lever[:, None] * spin, normal)
        f_normal, f_tangent, xi = contact.hertz_history(
            overlap, normal, velocity, history, r, particles.mass[who],
            _pick(model.wall_material, particles.species[who]), model.dt)
        return f_normal + f_tangent, -lever[:, None] * _cross(normal, f_tangent), xi

    overlap, normal = chute.pipe_contact(state.position, radius, model.pipe_radius, model.length)
    touching = flowing & (overlap > 0)
    who, n_touching = compact(touching[:, None], capacity)         # (capacity,) particle indices
    live = who < n
    who = jnp.where(live, who, n - 1)                              # padding last: who stays sorted
    force, torque, xi = one_wall(jnp.where(live, overlap[who], 0.0), normal[who],
                                 state.wall_history[who, 0], who)
    pipe = (jax.ops.segment_sum(force, who, num_segments=n, indices_are_sorted=True),
            jax.ops.segment_sum(torque, who, num_segments=n, indices_are_sorted=True),
            jnp.zeros((n, 3), xi.dtype).at[jnp.where(live, who, n)].set(xi, mode="drop"))

    def end_wall():
        overlap, normal = chute.end_wall_contact(state.position, radius, model.pipe_radius)
        return one_wall(jnp.where(flowing, overlap, 0.0), normal, state.wall_history[:, 1], jnp.arange(n))

    near_end = jnp.any(flowing & (state.position[:, 2] < radius))
    end = jax.lax.cond(near_end, end_wall, lambda: (jnp.zeros_like(state.position),) * 3)  # no contact, no history
    return (pipe[0] + end[0], pipe[1] + end[1], jnp.stack([pipe[2], end[2]], axis=1),
            n_touching > capacity)


def interact(state: State, particles: Particles, idx, gravity, model: Model, capacity: int) -> State:
    """Forces at the current positions (half-step velocities), then the second half kick.
    `capacity`: room for this many touching pairs, and as many particles touching the half-pipe."""
    flowing = (state.status == FLOWING)[:, None]
    f_pair, t_pair, pair_history, overflow = pair_forces(state, particles, idx, model, capacity)
    f_wall, t_wall, wall_history, wall_overflow = wall_forces(state, particles, model, capacity)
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
        contact_overflow=state.contact_overflow | overflow | wall_overflow,
        fault_step=jnp.where(first, state.step, state.fault_step),
        fault_particle=jnp.where(first, worst, state.fault_particle),
        # a diagnostic with no derivative: sqrt'(0) of a parked particle would put NaN into grad
        fault_speed=jnp.where(first, jax.lax.stop_gradient(jnp.sqrt(speed2[worst])), state.fault_speed))
