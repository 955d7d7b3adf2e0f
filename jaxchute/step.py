"""One time step of velocity Verlet with spins (LIGGGHTS `fix nve/sphere`), in two halves:

    advance:   v += dt/2 F/m;  w += dt/2 T/I;  x += dt v;  release, exit, loss
    (the caller rebuilds the neighbour list here when it must)
    interact:  forces and torques at the new x;  v += dt/2 F/m;  w += dt/2 T/I

Splitting the step at the rebuild lets a batch of cases decide one rebuild for all of them.
Forces act on FLOWING particles only. The neighbour list holds each pair once, in canonical
order (neighbors.py): the law runs once per touching pair, its force is added to one particle
and subtracted from the other (pair forces are exactly opposite), and the sums run over the
touching pairs in one order, whatever else the list holds.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxchute import domain, mesh, neighbors
from jaxchute.contact import Contact, Material, dot
from jaxchute.model import CaseInputs, Model
from jaxchute.neighbors import compact
from jaxchute.state import EXITED, FLOWING, FROZEN, LOST, WAITING, Particles, State, waiting_position


def advance(state: State, particles: Particles, model: Model) -> State:
    """First half kick and drift; then release, exit (time interpolated in the step) and loss
    (domain.leaving). A waiting particle's place is the closed form `waiting_position`."""
    dt = model.dt
    half = 0.5 * dt
    velocity = state.velocity + half * state.force / particles.mass[:, None]
    spin = state.spin + half * state.torque / particles.inertia[:, None]
    step = state.step + 1
    was_waiting = (state.status == WAITING)[:, None]
    position = jnp.where(was_waiting, waiting_position(particles, velocity, step, dt), state.position + dt * velocity)
    position = neighbors.wrap(position, model.domain.grid)  # into the box along periodic axes (periodic_bed.py)

    status = jnp.where((state.status == WAITING) & (step >= particles.release_step), FLOWING, state.status)
    out = domain.leaving(model.domain, state.position, position, status == FLOWING, state.exit_time)
    exit_time = jnp.where(out.exits, (state.step + out.fraction) * dt, state.exit_time)
    exit_velocity = jnp.where(out.exits[:, None], velocity, state.exit_velocity)
    crossing = state.position + out.fraction[:, None] * (position - state.position)
    exit_position = jnp.where(out.exits[:, None], crossing, state.exit_position)
    status = jnp.where(out.gone & out.exits, EXITED, jnp.where(out.lost, LOST, status))

    gone = out.gone[:, None]
    return state.set(
        position=jnp.where(gone, particles.parking, position),
        velocity=jnp.where(gone, 0.0, velocity),
        spin=jnp.where(gone, 0.0, spin),
        status=status,
        exit_time=exit_time,
        exit_velocity=exit_velocity,
        exit_position=exit_position,
        step=step,
    )


def _pick(material: Material, *index) -> Material:
    return Material(*(field[index] for field in material))


