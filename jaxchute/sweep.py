"""A grid of angles and seeds as ONE vmapped, jitted program (design.md, part 7).

    results = sweep(config, angles=[15, 30, 45, 60], seeds=[0, 1])   # angle-major order

The program runs a batch of slots: the per-case Particles (from `make_inflow(config, seed)`),
States and neighbour lists are stacked along a leading axis, one slot per case in progress.
Each slot runs one case at a time and takes the next case waiting when its case ends (its
chute empty, t_end reached, or a fault), so short cases do not wait for long ones. Each chunk
runs on every slot's particles in play (in_play.py), in subsets of one size for the batch (the
smallest compiled size that holds the busiest slot), and `lax.scan`s over steps, each step being

    vmap(advance) -> vmap(needs_rebuild) -> ONE decision jnp.any(...) -> lax.cond(any, vmap(rebuild), identity)
    -> vmap(interact)

The cond's predicate is a scalar outside the vmap, so the slots rebuild all their lists when any
of them needs it and never otherwise (under vmap a cond on a per-case predicate would become a
select and rebuild at every step); a case's `n_rebuilds` counts those decisions while it ran.

Chunks, records, overflow recovery and the end of a case follow `engine.run_case`:
- a neighbour-list overflow in any slot grows every slot's list and reruns the chunk;
- a contact-list overflow in any slot grows the engine's contact list and reruns the chunk;
- a particle out of play within reach in any slot (`in_play.reached`) reruns the chunk with
  every waiting particle in play;
- a fault (NaN, blow-up) ends its case at the last good chunk boundary (with the fault's
  message), and the chunk is rerun for the others;
- a case whose chute is empty at a chunk boundary, or that reached t_end, ends there (its state
  and records are those of that boundary, as a single run's would be).

With more than one device the slots are sharded over a 1-D mesh ("cases"), their number a
multiple of the device count (slots without a case run on, their results dropped). Each device
runs its slots as a batch of its own (`jax.shard_map`): its rebuild decision and step loop are
its own, with no exchange between devices inside a chunk. The number of slots is
`default_batch_size` (or `batch_size`); over several machines, jaxchute/distributed.py gives
each process its share of the cases.
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
import weakref

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxchute import chute, engine as eng, in_play, neighbors
from jaxchute.insertion import make_inflow
from jaxchute.state import FLOWING

__all__ = ["sweep", "run_cases", "case_config", "pad_cases", "default_batch_size"]


def case_config(config, angle, seed):
    """`config` with chute.angle_deg and insertion.seed of one case (as `engine.simulate`)."""
    return dataclasses.replace(config, chute=dataclasses.replace(config.chute, angle_deg=float(angle)),
                               insertion=dataclasses.replace(config.insertion, seed=int(seed)))


def pad_cases(n_cases, n_devices):
    """Indices of the padded batch: 0..n_cases-1, then the last case repeated up to a multiple of n_devices."""
    padded = math.ceil(n_cases / n_devices) * n_devices
    return list(range(n_cases)) + [n_cases - 1] * (padded - n_cases)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


def _take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


_CHUNKS = weakref.WeakKeyDictionary()   # engine -> {(subset size, contact room, list sizes): jitted batched chunk}


def _batched_chunk(engine, size, mesh=None):
    """The jitted batched chunk of `engine` on subsets of `size` particles, over the devices of
    `mesh` (None: one device) (cached: one compilation per engine, size, contact room, list
    sizes, mesh and batch shape)."""
    cache = _CHUNKS.setdefault(engine, {})
    key = (size, engine.contact_room(size), engine.list_sizes(size), mesh)
    if key not in cache:
        cache[key] = _make_batched_chunk(engine, key[1], key[2], mesh)
    return cache[key]


def _batched_parts(engine, particles, gravity, contact_capacity=None, play=None):
    """`Engine.step_parts` of every case, vmapped over the batch's leading axis (`play` (C, N)
    the particles in play of each case, default all)."""
    def batched(i):
        def run(*args):
            def one(p, g, pl, *a):
                return engine.step_parts(p, g, contact_capacity=contact_capacity, play=pl)[i](*a)
            return jax.vmap(one, in_axes=(0, 0, None if play is None else 0) + (0,) * len(args))(
                particles, gravity, play, *args)
        return run
    return tuple(batched(i) for i in range(4))


def _make_batched_chunk(engine, contact_room, list_sizes, mesh=None):
    n_species, dt = len(engine.config.species), engine.model.dt
    snapshot = engine.config.run.snapshot_every > 0
    v_sample = jax.vmap(lambda s, p, sub: eng.sample(s, p, n_species, dt, snapshot, sub))
    v_gather = jax.vmap(lambda s, p, nb, index: in_play.gather(s, p, nb, index, *list_sizes))
    v_scatter = jax.vmap(lambda s, nb, part, part_nb, index: in_play.scatter(s, nb, part, part_nb, index, dt))
    v_reached = jax.vmap(in_play.reached)

    def chunk(state, nbrs, particles, subset, angle_deg, n_steps):
        """`n_steps` steps of every slot (at most records_per_chunk records), counted here: the
        slots' cases may have started at different steps."""
        gravity = jax.vmap(chute.gravity)(angle_deg.astype(engine.dtype))
        part, part_particles, part_nbrs = v_gather(state, particles, nbrs, subset.index)
        batch_step = batched_step(_batched_parts(engine, part_particles, gravity, contact_room, subset.in_play))

        def step(carry):
            part, part_nbrs, done, reached = carry
            part, part_nbrs, _ = batch_step(part, part_nbrs)
            return part, part_nbrs, done + 1, reached | v_reached(part, part_particles, subset.limit)

        def one_record(carry, _):
            carry = eng.steps_until(step, lambda c: c[2], carry, engine.record_every, n_steps)
            return carry, v_sample(carry[0], part_particles, subset)

        carry = (part, part_nbrs, jnp.zeros((), jnp.int32), jnp.zeros(angle_deg.shape, bool))
        (part, part_nbrs, _, reached), samples = lax.scan(one_record, carry, None, length=engine.records_per_chunk)
        state, nbrs = v_scatter(state, nbrs, part, part_nbrs, subset.index)
        return state, nbrs, part_nbrs, reached, samples

    if mesh is None:
        return jax.jit(chunk)
    # each device runs its own cases: their rebuild decisions and loops are its own, with no
    # exchange between devices inside the chunk
    cases = PartitionSpec("cases")
    return jax.jit(jax.shard_map(chunk, mesh=mesh, in_specs=(cases,) * 5 + (PartitionSpec(),),
                                 out_specs=(cases,) * 4 + (PartitionSpec(None, "cases"),), check_vma=False))


