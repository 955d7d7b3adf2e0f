"""The compiled program of a run: one always-batched chunk of steps, and the cache that holds
the compiled chunks.

A chunk advances a batch of C cases (a single run is a batch of one) by up to
`records_per_chunk` records of `record_every` steps, on each case's particles in play
(in_play.py): it gathers the subset, `lax.scan`s over records (a `lax.while_loop` of steps
each, stopping at the chunk's last step), records one observation per record and puts the
subset back. Each step is

    vmap(advance) -> vmap(needs_rebuild) -> ONE decision jnp.any(...) -> lax.cond(any, vmap(rebuild), identity)
    -> vmap(interact)

The cond's predicate is a scalar outside the vmap, so the cases rebuild their lists together
(under vmap a cond on a per-case predicate would rebuild at every step). With canonical lists
(neighbors.py) when a case rebuilt changes none of its numbers.

Transforms wrap the chunk as Brax's wrappers wrap `env.step`: `tangent` runs it under
`jax.jvp` in the angle, its tangents optionally damped at every step (estimators.py).
With several devices the batch is sharded over a 1-D mesh ("cases") and each device runs its
cases as a batch of its own (`jax.shard_map`: its own rebuild decision, no exchange inside a
chunk).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import weakref
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.sharding import PartitionSpec

from jaxchute import chute, in_play
from jaxchute.config import TANGENT_DAMPING_MODES
from jaxchute.model import CaseInputs, Model
from jaxchute.per_device import PerDevice
from jaxchute.runtime import reproducible_mode
from jaxchute.state import EXITED, FLOWING, LOST, WAITING, Particles, State
from jaxchute.step import StepParts, step_parts, step_with_rebuild, steps_until

DAMPED_FIELDS = ("position", "velocity", "spin", "force", "torque", "pair", "wall")
PARTICLE_FIELDS = ("position", "velocity", "spin", "force", "torque")  # (M, 3) each


def sample(model: Model, state: State, particles: Particles, subset):
    """One series sample of a case: time, counts, mean velocity of the particles in the chute
    (total and per species; NaN where none); with run.snapshot_every, also every held
    particle's status, position (m), velocity (m/s), spin (rad/s) and index `id` under
    "snapshot". The counts include the particles the chunk's `subset` does not hold."""
    flowing = state.status == FLOWING
    # sums in particle order (scatter-adds, one after another on a CPU): the same bits whatever
    # else the subset holds (a reduction's order would follow the subset's size)
    group = jnp.where(flowing, particles.species, model.n_species)  # the particles not in the chute apart
    v_sum = jax.ops.segment_sum(state.velocity, group, num_segments=model.n_species + 1)[: model.n_species]
    count = jax.ops.segment_sum(flowing.astype(jnp.int32), group, num_segments=model.n_species + 1)[: model.n_species]
    n_flowing = jnp.sum(flowing)
    moving = jnp.where(flowing[:, None], state.velocity, 0.0)
    total = jax.ops.segment_sum(moving, jnp.zeros_like(state.status), num_segments=1)[0]
    outside = jnp.asarray(subset.outside, jnp.int32)
    extra = {}
    if model.snapshot_every > 0:
        extra = {
            "snapshot": {
                "status": state.status,
                "position": state.position,
                "velocity": state.velocity,
                "spin": state.spin,
                "id": subset.index,
            }
        }
    return extra | {
        "time": state.step * model.dt,
        "step": state.step,
        "n_in_chute": n_flowing,
        "n_inserted": jnp.sum(state.status != WAITING) + outside[1] + outside[2] + outside[3],
        "n_exited": jnp.sum(state.status == EXITED) + outside[2],
        "n_lost": jnp.sum(state.status == LOST) + outside[3],
        "velocity_mean": jnp.where(n_flowing > 0, total / jnp.maximum(n_flowing, 1), jnp.nan),
        "velocity_mean_by_species": jnp.where(count[:, None] > 0, v_sum / jnp.maximum(count, 1)[:, None], jnp.nan),
    }