def pair_forces(state: State, particles: Particles, idx, model: Model, material: Material, capacity: int):
    """Force (N, 3), torque (N, 3) and new contact state {name: (P, ...)} of the
    particle-particle contacts of the pairs idx (2, P) (neighbors.py), and how many pairs
    touch (those past the first `capacity` are left out: an overflow). `material`: (S, S) by species pair.

    Only a few of the listed pairs touch at any time, so the touching pairs are first gathered
    into a list of `capacity` contacts and the contact law runs on that list.
    A WAITING particle is an obstacle moving at the insertion velocity, as in LIGGGHTS's
    insert/stream: it pushes FLOWING particles and is not pushed (`interact` drops its force);
    two waiting particles never interact. A FROZEN particle is such an obstacle at rest.
    """
    n, p = state.position.shape[0], idx.shape[1]
    # 1 waiting or frozen, 2 flowing, 0 gone: a pair interacts where the product is at least 2
    obstacle = (state.status == WAITING) | (state.status == FROZEN)
    kind = jnp.where(obstacle, 1.0, jnp.where(state.status == FLOWING, 2.0, 0.0))
    reach_table = jnp.concatenate([state.position, particles.radius[:, None], kind[:, None]], axis=1)
    valid = idx[0] < n
    end_i, end_j = jax.lax.optimization_barrier(
        (reach_table[jnp.minimum(idx[0], n - 1)], reach_table[jnp.minimum(idx[1], n - 1)])
    )  # (P, 5) each
    # by component: faster on CPU
    dist2 = sum(neighbors.component_gap(end_i[:, a], end_j[:, a], model.domain.grid, a) ** 2 for a in range(3))
    reach = end_i[:, 3] + end_j[:, 3]
    touching = valid & (end_i[:, 4] * end_j[:, 4] >= 2.0) & (dist2 < reach**2)

    slot, n_touching = compact(touching, capacity)
    live = slot < p
    slot = jnp.where(live, slot, 0)
    i = jnp.where(live, idx[0, slot], n - 1)  # padding: the last particle, so i stays sorted
    j = jnp.where(live, idx[1, slot], n - 1)
    body_table = jnp.concatenate(
        [state.position, state.velocity, state.spin, particles.radius[:, None], particles.mass[:, None]], axis=1
    )
    t_i, t_j = jax.lax.optimization_barrier((body_table[i], body_table[j]))  # one gather of rows per side
    p_i, v_i, w_i, r_i, m_i = t_i[:, 0:3], t_i[:, 3:6], t_i[:, 6:9], t_i[:, 9], t_i[:, 10]
    p_j, v_j, w_j, r_j, m_j = t_j[:, 0:3], t_j[:, 3:6], t_j[:, 6:9], t_j[:, 9], t_j[:, 10]
    gap = neighbors.minimum_image(p_i - p_j, model.domain.grid)  # from j to i
    dist2 = dot(gap, gap)
    dist = jnp.sqrt(jnp.where(live, dist2, 1.0))
    normal = gap / dist[:, None]
    overlap = jnp.where(live, r_i + r_j - dist, 0.0)
    lever_i = r_i - 0.5 * overlap
    lever_j = r_j - 0.5 * overlap
    rolling = lever_i[:, None] * w_i + lever_j[:, None] * w_j
    velocity = v_i - v_j - jnp.cross(rolling, normal)
    geometry = Contact(overlap, normal, velocity, r_i * r_j / (r_i + r_j), m_i * m_j / (m_i + m_j), w_i - w_j)
    response = model.law(
        geometry,
        {k: v[slot] for k, v in state.pair.items()},
        _pick(material, particles.species[i], particles.species[j]),
        model.dt,
    )
    # On j the force is -F, at the lever arm lever_j along +normal: its torque is -lever_j n x Ft.
    f_pair = response.normal + response.tangent
    n_cross_t = jnp.cross(normal, response.tangent)
    force = jax.ops.segment_sum(f_pair, i, num_segments=n, indices_are_sorted=True) - jax.ops.segment_sum(
        f_pair, j, num_segments=n
    )
    lever_torque_i, lever_torque_j = lever_i[:, None] * n_cross_t, lever_j[:, None] * n_cross_t
    if response.torque is None:
        torque = -(
            jax.ops.segment_sum(lever_torque_i, i, num_segments=n, indices_are_sorted=True)
            + jax.ops.segment_sum(lever_torque_j, j, num_segments=n)
        )
    else:  # and the law's own torque M: +M on i, -M on j
        torque = jax.ops.segment_sum(
            response.torque - lever_torque_i, i, num_segments=n, indices_are_sorted=True
        ) - jax.ops.segment_sum(response.torque + lever_torque_j, j, num_segments=n)
    where = jnp.where(live, slot, p)
    pair = {k: jnp.zeros((p, *v.shape[1:]), v.dtype).at[where].set(v, mode="drop") for k, v in response.state.items()}
    return force, torque, pair, n_touching


