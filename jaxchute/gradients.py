"""Exact derivatives of a scalar of a run with respect to the chute angle and the contact
parameters: forward mode (jax.jvp, memory flat in the number of steps) and reverse mode
(jax.grad through checkpointed chunks of the scan).

    model, params = build(config), gradients.params_of(config)   # angle_deg, friction, ...
    begin = gradients.start(model, inflow, params, 3000)          # a flowing state
    f = gradients.scalar_of_run(model, begin, 500, scalar, checkpoint_every=25)
    value, d_angle = gradients.forward(f)(params, begin.state, begin.nbrs)  # per degree; or any tangent
    value, grads = gradients.reverse(f)(params, begin.state, begin.nbrs)  # a Params; f checkpointed

The rollout is the run's own step (step.step_parts + step_with_rebuild) with the materials
and gravity traced from `Params`. Neighbour-list rebuilds stay inside `lax.cond`: the list's
indices are integers and carry no tangent, so both modes see the path as piecewise smooth in
the parameters. Lists cannot grow inside a traced rollout: they are allocated `room` times
the sizes its start learned and the rollout's end is checked (`OutOfRoom` names the knob).

Not a parameter: the mass rate. It enters as the inflow's release schedule, release times
t_r = (depth behind the face) / v_z of a random packing drawn for that rate (insertion.py), and a
particle is released in whole steps (release_step = ceil(t_r / dt)). A release that moves with
the rate shifts its particle's path smoothly only until its release crosses a step boundary;
there the path jumps by one step of gravity and contact forces (g dt in velocity). Those jumps
come at a rate proportional to the shift, so they add an O(1) term the pathwise derivative
never sees: a jvp in the rate would be biased, not just noisy. Differentiate it by finite
differences over seeds, or make the release sub-step first.

A granular flow is chaotic (docs/design.md): these derivatives are exact for the simulated
path and agree with finite differences over some thousand steps; over a whole run they
explode, which is the estimators' problem (estimators.py), not this module's.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxchute import chute, contact, driver, neighbors
from jaxchute.driver import SimulationFault
from jaxchute.model import CaseInputs, Model
from jaxchute.room import Capacities
from jaxchute.state import Particles, State
from jaxchute.step import step_parts, step_with_rebuild

ROOM = 2.0  # list sizes of a rollout, in units of the sizes learned by its start


class Params(NamedTuple):
    """The continuous inputs of a run: chute angle (deg), particle-particle friction and
    restitution, particle-wall friction and restitution, and the rolling resistance
    coefficients particle-particle and particle-wall (dimensionless; they act only with a
    `material.rolling_model`)."""

    angle_deg: jnp.ndarray
    friction: jnp.ndarray
    restitution: jnp.ndarray
    wall_friction: jnp.ndarray
    wall_restitution: jnp.ndarray
    rolling_friction: jnp.ndarray
    wall_rolling_friction: jnp.ndarray


class Room(NamedTuple):
    """What a rollout reports of its lists at the end: whether the neighbour (or cell) list or the
    contact list ran out of room (its peak above its room), and the first faulty step (-1: none)."""

    neighbor_overflow: jnp.ndarray
    contact_overflow: jnp.ndarray
    fault_step: jnp.ndarray


class Start(NamedTuple):
    """A flowing state to start rollouts from: particles, state, its list (with room), and the
    capacities the run to it learned."""

    particles: Particles
    state: State
    nbrs: object
    capacities: Capacities


class OutOfRoom(RuntimeError):
    """A list of a differentiable rollout overflowed: rerun with a larger `room`."""


def params_of(config, angle_deg=None) -> Params:
    """The Params of a config (float64 scalars), at `angle_deg` (default chute.angle_deg)."""
    angle = config.chute.angle_deg if angle_deg is None else angle_deg
    m, w = config.material, config.wall
    values = (angle, m.friction, m.restitution, w.friction, w.restitution, m.rolling_friction, w.rolling_friction)
    return Params(*(jnp.asarray(v, jnp.float64) for v in values))


def angle_tangent(params: Params) -> Params:
    """The unit tangent along the angle (d/d angle_deg) for `forward`."""
    return Params(*(jnp.ones_like(p) if i == 0 else jnp.zeros_like(p) for i, p in enumerate(params)))


def inputs_of(model: Model, params: Params) -> CaseInputs:
    """The CaseInputs of `params` (traced): gravity of the angle, the contact damping and
    friction and rolling friction from `params` (one material for every species pair, as config.py has it); E* and
    G* stay the model's."""
    params = Params(*(jnp.asarray(p, model.dtype) for p in params))

    def material(table, restitution, friction, rolling_friction):
        return table._replace(
            beta=jnp.full_like(table.beta, contact.damping_beta(restitution)),
            friction=jnp.full_like(table.friction, friction),
            rolling_friction=jnp.full_like(table.rolling_friction, rolling_friction),
        )

    return CaseInputs(
        params.angle_deg,
        chute.gravity(params.angle_deg),
        material(model.pair_material, params.restitution, params.friction, params.rolling_friction),
        material(model.wall_material, params.wall_restitution, params.wall_friction, params.wall_rolling_friction),
    )