def trajectory(model: Model, state: State, particles: Particles, subset):
    """An observation of every held particle's position, velocity, spin and force (N, 3) and the
    step: for runs that record every step (validation.py)."""
    return {
        "step": state.step,
        "position": state.position,
        "velocity": state.velocity,
        "spin": state.spin,
        "force": state.force,
    }


class TangentDamping(NamedTuple):
    """How a forward-mode run damps its tangents at every step ([optimise] tangent_damping_mode,
    tangent_damping_bin; estimators.py). "uniform": the whole tangent; "fluctuation": only each
    flowing particle's deviation from the mean tangent of the flowing particles in its bin along
    the chute (z), the mean kept (the mean-flow response); "species_fluctuation": the same with
    one mean per bin and species (keeps the species' relative drift, the segregation's
    response). `bin_length` (m): the bins' length from z = 0 (0: one bin, the whole chute)."""

    mode: str = "uniform"
    bin_length: float = 0.0


UNIFORM = TangentDamping()


def local_groups(damping: TangentDamping, model: Model, state: State, particles: Particles):
    """(group, n_groups) of one case: the group (M,) of each held particle whose mean tangent
    `damp_tangent` keeps, n_groups for a particle not flowing (no mean kept)."""
    if damping.bin_length > 0:
        n_bins = max(1, math.ceil(model.domain.exit_at / damping.bin_length))
        z = lax.stop_gradient(state.position[:, 2])
        bin_ = jnp.clip(jnp.floor(z / damping.bin_length), 0, n_bins - 1).astype(jnp.int32)
    else:
        n_bins, bin_ = 1, jnp.zeros(state.status.shape, jnp.int32)
    if damping.mode == "species_fluctuation":
        group, n_groups = bin_ * model.n_species + particles.species, n_bins * model.n_species
    else:
        group, n_groups = bin_, n_bins
    return jnp.where(state.status == FLOWING, group, n_groups), n_groups


def damp_tangent(state: State, keep, group=None, n_groups=0):
    """`state` unchanged, its tangent (jvp) or cotangent (vjp) times `keep` in the dynamic fields;
    `keep` a scalar or one factor per case of a batched state (leading axis). With `group` (one
    case's, from `local_groups`) only each particle's deviation from its group's mean tangent
    (an unweighted mean) is multiplied in its position, velocity, spin, force and torque, the
    mean kept; the contact histories (relative motion) and the particles of group n_groups (not
    flowing) are damped whole."""
    keep = jnp.asarray(keep)

    def damp(x):
        fixed = lax.stop_gradient(x)
        return fixed + keep.reshape(keep.shape + (1,) * (x.ndim - keep.ndim)).astype(x.dtype) * (x - fixed)

    def damp_fluctuation(x):
        fixed = lax.stop_gradient(x)
        d = x - fixed  # 0 in the primal; the tangent in the jvp
        total = jax.ops.segment_sum(d, group, num_segments=n_groups + 1)
        count = jax.ops.segment_sum(jnp.ones_like(group, x.dtype), group, num_segments=n_groups + 1)
        mean = (total / jnp.maximum(count, 1)[:, None]).at[n_groups].set(0.0)[group]
        return fixed + mean + keep.astype(x.dtype) * (d - mean)

    fields = {k: jax.tree_util.tree_map(damp, getattr(state, k)) for k in DAMPED_FIELDS}
    if group is not None:
        fields |= {k: damp_fluctuation(getattr(state, k)) for k in PARTICLE_FIELDS}
    return state.set(**fields)


def _parts(model, particles, inputs, rooms, play, batched, facet_room=0, spill_room=0) -> StepParts:
    """`step.step_parts` of every case of a batch, vmapped over its leading axis (`batched`), or
    of one case; `rooms`: (the pairs' contact list's, the walls')."""
    capacity, wall_room = rooms
    if not batched:
        return step_parts(model, particles, inputs, capacity, play, facet_room, spill_room, wall_room)

    def vmapped(i):
        if model.domain.mesh is None and StepParts._fields[i] in ("needs_facets", "find_facets"):
            return None

        def run(*args):
            def one(p, c, pl, *a):
                return step_parts(model, p, c, capacity, pl, facet_room, spill_room, wall_room)[i](*a)

            return jax.vmap(one)(particles, inputs, play, *args)

        return run

    return StepParts(*(vmapped(i) for i in range(len(StepParts._fields))))