def wall_forces(
    state: State,
    particles: Particles,
    model: Model,
    material: Material,
    capacity: int,
    up,
    facet_room: int = 0,
    mesh_rates=None,
):
    """Force, torque and new wall contact state {name: (N, W, ...)} of the walls' contacts, the
    most particles touching one listed wall (those past the first `capacity` are left out), and
    the candidate pairs of a mesh (those past `facet_room` are left out: an overflow).
    `capacity`: the walls' contact lists' room; `material`: (S,) by species; `up` (3,): the
    unit vector against gravity (walls fixed in the lab turn with it);
    `mesh_rates`: a moving mesh's rates (mesh.Rates, CaseInputs.mesh_rates; None: its own).

    A listed wall (few particles touch it at a time: 81 of 2000 touch the half-pipe in the
    paper case's flow at 30 degrees) is evaluated on a contact list of the touching particles,
    as the pairs are; another only in steps where its `near` test says a particle may touch it
    (in a batch of cases, jax turns that `lax.cond` into both branches).
    """
    n = state.position.shape[0]
    flowing = state.status == FLOWING
    radius = particles.radius
    time = state.step * model.dt  # s: the mesh's place (moving, removed bodies)

    def law(overlap, normal, wall_state, who, wall, by_contact=None, wall_velocity=None, wall_spin=None):
        """The law on the contacts of particles `who` (normal: wall -> particle) with `wall`, of
        its material, or of `by_contact` (a Material per contact) where given; a moving wall's
        velocity at the contact point and angular velocity (per contact) taken from the particle's."""
        r, spin = radius[who], state.spin[who]
        lever = r - 0.5 * jnp.maximum(overlap, 0.0)
        velocity = state.velocity[who] - jnp.cross(lever[:, None] * spin, normal)
        centre_to_wall = r - jnp.maximum(overlap, 0.0)
        rolling = (lever / centre_to_wall)[:, None] * spin
        if wall_velocity is not None:
            velocity, rolling = velocity - wall_velocity, rolling - wall_spin
        response = model.law(
            Contact(overlap, normal, velocity, r, particles.mass[who], rolling),
            wall_state,
            _pick(model.box_material if wall.material == "box" else material, particles.species[who])
            if by_contact is None
            else by_contact,
            model.dt,
        )
        torque = -lever[:, None] * jnp.cross(normal, response.tangent)
        if response.torque is not None:
            torque = torque + response.torque
        return response.normal + response.tangent, torque, response.state

    def listed(wall, overlap, normal, wall_state):
        """A wall evaluated on the contact list of the particles touching it: overlap (N,) and
        normal (N, 3) with its state {name: (N, ...)}, or for a wall of K > 1 surfaces
        (walls.LabBox, a mesh's K candidate facets) (N, K), (N, K, 3) and (N, K, ...), whose
        contact list holds (particle, surface) pairs."""
        surfaces = overlap.shape[1] if overlap.ndim == 2 else 1
        if overlap.ndim == 2:
            touching = flowing[:, None] & (overlap > 0)  # (N, K)
        else:
            touching = (flowing & (overlap > 0))[:, None]
        flat, n_touching = compact(touching, capacity)  # (capacity,) indices row * K + surface
        live = flat < n * surfaces
        if overlap.ndim == 2:
            flat = jnp.where(live, flat, n * surfaces - 1)  # padding last: who stays sorted
            who, surface = flat // surfaces, flat % surfaces
            force, torque, new = law(
                jnp.where(live, overlap[who, surface], 0.0),
                normal[who, surface],
                {f: v[who, surface] for f, v in wall_state.items()},
                who,
                wall,
            )
            where = jnp.where(live, who, n)
            new_state = {
                f: jnp.zeros((n, surfaces, *v.shape[1:]), v.dtype).at[where, surface].set(v, mode="drop")
                for f, v in new.items()
            }
        else:
            who = jnp.where(live, flat, n - 1)  # padding last: who stays sorted
            force, torque, new = law(
                jnp.where(live, overlap[who], 0.0), normal[who], {f: v[who] for f, v in wall_state.items()}, who, wall
            )
            where = jnp.where(live, who, n)
            new_state = {f: jnp.zeros((n, *v.shape[1:]), v.dtype).at[where].set(v, mode="drop") for f, v in new.items()}
        return (
            jax.ops.segment_sum(force, who, num_segments=n, indices_are_sorted=True),
            jax.ops.segment_sum(torque, who, num_segments=n, indices_are_sorted=True),
            new_state,
            n_touching,
        )

    def analytic(wall, k):
        overlap, normal = wall.contact(state.position, radius, up)
        k_end = k + wall.surfaces
        slots = {f: (v[:, k:k_end] if wall.surfaces > 1 else v[:, k]) for f, v in state.wall.items()}
        return listed(wall, overlap, normal, slots)

    def facets(k):
        """The mesh: its candidate pairs' contacts (mesh.contacts), a new face contact taking the
        history of the coplanar facet it slid from, on the contact list; the state of the
        pairs scattered back into the particles' facet slots (N, K, ...)."""
        slots = {f: v[:, k:] for f, v in state.wall.items()}
        touch = mesh.contacts(
            model.domain.mesh,
            state.position,
            radius,
            state.facets,
            slots,
            flowing,
            facet_room,
            min(2 * capacity, facet_room),  # the rules' list: never more than the candidates it picks from
            time,
            mesh_rates,
        )
        source = jnp.where(touch.carry >= 0, touch.carry, touch.slot)
        flat, n_touching = compact(touch.overlap > 0, capacity)
        live = flat < touch.who.shape[0]
        flat = jnp.where(live, flat, touch.who.shape[0] - 1)  # padding last: who stays sorted
        who, slot = touch.who[flat], touch.slot[flat]
        force, torque, new = law(
            jnp.where(live, touch.overlap[flat], 0.0),
            touch.normal[flat],
            {f: v[who, source[flat]] for f, v in slots.items()},
            who,
            model.domain.mesh,
            None if model.mesh_material is None else mesh_material(state.facets[who, slot], who),
            None if touch.wall_velocity is None else touch.wall_velocity[flat],
            None if touch.wall_spin is None else touch.wall_spin[flat],
        )
        where = jnp.where(live, who, n)
        new_state = {
            f: jnp.zeros((n, *slots[f].shape[1:]), v.dtype).at[where, slot].set(v, mode="drop") for f, v in new.items()
        }
        return (
            jax.ops.segment_sum(force, who, num_segments=n, indices_are_sorted=True),
            jax.ops.segment_sum(torque, who, num_segments=n, indices_are_sorted=True),
            new_state,
            n_touching,
        ), touch.count

    def mesh_material(facet, who):
        """The material of each contact with a mesh facet: its mesh's [[mesh_material]], or
        [wall]'s (`material`, traced) for a mesh without one."""
        part = jnp.asarray(np.append(model.domain.mesh.mesh.part, 0))[facet]  # the padding facet: mesh 0
        species = particles.species[who]
        own = jnp.asarray(model.mesh_own)[part]
        return Material(*(jnp.where(own, m[part, species], w[species]) for m, w in zip(model.mesh_material, material)))

    def gated(wall, k):
        def evaluate():
            overlap, normal = wall.contact(state.position, radius, up)
            return law(
                jnp.where(flowing, overlap, 0.0),
                normal,
                {f: v[:, k] for f, v in state.wall.items()},
                jnp.arange(n),
                wall,
            )

        def none():  # no contact, no state
            return (
                jnp.zeros_like(state.position),
                jnp.zeros_like(state.position),
                {f: jnp.zeros_like(v[:, k]) for f, v in state.wall.items()},
            )

        near = wall.near(state.position, radius, flowing)
        force, torque, new = evaluate() if near is None else jax.lax.cond(near, evaluate, none)
        return force, torque, new, jnp.zeros((), jnp.int32)

    slots = [0, *np.cumsum([w.surfaces for w in model.domain.walls]).tolist()]  # each wall's first state slot
    parts = [analytic(w, k) if w.listed else gated(w, k) for k, w in zip(slots, model.domain.walls)]
    facet_pairs = jnp.zeros((), jnp.int32)
    if model.domain.mesh is not None:  # the mesh's slots are the last K
        part, facet_pairs = facets(slots[-1])
        parts.append(part)
    force, torque = parts[0][0], parts[0][1]
    for f, t, _, _ in parts[1:]:
        force, torque = force + f, torque + t
    # each wall's new state (N, ...) or, with K surfaces, (N, K, ...), into the slots (N, W, ...)
    wall = {
        f: jnp.concatenate([p[2][f] if p[2][f].ndim == 3 else p[2][f][:, None] for p in parts], axis=1)
        for f in state.wall
    }
    n_touching = jnp.max(jnp.stack([part[3] for part in parts]))
    return force, torque, wall, n_touching, facet_pairs