def _reallocate(engine, state, overflowed_nbrs, place):
    """Every case's list rebuilt on `state` with the sizes of `Engine.grow_lists` (where any
    case ran out), the histories carried over."""
    pairs, cells = engine.grow_lists(overflowed_nbrs)
    position = np.asarray(jax.device_get(state.position))
    new = _stack([neighbors.allocate(engine.neighbor_fn, engine.grid, jnp.asarray(x), pairs, cells) for x in position])
    history = jax.vmap(lambda h, old, idx: neighbors.remap_history(h, old, idx, engine.n))(
        state.pair_history, overflowed_nbrs.idx, new.idx)
    return state.set(pair_history=history), place(new)


def _mesh(devices):
    """The 1-D mesh ("cases") of `devices`; None for one device."""
    return Mesh(np.array(devices), ("cases",)) if len(devices) > 1 else None


def _placer(mesh):
    """A function that puts a batched pytree on the devices of `mesh` (sharded along its first
    axis); the identity without a mesh."""
    if mesh is None:
        return lambda tree: tree
    sharding = NamedSharding(mesh, PartitionSpec("cases"))
    return lambda tree: jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


def sweep(config, angles, seeds=None, progress=False, batch_size=None):
    """Run every (angle, seed) of the grid; returns one `Results` per case, angle-major:
    [(a0, s0), (a0, s1), ..., (a1, s0), ...]. `seeds` defaults to insertion.seed. See `run_cases`."""
    seeds = [config.insertion.seed] if seeds is None else [int(s) for s in seeds]
    return run_cases(config, [(float(a), s) for a in angles for s in seeds], progress, batch_size)


def case_bytes(engine):
    """An estimate of the memory (bytes) one case of a batch needs: its State, list and
    Particles, times 4 for the chunk's temporaries (the contact list, the new history, the
    rebuild's cell list and remap; measured: 2-3x the state on the paper case)."""
    particles, state, nbrs = engine.init(make_inflow(engine.config, seed=0))
    arrays = jax.tree_util.tree_leaves((particles, state, nbrs.idx, nbrs.reference_position))
    return 4 * sum(int(np.asarray(x).nbytes) for x in arrays)


def device_bytes(device):
    """Memory (bytes) of `device`: its allocator's limit where it reports one (GPU), else half
    of this machine's physical memory (CPU)."""
    stats = device.memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"])
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2


CPU_SLOT_PARTICLES = 2000   # particles that one CPU device holds side by side in a batch


