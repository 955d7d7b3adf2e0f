"""A grid of angles and seeds as ONE vmapped, jitted program (design.md, part 7).

    results = sweep(config, angles=[15, 30, 45, 60], seeds=[0, 1])   # angle-major order

Every case (angle, seed) of the grid is one slice of a batch: the per-case Particles (from
`make_inflow(config, seed)`), States and neighbour lists are stacked along a leading "cases"
axis. Each chunk runs on every case's particles in play (in_play.py), in subsets of one size
for the batch (the smallest compiled size that holds the busiest case), and `lax.scan`s over
steps, each step being

    vmap(advance) -> vmap(needs_rebuild) -> ONE decision jnp.any(...) -> lax.cond(any, vmap(rebuild), identity)
    -> vmap(interact)

The cond's predicate is a scalar outside the vmap, so the batch rebuilds all its lists when any
case needs it and never otherwise (under vmap a cond on a per-case predicate would become a
select and rebuild at every step). The batch's rebuild count is kept in a scalar; every case's
`n_rebuilds` is the batch's.

Chunks, records, overflow recovery and the end of a run follow `engine.run_case`:
- a neighbour-list overflow in any case grows every case's list and reruns the chunk;
- a contact-list overflow in any case grows the engine's contact list and reruns the chunk;
- a particle out of play within reach in any case (`in_play.reached`) reruns the chunk with
  every waiting particle in play;
- a fault (NaN, blow-up) in any case stops the whole batch at the last good chunk boundary;
  the faulty case's message says what happened, the others' that the sweep was stopped;
- a case whose chute is empty at a chunk boundary is finished there (its state and records are
  those of that boundary, as a single run's would be); the batch goes on until every case is
  finished or t_end is reached.

With more than one device the batch axis is sharded over a 1-D mesh ("cases"), the batch padded
to a multiple of the device count by repeating the last case (its copy never changes the
rebuild decision: it needs a rebuild exactly when the original does); the padding is dropped.
A grid larger than memory holds (`default_batch_size`, or `batch_size`) runs as several batches,
one after another; over several machines, jaxchute/distributed.py gives each process its share.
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


def _batched_chunk(engine, size):
    """The jitted batched chunk of `engine` on subsets of `size` particles (cached: one
    compilation per engine, size, contact room, list sizes and batch shape)."""
    cache = _CHUNKS.setdefault(engine, {})
    key = (size, engine.contact_room(size), engine.capacity)
    if key not in cache:
        cache[key] = _make_batched_chunk(engine, key[1])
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


def _make_batched_chunk(engine, contact_room):
    n_species, dt = len(engine.config.species), engine.model.dt
    snapshot = engine.config.run.snapshot_every > 0
    v_sample = jax.vmap(lambda s, p, sub: eng.sample(s, p, n_species, dt, snapshot, sub))
    v_gather = jax.vmap(lambda s, p, nb, index: in_play.gather(s, p, nb, index, *engine.capacity))
    v_scatter = jax.vmap(lambda s, part, nb, index, play: in_play.scatter(s, part, nb, index, play, dt))
    v_reached = jax.vmap(in_play.reached)

    def chunk(state, nbrs, particles, subset, angle_deg, last_step, batch_rebuilds):
        gravity = jax.vmap(chute.gravity)(angle_deg.astype(engine.dtype))
        part, part_particles, part_nbrs = v_gather(state, particles, nbrs, subset.index)
        batch_step = batched_step(_batched_parts(engine, part_particles, gravity, contact_room, subset.in_play))

        def step(carry):
            part, part_nbrs, count, reached = carry
            part, part_nbrs, need = batch_step(part, part_nbrs)
            return part, part_nbrs, count + need.astype(jnp.int32), reached | v_reached(part, part_particles, subset.limit)

        def one_record(carry, _):
            # every case has done the same number of steps: one scalar decision for the batch
            carry = eng.steps_until(step, lambda c: c[0].step[0], carry, engine.record_every, last_step)
            return carry, v_sample(carry[0], part_particles, subset)

        carry = (part, part_nbrs, batch_rebuilds, jnp.zeros(angle_deg.shape, bool))
        (part, part_nbrs, batch_rebuilds, reached), samples = lax.scan(one_record, carry, None,
                                                                       length=engine.records_per_chunk)
        state, nbrs = v_scatter(state, part, part_nbrs, subset.index, subset.in_play)
        return state, nbrs, part_nbrs, reached, batch_rebuilds, samples

    return jax.jit(chunk)


def _reallocate(engine, state, overflowed_nbrs, place):
    """Every case's list rebuilt on `state` with the sizes of `Engine.grow_lists` (where any
    case ran out), the histories carried over."""
    k, cells = engine.grow_lists(overflowed_nbrs)
    position = np.asarray(jax.device_get(state.position))
    new = _stack([neighbors.allocate(engine.neighbor_fn, engine.grid, jnp.asarray(x), k, cells) for x in position])
    history = jax.vmap(neighbors.remap_history)(state.pair_history, overflowed_nbrs.idx, new.idx)
    return state.set(pair_history=history), place(new)


def _placer(devices):
    """A function that puts a batched pytree on `devices` (sharded along its first axis)."""
    if len(devices) <= 1:
        return lambda tree: tree
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(devices), ("cases",))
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


def default_batch_size(engine, devices):
    """The most cases per batch that fit the devices' memory (`case_bytes` per case), a
    multiple of the device count."""
    per_device = max(1, device_bytes(devices[0]) // case_bytes(engine))
    return per_device * len(devices)


def run_cases(config, cases, progress=False, batch_size=None, devices=None):
    """Run the (angle, seed) `cases` in vmapped batches of at most `batch_size` cases (default:
    what fits in memory, `default_batch_size`), each batch sharded over `devices` (default this
    process's devices, `jax.local_devices()`); returns one `Results` per case, in order."""
    cases = [(float(a), int(s)) for a, s in cases]
    if not cases:
        return []
    engine = eng.engine_for(config)
    devices = list(devices or jax.local_devices())
    if batch_size is None:
        batch_size = default_batch_size(engine, devices)
    batch_size = max(len(devices), batch_size // len(devices) * len(devices))
    results = []
    for batch, first in enumerate(range(0, len(cases), batch_size)):
        for r in _run_batch(engine, config, cases[first:first + batch_size], devices, progress):
            r.extra_attrs["sweep_batch"] = batch
            results.append(r)
    return results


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


def _run_batch(engine, config, cases, devices, progress):
    """One vmapped batch of `cases`, sharded over `devices`."""
    cfg = engine.config
    n_steps = math.ceil(cfg.run.t_end / cfg.run.dt - 1e-9)
    n_devices = len(devices)
    order = pad_cases(len(cases), n_devices)
    place = _placer(devices)
    particles, state, nbrs = place(initial_batch(engine, config, [cases[i] for i in order]))
    angle = place(jnp.asarray([cases[i][0] for i in order], engine.dtype))
    batch_rebuilds = jnp.zeros((), jnp.int32)

    n = len(cases)
    records = [[] for _ in range(n)]
    snapshots = [[] for _ in range(n)]
    finished = [None] * n            # the state of a case at the boundary where its chute emptied
    info = {"n_overflows": 0, "n_reach_reruns": 0, "fault": None, "compile_s": 0.0}
    everyone = False   # after a chunk that `reached` out of play: rerun it with every waiting particle
    faults = [None] * n
    host_particles = jax.device_get(particles)
    bar = eng._progress(progress, n_steps, f"sweep of {n} cases")
    t0 = time.perf_counter()
    try:
        while int(state.step[0]) < n_steps and not all(f is not None for f in finished):
            chunk_steps = min(engine.records_per_chunk * engine.record_every, n_steps - int(state.step[0]))
            subset = engine.subsets(state, particles, chunk_steps * cfg.run.dt, everyone)
            state_new, nbrs_new, part_nbrs, reached, rebuilds_new, samples = _batched_chunk(
                engine, subset.index.shape[1])(state, nbrs, particles, place(subset), angle, n_steps, batch_rebuilds)
            if np.any(neighbors.overflowed(part_nbrs)):
                info["n_overflows"] += 1
                engine.grow_lists(part_nbrs)
                continue
            if bool(np.any(jax.device_get(state_new.contact_overflow))):
                info["n_overflows"] += 1
                engine.grow_contacts()
                continue
            if bool(np.any(jax.device_get(reached))):
                info["n_reach_reruns"] += 1
                everyone = True
                continue
            everyone = False
            samples = jax.device_get(samples)
            fault_step = np.asarray(jax.device_get(state_new.fault_step))[:n]
            if np.any(fault_step >= 0):
                for i in np.flatnonzero(fault_step >= 0):
                    if finished[i] is None:
                        faults[i] = eng._fault_message(_take(state_new, int(i)), _take(state, int(i)),
                                                       cfg.run.dt, engine.model.max_speed)
                if any(f is not None for f in faults):
                    break  # keep the states and records of the last good chunk boundary
            steps = np.asarray(samples["step"])                     # (records, cases)
            fresh = np.diff(np.concatenate([[int(state.step[0])], steps[:, 0]])) > 0
            state, nbrs, batch_rebuilds = state_new, nbrs_new, rebuilds_new
            status = np.asarray(jax.device_get(state.status))
            snapshot = samples.pop("snapshot", None)
            for i in range(n):
                if finished[i] is None:
                    records[i].append({k: np.asarray(v)[fresh, i] for k, v in samples.items()})
                    if snapshot is not None:
                        snapshots[i] += eng.snapshot_frames(
                            {k: np.asarray(v)[fresh, i] for k, v in snapshot.items()}, steps[fresh, i],
                            cfg.run.snapshot_every, _take(host_particles, i), cfg.run.dt)
                    if not np.any(status[i] <= FLOWING):
                        finished[i] = jax.device_get(_take(state, i))
            if bar is not None:
                bar.update(int(state.step[0]) - bar.n)
                in_chute = int(np.sum(np.asarray(samples["n_in_chute"])[-1, :n]))
                bar.set_postfix_str(f"t={float(steps[-1, 0]) * cfg.run.dt:.3f}s in_chute={in_chute} "
                                    f"rebuilds={int(batch_rebuilds)}")
    finally:
        if bar is not None:
            bar.total = bar.n
            bar.refresh()
            bar.close()
    wall = time.perf_counter() - t0

    if any(f is not None for f in faults):
        bad = [f"{cases[i][0]:g} deg seed {cases[i][1]}" for i in range(n) if faults[i] is not None]
        stopped = (f"sweep stopped: a fault in case {', '.join(bad)}; results are kept up to "
                   f"t = {int(state.step[0]) * cfg.run.dt:.6f} s")
    host_state = jax.device_get(state)
    out = []
    for i, (a, s) in enumerate(cases):
        case_info = dict(info, wall_time_s=wall, snapshots=snapshots[i], capacity=(int(nbrs.max_occupancy), int(nbrs.cell_list_capacity)),
                         contact_capacity=engine.contact_capacity)
        if finished[i] is None and any(f is not None for f in faults):
            case_info["fault"] = faults[i] or stopped
        final = finished[i] if finished[i] is not None else _take(host_state, i)
        series = ({k: np.concatenate([r[k] for r in records[i]]) for k in records[i][0]} if records[i] else {})
        r = eng.collect(case_config(config, a, s), final, _take(host_particles, i), series, case_info)
        r.extra_attrs.update({"sweep_n_cases": n, "sweep_batch_rebuilds": int(batch_rebuilds),
                              "sweep_n_devices": n_devices})
        out.append(r)
    return out