def interact(
    state: State,
    particles: Particles,
    idx,
    inputs: CaseInputs,
    gravity,
    model: Model,
    capacity: int,
    facet_room=0,
    pairs: Callable | None = None,
    wall_room: int | None = None,
) -> State:
    """Forces at the current positions (half-step velocities), then the second half kick.
    `gravity` (3,) m/s^2 (inputs.gravity); `capacity`: room for this many touching pairs;
    `wall_room`: for this many particles touching a listed wall, or touching pairs of a mesh
    (default `capacity`); `facet_room`: for this many
    candidate pairs of a mesh. `pairs`: another layout's particle-particle contacts in place of
    `pair_forces` (state, particles, idx, model, material) -> (force, torque, contact state, touching
    pairs), for `idx` in its own format (experiments/tools/full_list.py)."""
    flowing = (state.status == FLOWING)[:, None]
    wall_room = capacity if wall_room is None else wall_room
    if pairs is None:
        f_pair, t_pair, pair, n_pairs = pair_forces(state, particles, idx, model, inputs.pair_material, capacity)
    else:
        f_pair, t_pair, pair, n_pairs = pairs(state, particles, idx, model, inputs.pair_material)
    up = -gravity / jnp.sqrt(jnp.maximum(dot(gravity, gravity), 1e-30))
    f_wall, t_wall, wall, n_walls, facet_pairs = wall_forces(
        state, particles, model, inputs.wall_material, wall_room, up, facet_room, inputs.mesh_rates
    )
    force = jnp.where(flowing, f_pair + f_wall + particles.mass[:, None] * gravity, 0.0)
    torque = jnp.where(flowing, t_pair + t_wall, 0.0)
    half = 0.5 * model.dt
    velocity = state.velocity + half * force / particles.mass[:, None]
    spin = state.spin + half * torque / particles.inertia[:, None]

    speed2 = dot(velocity, velocity)
    bad = flowing[:, 0] & ~(jnp.all(jnp.isfinite(state.position), axis=-1) & (speed2 <= model.domain.max_speed**2))
    first = (state.fault_step < 0) & jnp.any(bad)
    worst = jnp.argmax(bad).astype(jnp.int32)
    return state.set(
        velocity=velocity,
        spin=spin,
        force=force,
        torque=torque,
        pair=pair,
        wall=wall,
        # the need of the steps with every contact in the lists (a step past an overflow misses some)
        contact_peak=_peak(state.contact_peak, n_pairs, capacity),
        wall_peak=_peak(state.wall_peak, n_walls, wall_room),
        facet_pair_peak=jnp.maximum(state.facet_pair_peak, facet_pairs),
        fault_step=jnp.where(first, state.step, state.fault_step),
        fault_particle=jnp.where(first, worst, state.fault_particle),
        # a diagnostic with no derivative: sqrt'(0) of a parked particle would put NaN into grad
        fault_speed=jnp.where(first, jax.lax.stop_gradient(jnp.sqrt(speed2[worst])), state.fault_speed),
    )