def rollout(
    model: Model,
    particles: Particles,
    n_steps: int,
    contact_capacity: int,
    checkpoint_every=0,
    facet_room=0,
    spill_room=0,
    wall_room=None,
):
    """run(params, state, nbrs) -> (state, nbrs) after `n_steps` steps: pure, jit-able and
    differentiable in params (and state) by jvp and grad; `contact_capacity`, `wall_room`: the
    pairs' and the walls' contact lists' room (step.step_parts). checkpoint_every > 0 runs the scan in
    jax.checkpoint'ed chunks of that many steps, so reverse mode keeps n_steps / checkpoint_every
    carries and one chunk's residuals instead of every step's."""

    def run(params: Params, state: State, nbrs):
        parts = step_parts(
            model,
            particles,
            inputs_of(model, params),
            contact_capacity,
            facet_room=facet_room,
            spill_room=spill_room,
            wall_room=wall_room,
        )

        def steps(carry, length):
            def one(carry, _):
                state, nbrs, _ = step_with_rebuild(*carry, parts)
                return (state, nbrs), None

            return lax.scan(one, carry, None, length=length)[0]

        carry = (state, nbrs)
        if checkpoint_every:
            chunk = jax.checkpoint(lambda c: steps(c, checkpoint_every))
            carry = lax.scan(lambda c, _: (chunk(c), None), carry, None, length=n_steps // checkpoint_every)[0]
        rest = n_steps % checkpoint_every if checkpoint_every else n_steps
        return steps(carry, rest) if rest else carry

    return run


def with_room(model: Model, state: State, nbrs, capacities: Capacities, room=ROOM):
    """(state, nbrs) with a list `room` times the sizes of `capacities` built on state (the
    contact state carried)."""
    pairs, cells = capacities.list_sizes(model.n)
    new = neighbors.allocate(model.neighbor_fn, model.domain.grid, state.position, int(pairs * room), int(cells * room))
    return state.set(pair=neighbors.remap_pairs(state.pair, nbrs.idx, new.idx, model.n)), new


def check_room(room_report: Room, room=ROOM, dt=None):
    """Raise OutOfRoom (or SimulationFault) if a rollout's lists overflowed (or a particle blew up)."""
    report = jax.device_get(room_report)
    for name, flag in (("neighbour list", report.neighbor_overflow), ("contact list", report.contact_overflow)):
        if bool(jnp.any(flag)):
            raise OutOfRoom(
                f"the {name} of the differentiable rollout overflowed: rerun with room larger than "
                f"{room} (gradients.ROOM, the factor over the start's list sizes)"
            )
    fault = int(jnp.max(report.fault_step))
    if fault >= 0:
        when = f" (t = {fault * dt:.6f} s)" if dt else ""
        raise SimulationFault(f"a particle blew up at step {fault}{when} in the differentiable rollout")


def start(model: Model, inflow, params: Params, n_steps: int, room=ROOM) -> Start:
    """A flowing state after `n_steps` plain steps from t = 0 at `params` (a driver run, its
    lists grown as they must), with a list `room` times the learned sizes: the start of
    differentiable rollouts."""
    inputs = jax.device_get(inputs_of(model, params))
    (run,), capacities = driver.run(model, [driver.Case(inputs, inflow)], last_step=n_steps)
    if run.fault:
        raise SimulationFault(run.fault)
    particles = jax.tree_util.tree_map(jnp.asarray, run.particles)
    state, nbrs = with_room(model, jax.tree_util.tree_map(jnp.asarray, run.state), run.nbrs, capacities, room)
    return Start(particles, state, nbrs, capacities)


def scalar_of_run(model: Model, begin: Start, n_steps: int, scalar, room=ROOM, checkpoint_every=0):
    """f(params, state, nbrs) -> (scalar(final state, particles), Room) of an n_steps rollout
    from a Start (its particles; contact lists `room` times the start's)."""
    capacity = int(begin.capacities.contact_room(model.n) * room)
    wall_room = int(begin.capacities.wall_room(model.n) * room)
    facet_room = int(begin.capacities.facet_pair_room(model.n) * room)
    spill_room = int(begin.capacities.facet_spill * room)
    particles = begin.particles
    run = rollout(model, particles, n_steps, capacity, checkpoint_every, facet_room, spill_room, wall_room)

    def f(params, state, nbrs):
        final, final_nbrs = run(params, state, nbrs)
        overflow = (
            (final.contact_peak > capacity)
            | (final.wall_peak > wall_room)
            | (final.facet_pair_peak > facet_room)
            | (final.facet_spill_peak > spill_room)
        )
        return scalar(final, particles), Room(final_nbrs.did_buffer_overflow, overflow, final.fault_step)

    f.room, f.n_steps, f.dt = room, n_steps, model.dt
    return f


def _checked(fn, f):
    def call(*args):
        out, report = fn(*args)
        check_room(report, f.room, f.dt)
        return out

    return call


def value(f):
    """(params, state, nbrs) -> the scalar (or scalars), compiled, with the lists checked."""
    return _checked(jax.jit(f), f)


def forward(f):
    """(params, state, nbrs, tangent=d/d angle) -> (value, directional derivative): jax.jvp,
    compiled once for every tangent; memory that of about two plain rollouts."""

    @jax.jit
    def jvp(params, tangent, state, nbrs):
        out, derivative, report = jax.jvp(lambda p: f(p, state, nbrs), (params,), (tangent,), has_aux=True)
        return (out, derivative), report

    call = _checked(jvp, f)
    return lambda params, state, nbrs, tangent=None: call(
        params, angle_tangent(params) if tangent is None else tangent, state, nbrs
    )


def reverse(f):
    """(params, state, nbrs) -> (value, Params of derivatives): reverse mode (jax.vjp); a value of
    shape (m,) (a few scalars at once) gives derivatives of shape (m,). Build f with
    checkpoint_every > 0 (about sqrt(n_steps)) to keep the memory ~ sqrt of the steps."""

    @jax.jit
    def grad(params, state, nbrs):
        out, pullback, report = jax.vjp(lambda p: f(p, state, nbrs), params, has_aux=True)
        if out.ndim == 0:
            (derivatives,) = pullback(jnp.ones_like(out))
        else:
            (derivatives,) = jax.vmap(pullback)(jnp.eye(out.shape[0], dtype=out.dtype))
            derivatives = jax.tree.map(lambda d: jnp.moveaxis(d, 0, -1), derivatives)
        return (out, derivatives), report

    return _checked(grad, f)