def default_batch_size(engine, devices):
    """The slots of a sweep's batch (a multiple of the device count). On CPU, as many cases per
    device as hold CPU_SLOT_PARTICLES particles together, at least one: a vmapped batch of the
    paper's 2000-particle cases on one CPU device is no faster than its cases one after another
    (261 s against 209 s for the 4 angles' first 0.5 s, experiments/bench_sweep.py), while small
    cases are dominated by a step's fixed cost, which a batch shares. Elsewhere as many cases as
    fit the devices' memory (`case_bytes` per case)."""
    if getattr(devices[0], "platform", None) == "cpu":
        return max(1, CPU_SLOT_PARTICLES // engine.n) * len(devices)
    per_device = max(1, device_bytes(devices[0]) // case_bytes(engine))
    return per_device * len(devices)


def run_cases(config, cases, progress=False, batch_size=None, devices=None):
    """Run the (angle, seed) `cases` through one vmapped batch of `batch_size` slots (default
    `default_batch_size`; rounded to a multiple of the device count, at most the cases padded
    to one), sharded over `devices` (default this process's devices, `jax.local_devices()`):
    each slot runs one case at a time and takes the next case waiting when its case ends.
    Returns one `Results` per case, in order."""
    cases = [(float(a), int(s)) for a, s in cases]
    if not cases:
        return []
    engine = eng.engine_for(config)
    devices = list(devices or jax.local_devices())
    if batch_size is None:
        batch_size = default_batch_size(engine, devices)
    n_slots = len(pad_cases(min(max(batch_size, 1), len(cases)), len(devices)))
    return _run_slots(engine, config, cases, n_slots, devices, progress)


def initial_batch(engine, config, cases):
    """(particles, state, nbrs) at t = 0 of the (angle, seed) `cases`, stacked along a leading
    axis (one inflow per distinct seed)."""
    inits = {s: engine.init(make_inflow(case_config(config, 0.0, s), seed=s)) for s in {s for _, s in cases}}
    return tuple(_stack([inits[s][part] for _, s in cases]) for part in range(3))


def batched_step(parts):
    """step(state, nbrs) -> (state, nbrs, rebuilt) of a batch from its vmapped `_batched_parts`:
    one rebuild decision for the whole batch (any case that needs it)."""
    advance_fn, needs_fn, rebuild_fn, interact_fn = parts
    return lambda state, nbrs: eng.step_with_rebuild(state, nbrs, advance_fn, lambda s, nb: jnp.any(needs_fn(s, nb)),
                                                     rebuild_fn, interact_fn)


def _put(batch, slot, tree):
    """The host batch `batch` with slot `slot` replaced by `tree` (one case's arrays)."""
    def put(b, x):
        b = np.array(b)
        b[slot] = x
        return b
    return jax.tree_util.tree_map(put, batch, tree)


def _run_slots(engine, config, cases, n_slots, devices, progress):
    """The `cases` through the `n_slots` slots of one vmapped batch sharded over `devices`.

    A slot's case ends at a chunk boundary: its chute is empty, t_end is reached, or it faulted
    (then it keeps the state and records of the last good boundary, and the chunk is rerun for
    the others). The slot then takes the next case waiting; a slot with none left runs on
    without a case (its results are not kept, nor does it count for the subset size or the
    overflow and fault checks)."""
    cfg = engine.config
    n_steps = math.ceil(cfg.run.t_end / cfg.run.dt - 1e-9)
    mesh = _mesh(devices)
    place = _placer(mesh)
    inflows = {}

    def start(i):
        """(particles, state, nbrs, angle) of case i at t = 0, on the host."""
        angle, seed = cases[i]
        if seed not in inflows:
            inflows[seed] = make_inflow(case_config(config, 0.0, seed), seed=seed)
        return jax.device_get((*engine.init(inflows[seed]), jnp.asarray(angle, engine.dtype)))

    queue = list(range(len(cases)))
    slot_case = [queue.pop(0) if queue else None for _ in range(n_slots)]
    host = _stack([start(c if c is not None else len(cases) - 1) for c in slot_case])
    particles, state, nbrs, angle = place(host)
    host_particles = jax.device_get(particles)

    n = len(cases)
    records = [[] for _ in range(n)]
    snapshots = [[] for _ in range(n)]
    finals, faults = [None] * n, [None] * n
    info = {"n_overflows": 0, "n_reach_reruns": 0, "fault": None, "compile_s": 0.0}
    everyone = False   # after a chunk that `reached` out of play: rerun it with every waiting particle
    bar = eng._progress(progress, n_steps * n, f"sweep of {n} cases in {n_slots} slots")
    t0 = time.perf_counter()

    def refill(slots):
        """Put the next cases waiting into the free `slots` (a host round trip)."""
        nonlocal particles, state, nbrs, angle, host_particles
        free = [s for s in slots if queue]
        if not free:
            return
        batch = jax.device_get((particles, state, nbrs, angle))
        for s in free:
            slot_case[s] = queue.pop(0)
            batch = _put(batch, s, start(slot_case[s]))
        particles, state, nbrs, angle = place(batch)
        host_particles = batch[0]

    try:
        while any(c is not None for c in slot_case):
            active = np.array([c is not None for c in slot_case])
            at = np.asarray(jax.device_get(state.step))
            chunk_steps = int(min(engine.records_per_chunk * engine.record_every, np.min(n_steps - at[active])))
            subset = engine.subsets(state, particles, chunk_steps * cfg.run.dt, everyone, active)
            state_new, nbrs_new, part_nbrs, reached, samples = _batched_chunk(engine, subset.index.shape[1], mesh)(
                state, nbrs, particles, place(subset), angle, jnp.asarray(chunk_steps, jnp.int32))
            if np.any(np.asarray(neighbors.overflowed(part_nbrs))[active]):
                info["n_overflows"] += 1
                engine.grow_lists(part_nbrs)
                state, nbrs = place(engine.fit(state, nbrs))
                continue
            if np.any(np.asarray(jax.device_get(state_new.contact_overflow))[active]):
                info["n_overflows"] += 1
                engine.grow_contacts(subset.index.shape[1])
                continue
            if np.any(np.asarray(jax.device_get(reached))[active]):
                info["n_reach_reruns"] += 1
                everyone = True
                continue
            everyone = False
            fault_step = np.asarray(jax.device_get(state_new.fault_step))
            faulty = list(np.flatnonzero(active & (fault_step >= 0)))
            if faulty:   # those cases end at the last good boundary; the chunk is rerun for the others
                for s in faulty:
                    c = slot_case[s]
                    faults[c] = eng._fault_message(_take(state_new, int(s)), _take(state, int(s)), cfg.run.dt,
                                                   engine.model.max_speed)
                    finals[c], slot_case[s] = jax.device_get(_take(state, int(s))), None
                refill(faulty)
                continue
            samples = jax.device_get(samples)
            steps = np.asarray(samples["step"])                     # (records, slots)
            fresh = np.diff(np.concatenate([at[None], steps]), axis=0) > 0
            state, nbrs = state_new, nbrs_new
            status = np.asarray(jax.device_get(state.status))
            snapshot = samples.pop("snapshot", None)
            ended = []
            for s in np.flatnonzero(active):
                c = slot_case[s]
                keep = fresh[:, s]
                records[c].append({k: np.asarray(v)[keep, s] for k, v in samples.items()})
                if snapshot is not None:
                    snapshots[c] += eng.snapshot_frames({k: np.asarray(v)[keep, s] for k, v in snapshot.items()},
                                                        steps[keep, s], cfg.run.snapshot_every,
                                                        _take(host_particles, s), cfg.run.dt)
                if not np.any(status[s] <= FLOWING) or steps[-1, s] >= n_steps:
                    finals[c], slot_case[s] = jax.device_get(_take(state, int(s))), None
                    ended.append(s)
            refill(ended)
            if bar is not None:
                bar.update(chunk_steps * int(active.sum()))
                in_chute = int(np.sum(np.asarray(samples["n_in_chute"])[-1][active]))
                bar.set_postfix_str(f"cases done {sum(f is not None for f in finals)}/{n} in_chute={in_chute}")
    finally:
        if bar is not None:
            bar.total = bar.n
            bar.refresh()
            bar.close()
    wall = time.perf_counter() - t0

    out = []
    for i, (a, s) in enumerate(cases):
        case_info = dict(info, wall_time_s=wall, snapshots=snapshots[i], fault=faults[i],
                         capacity=(int(nbrs.max_occupancy), int(nbrs.cell_list_capacity)),
                         contact_capacity=engine.contact_capacity)
        series = ({k: np.concatenate([r[k] for r in records[i]]) for k in records[i][0]} if records[i] else {})
        particles_i = engine.particles(inflows[s])
        r = eng.collect(case_config(config, a, s), finals[i], jax.device_get(particles_i), series, case_info)
        r.extra_attrs.update({"sweep_n_cases": n, "sweep_n_slots": n_slots, "sweep_n_devices": len(devices)})
        out.append(r)
    return out