def _peak(peak, count, room):
    """The most contacts a list needed so far, `peak`, after a step that needed `count`: kept
    as it is past the first step that overflowed the list's `room`."""
    return jnp.where(peak > room, peak, jnp.maximum(peak, count.astype(jnp.int32)))


class StepParts(NamedTuple):
    """The parts of one case's step (`step_parts`), each a function of (state) or (state, nbrs):
    advance; needs_rebuild and rebuild of the neighbour list; needs_facets and find_facets of a
    mesh wall's candidate facets (None without a mesh); interact. A batch vmaps each."""

    advance: Callable
    needs_rebuild: Callable
    rebuild: Callable
    needs_facets: Callable | None
    find_facets: Callable | None
    interact: Callable


def step_parts(
    model: Model,
    particles: Particles,
    inputs: CaseInputs,
    capacity: int,
    play=None,
    facet_room: int = 0,
    spill_room: int = 0,
    wall_room: int | None = None,
) -> StepParts:
    """The StepParts of one case, for `step_with_rebuild`. `capacity`: the pairs' contact
    list's room; `wall_room`: the walls' (default `capacity`); `play` (N,) marks the particles
    in play (in_play.py; default all): only those count for a rebuild; `facet_room`: the room
    of a mesh's candidate pairs; `spill_room`: of the particles in its facet table's wide cells
    at a search (mesh.candidates)."""
    grid = model.domain.grid
    gravity = inputs.gravity

    def movable(state):
        moving = state.status <= FLOWING
        return moving if play is None else moving & (play | (state.status == FLOWING))

    def rest(state):
        """The positions in the rest frame of each body of the mesh (N, 3 B)."""
        return mesh.rest_positions(model.domain.mesh, state.position, state.step * model.dt, inputs.mesh_rates).reshape(
            state.position.shape[0], -1
        )

    def find_facets(state):
        """The candidate facets at the current positions, the mesh slots' state carried to them."""
        found, most, crowd = mesh.candidates(
            model.domain.mesh,
            state.position,
            particles.radius,
            model.domain.mesh.skin,
            state.facets.shape[1],
            spill_room,
            state.step * model.dt,
            inputs.mesh_rates,
        )
        k = model.domain.wall_slots  # the mesh's slots come after the other walls'
        moved = mesh.remap({f: v[:, k:] for f, v in state.wall.items()}, state.facets, found)
        return state.set(
            facets=found,
            facet_reference=rest(state),
            facet_peak=jnp.maximum(state.facet_peak, most),
            facet_spill_peak=jnp.maximum(state.facet_spill_peak, crowd),
            wall={f: jnp.concatenate([v[:, :k], moved[f]], axis=1) for f, v in state.wall.items()},
        )

    has_mesh = model.domain.mesh is not None
    return StepParts(
        lambda state: advance(state, particles, model),
        lambda state, nbrs: neighbors.needs_rebuild(state.position, nbrs.reference_position, movable(state), grid),
        lambda state, nbrs: neighbors.rebuild(
            model.neighbor_fn.update, nbrs, state.pair, state.position, grid, capacity, particles.radius
        ),
        (lambda state: mesh.needs_rebuild(rest(state), state.facet_reference, movable(state), model.domain.mesh.skin))
        if has_mesh
        else None,
        find_facets if has_mesh else None,
        lambda state, nbrs: interact(
            state, particles, nbrs.idx, inputs, gravity, model, capacity, facet_room, wall_room=wall_room
        ),
    )