def batched_step(parts: StepParts):
    """step(state, nbrs) -> (state, nbrs, rebuilt) of a batch from its vmapped parts: one
    rebuild decision for the whole batch (any case that needs it), and one for the facets."""
    whole = parts._replace(needs_rebuild=lambda s, nb: jnp.any(parts.needs_rebuild(s, nb)))
    if parts.needs_facets is not None:
        whole = whole._replace(needs_facets=lambda s: jnp.any(parts.needs_facets(s)))
    return lambda state, nbrs: step_with_rebuild(state, nbrs, whole)


def make_chunk(
    model: Model,
    list_sizes,
    rooms,
    observe=sample,
    damped=False,
    damping=UNIFORM,
    facet_room=0,
    spill_room=0,
):
    """chunk(n_steps, inputs, state, nbrs, particles, subset[, keep]) -> (state, nbrs, part_nbrs,
    reached, samples) of a batch (leading axis C on every argument but `n_steps`): `n_steps`
    steps of every case (at most records_per_chunk records), counted here (the cases may have
    started at different steps). `damped`: the state's tangents are multiplied by `keep` (C,)
    before every step, as `damping` (TangentDamping) says. part_nbrs: the subsets' lists (their
    overflow codes); reached: (C,) a particle out of play came within reach (rerun with every
    waiting particle in play); samples: `observe` of each case at each record, (records, C, ...).

    By default a batch of one runs the same functions without vmap (a vmapped batch of one cost
    45 % more on this project's CPU: its gathers and scatters carry the batch axis), its arrays'
    leading axis taken off and put back. That program rounds differently from a batched one, so
    in reproducible mode (runtime.py) every batch, of one too, is vmapped."""

    if damping.mode not in TANGENT_DAMPING_MODES:
        raise ValueError(f"tangent damping mode {damping.mode!r}: allowed {', '.join(TANGENT_DAMPING_MODES)}")

    def body(batched):
        over = jax.vmap if batched else (lambda f: f)
        v_observe = over(lambda s, p, sub: observe(model, s, p, sub))
        v_gather = over(lambda s, p, nb, index: in_play.gather(s, p, nb, index, *list_sizes))
        v_scatter = over(
            lambda s, nb, part, part_nb, index, p: in_play.scatter(s, nb, part, part_nb, index, p, model.dt)
        )
        v_reached = over(in_play.reached)
        if damping.mode == "uniform":
            v_damp = lambda s, k, p: damp_tangent(s, k)  # noqa: E731
        else:
            v_damp = over(lambda s, k, p: damp_tangent(s, k, *local_groups(damping, model, s, p)))

        def chunk(n_steps, inputs: CaseInputs, state, nbrs, particles, subset, keep=None):
            part, part_particles, part_nbrs = v_gather(state, particles, nbrs, subset.index)
            part = part.set(  # this chunk's need
                contact_peak=jnp.zeros_like(part.contact_peak),
                wall_peak=jnp.zeros_like(part.wall_peak),
                list_peak=jnp.zeros_like(part.list_peak),
                facet_peak=jnp.zeros_like(part.facet_peak),
                facet_pair_peak=jnp.zeros_like(part.facet_pair_peak),
                facet_spill_peak=jnp.zeros_like(part.facet_spill_peak),
            )
            parts = _parts(model, part_particles, inputs, rooms, subset.in_play, batched, facet_room, spill_room)
            step = batched_step(parts)

            def one_step(carry):
                part, part_nbrs, done, reached = carry
                if damped:
                    part = v_damp(part, keep, part_particles)
                part, part_nbrs, _ = step(part, part_nbrs)
                return part, part_nbrs, done + 1, reached | v_reached(part, part_particles, subset.limit)

            def one_record(carry, _):
                carry = steps_until(one_step, lambda c: c[2], carry, model.record_every, n_steps)
                return carry, v_observe(carry[0], part_particles, subset)

            carry = (part, part_nbrs, jnp.zeros((), jnp.int32), jnp.zeros(inputs.angle_deg.shape, bool))
            (part, part_nbrs, _, reached), samples = lax.scan(one_record, carry, None, length=model.records_per_chunk)
            state, nbrs = v_scatter(state, nbrs, part, part_nbrs, subset.index, particles)
            return state, nbrs, part_nbrs, reached, samples

        return chunk

    of_batch, of_one = body(True), body(False)
    always_vmapped = reproducible_mode()

    def chunk(n_steps, inputs: CaseInputs, state, nbrs, particles, subset, keep=None):
        if always_vmapped or inputs.angle_deg.shape[0] > 1:
            return of_batch(n_steps, inputs, state, nbrs, particles, subset, keep)
        first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # noqa: E731
        out = of_one(n_steps, *(first(t) for t in (inputs, state, nbrs, particles, subset, keep)))
        state, nbrs, part_nbrs, reached, samples = out
        lead = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)  # noqa: E731
        return (
            lead(state),
            lead(nbrs),
            lead(part_nbrs),
            reached[None],
            jax.tree_util.tree_map(lambda x: x[:, None], samples),
        )

    return chunk