def step_with_rebuild(state, nbrs, parts: StepParts):
    """advance; rebuild the list (and carry the contact state) if `parts.needs_rebuild` says
    so, in one `lax.cond` on a scalar, counting the pairs it holds (`State.list_peak`); find a
    mesh's candidate facets again if `parts.needs_facets` says so (another scalar cond);
    interact. Returns (state, nbrs, whether it rebuilt). A batch's arrays carry a leading case
    axis; its parts decide for the whole batch."""
    state = parts.advance(state)
    need = parts.needs_rebuild(state, nbrs)

    def rebuilt():
        new, pair = parts.rebuild(state, nbrs)
        held = jnp.sum(new.idx[..., 0, :] < state.position.shape[-2], axis=-1).astype(jnp.int32)
        return new, pair, jnp.maximum(state.list_peak, held)

    nbrs, pair, list_peak = jax.lax.cond(need, rebuilt, lambda: (nbrs, state.pair, state.list_peak))
    state = state.set(pair=pair, list_peak=list_peak, n_rebuilds=state.n_rebuilds + need.astype(jnp.int32))
    if parts.needs_facets is not None:
        state = jax.lax.cond(parts.needs_facets(state), parts.find_facets, lambda s: s, state)
    return parts.interact(state, nbrs), nbrs, need


def steps_until(step_fn, step_of, carry, n, last_step):
    """`n` steps of `step_fn` on carry, or fewer if `step_of(carry)` reaches `last_step` first.
    A `lax.while_loop`: a `lax.cond` per step around the step copied the whole carry (~12 % of
    the step on CPU)."""
    stop = jnp.minimum(step_of(carry) + n, last_step)
    return jax.lax.while_loop(lambda c: step_of(c) < stop, step_fn, carry)