def tangent(chunk):
    """The chunk under forward mode in the angle: chunk(n_steps, inputs, state, nbrs, particles,
    subset, keep, d_state) -> (state, nbrs, part_nbrs, reached, samples, d_state), d_state the
    tangent d state / d angle (per deg) carried along."""

    def run(n_steps, inputs, state, nbrs, particles, subset, keep, d_state):
        def f(angle, s):
            # the primal keeps the inputs' gravity bit for bit; the tangent is chute.gravity's
            g = jax.vmap(chute.gravity)(angle)
            gravity = inputs.gravity + (g - lax.stop_gradient(g))
            return chunk(n_steps, inputs._replace(angle_deg=angle, gravity=gravity), s, nbrs, particles, subset, keep)

        out, d_out = jax.jvp(f, (inputs.angle_deg, state), (jnp.ones_like(inputs.angle_deg), d_state))
        return (*out, d_out[0])

    return run


def zero_tangent(tree):
    """Zero tangents of a pytree (float0 for its integer leaves)."""

    def zero(x):
        x = jnp.asarray(x)
        return jnp.zeros_like(x) if jnp.issubdtype(x.dtype, jnp.inexact) else jnp.zeros(x.shape, jax.dtypes.float0)

    return jax.tree_util.tree_map(zero, tree)


class Programs:
    """The compiled chunks of a process, by model and shape: (model, subset size, contact room,
    list sizes, mesh, observation, transform, tangent damping) -> a jitted chunk. A driver takes
    one (by default the process's `PROGRAMS`). `compile_ahead` compiles a program in a background
    thread before a run needs it (a run's larger subset sizes while its first chunks run: on a CPU
    a single run keeps one core busy, and XLA compiles on another).

    A model's programs are kept on the model (`_Table`), not here: they close over it, so a table
    here, even one keyed weakly, would keep every model alive, and with it each program's compiled
    code (on a CPU, memory maps: the test suite's process reached the kernel's limit of 65530
    and crashed in XLA). A model that is dropped takes its programs with it."""

    def _table(self, model: Model) -> _Table:
        """This Programs' record of `model`, on the model (next to its cached neighbor_fn)."""
        tables = vars(model).setdefault("_programs", weakref.WeakKeyDictionary())  # Programs -> _Table
        return tables.setdefault(self, _Table())

    def programs(self, model: Model) -> dict:
        """The compiled chunks of `model`, by key."""
        return dict(self._table(model).cache)

    def ran(self, model: Model, key) -> bool:
        """Whether the program `key` of `model` has run before (is compiled)."""
        return key in self._table(model).ran

    def call(self, model: Model, key, program, args):
        """program(*args), the program `key` of `model` (a first call compiles it, or loads it
        from the compilation cache)."""
        out = program(*args)
        self._table(model).ran.add(key)
        return out

    @staticmethod
    def key(size, rooms, list_sizes, mesh=None, observe=sample, transform="plain", damping=UNIFORM, facets=(0, 0, 0)):
        """The key of a program: what its shape and code depend on (`rooms`: of the pairs' and
        the walls' contact lists; `facets`: a mesh wall's
        candidate facets per particle, the room of its candidate pairs and of the particles in
        its facet table's wide cells)."""
        return (size, tuple(rooms), tuple(list_sizes), mesh, observe, transform, damping, facets)

    def chunk(
        self,
        model: Model,
        size: int,
        rooms: tuple,
        list_sizes,
        mesh=None,
        observe=sample,
        transform: str = "plain",
        damping: TangentDamping = UNIFORM,
        facets=(0, 0, 0),
    ):
        key = self.key(size, rooms, list_sizes, mesh, observe, transform, damping, facets)
        table = self._table(model)
        if key not in table.cache:
            ahead = table.ahead.pop(key, None)
            jitted = _jitted(model, key)
            table.cache[key] = jitted if ahead is None else _CompiledAhead(ahead, jitted)
        return key, table.cache[key]

    def compile_ahead(self, model: Model, key, args) -> None:
        """Start compiling the program `key` of `model` for arguments shaped as `args` (arrays or
        jax.ShapeDtypeStruct, with their shardings) in the background; `chunk` then hands it out."""
        table = self._table(model)
        if key in table.cache or key in table.ahead:
            return
        jitted = _jitted(model, key)

        table.ahead[key] = _background().submit(lambda: jitted.lower(*args).compile())

    def cancel_ahead(self, model: Model) -> None:
        """Drop the programs of `model` not yet compiled ahead (one being compiled finishes)."""
        table = self._table(model)
        for future in table.ahead.values():
            future.cancel()
        table.ahead.clear()


@dataclasses.dataclass
class _Table:
    """One model's programs in one Programs: key -> jitted chunk, the keys that have run
    (compiled), and key -> Future of a program compiled ahead."""

    cache: dict = dataclasses.field(default_factory=dict)
    ran: set = dataclasses.field(default_factory=set)
    ahead: dict = dataclasses.field(default_factory=dict)


def _jitted(model: Model, key):
    """The jitted chunk of `key` (Programs.key)."""
    size, rooms, list_sizes, mesh, observe, transform, damping, (_, facet_room, spill_room) = key
    body = make_chunk(
        model,
        list_sizes,
        rooms,
        observe,
        damped=transform == "tangent",
        damping=damping,
        facet_room=facet_room,
        spill_room=spill_room,
    )
    fn = tangent(body) if transform == "tangent" else body
    n_extra = 2 if transform == "tangent" else 0
    if mesh is None:
        return jax.jit(fn)
    cases = PartitionSpec("cases")
    out_specs = (cases,) * 4 + (PartitionSpec(None, "cases"),) + (cases,) * (n_extra // 2)
    if reproducible_mode():  # the single-device program on each device's slots (per_device.py says why)
        return PerDevice(fn, mesh, out_specs)
    return jax.jit(
        jax.shard_map(
            fn,
            mesh=mesh,
            in_specs=(PartitionSpec(),) + (cases,) * (5 + n_extra),
            out_specs=out_specs,
            check_vma=False,
        )
    )


_executor = None


def _background():
    """The one background thread that compiles programs ahead."""
    global _executor
    if _executor is None:
        _executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="jaxchute-compile")
    return _executor


class _CompiledAhead:
    """A chunk compiled ahead (a Future of a jax Compiled), called as the jitted chunk is; if
    compiling it failed, or it does not take the arguments it is given, the jitted chunk runs."""

    def __init__(self, future, jitted):
        self.future, self.jitted = future, jitted

    def __call__(self, *args):
        try:
            compiled = self.future.result()
        except Exception:  # noqa: BLE001 - the jitted chunk compiles it again, and raises what it raises
            return self.jitted(*args)
        try:
            return compiled(*args)
        except (TypeError, ValueError):  # arguments not as foreseen (shapes, shardings)
            return self.jitted(*args)

    def _cache_size(self):
        """Compilations of this program: the one ahead, and any by the jitted chunk."""
        return int(self.future.done() and self.future.exception() is None) + self.jitted._cache_size()


PROGRAMS = Programs()
