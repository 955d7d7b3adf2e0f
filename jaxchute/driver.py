"""The one host driver of every run: cases through the compiled chunk (chunk.py) in a batch of
slots, with overflow recovery, particles in play, the reach check, faults and progress.

    runs, capacities = run(model, [Case(inputs, inflow, label)], n_slots=1)   # a single run
    runs, capacities = run(model, cases, n_slots=4, devices=jax.local_devices())   # a sweep

A single run is a batch of one slot; a sweep a batch of several, sharded over the devices;
a forward-mode run (`transform="tangent"`) carries d state / d angle with each case; a
validation run records every step (`observe=chunk.trajectory`). Python sees only the chunk
boundaries (about every 2000 steps), where it:

- grows the lists' room and reruns the chunk when a list overflowed in any case (the neighbour
  list of a subset size, a row of cells, or the contact list: `Capacities`, returned to the
  caller for its next runs);
- reruns the chunk with every waiting particle in play when a particle out of play came
  within reach (in_play.py);
- ends a case that faulted (NaN, blow-up) at its last record before the fault, with the
  fault's message: the chunk is rerun up to that record for every case, then the faulty case
  ends there and the others go on;
- ends a case whose chute is empty (with the collection box: whose beads all rest in it,
  collection.at_rest), or that reached its last step, and puts the next case
  waiting into its slot (a slot with none left runs on without a case, its results dropped).

With canonical lists (neighbors.py), closed-form waiting particles (state.py) and gravity
computed once per case (model.case_inputs), a case gives the same numbers, to the last bit on
a CPU, whichever slot, batch, subset size or device it runs in.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec, SingleDeviceSharding

from jaxchute import collection, in_play, neighbors, room, runtime
from jaxchute._jaxmd import partition
from jaxchute.chunk import PROGRAMS, UNIFORM, Programs, sample, zero_tangent
from jaxchute.model import Capacities, CaseInputs, Model, fit, initial_state, make_particles
from jaxchute.state import FLOWING


class SimulationFault(RuntimeError):
    """A NaN or a runaway particle: the message names step, time and particle."""


@dataclass
class Case:
    """One case to run: its inputs (model.case_inputs), its inflow (insertion.Inflow), a label
    for progress, and for forward-mode runs the factor `keep` (exp(-damping dt)) by which its
    tangents are multiplied at every step."""

    inputs: CaseInputs
    inflow: object
    label: str = ""
    keep: float = 1.0


@dataclass
class CaseRun:
    """What a run of one case gave (host arrays): its final state and particles, the series of
    its observations (concatenated records), its snapshot frames, the fault message (None:
    none), per kept chunk its last step, wall seconds and rebuilds so far, and the final list
    of every particle `nbrs` (its open contacts), and the case's `inflow` (insertion.Inflow: the
    particles' diameters in float64, whatever the run's precision). Forward mode
    adds the final tangent `d_state` and `boundary`: at each chunk boundary the time (s), mean
    v_z of the particles in the chute (m/s), its tangent (m/s/deg) and the largest
    |d position / d angle| among them (m/deg)."""

    state: object
    particles: object
    series: dict
    snapshots: list
    fault: str | None
    chunks: list
    wall_time_s: float
    n_overflows: int
    n_reach_reruns: int
    nbrs: object = None
    inflow: object = None
    d_state: object = None
    boundary: dict = field(default_factory=dict)


def last_step_of(model: Model) -> int:
    """The last step of a run of the model's case: run.t_end / run.dt, rounded up."""
    return math.ceil(model.case.run.t_end / model.dt - 1e-9)


def spread(n_slots, n_devices):
    """The slots of a batch in the order its first cases fill them: one slot of each device in
    turn (device d holds the slots d * n_slots / n_devices onwards), so that neighbouring cases of
    a sweep (the seeds of one angle, which last about as long) go to different devices."""
    per = n_slots // n_devices
    return [d * per + k for k in range(per) for d in range(n_devices)]


def _subset_like(subset, size):
    """The shapes of a placed batch of `Subset`s of `size` particles each, as `subset`'s (for
    compiling ahead)."""

    def like(x):
        return jax.ShapeDtypeStruct((*x.shape[:-1], size), x.dtype, sharding=x.sharding)

    return subset._replace(index=like(subset.index), in_play=like(subset.in_play))


def _mesh(devices):
    """The 1-D mesh ("cases") of `devices`; None for one device."""
    return Mesh(np.array(devices), ("cases",)) if len(devices) > 1 else None


def _placer(mesh, device):
    """Puts a batched pytree on the devices of `mesh` (sharded along its first axis), or on
    `device` (committed to it, as a chunk's outputs are, also those of a chunk compiled ahead):
    every call of a chunk then sees arrays placed alike (one compilation)."""
    sharding = SingleDeviceSharding(device) if mesh is None else NamedSharding(mesh, PartitionSpec("cases"))

    def put(x):
        return x if getattr(x, "dtype", None) == jax.dtypes.float0 else jax.device_put(x, sharding)

    return lambda tree: jax.tree_util.tree_map(put, tree)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *x: np.stack(x), *trees)


def _take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _put(batch, slot, tree):
    """The host batch `batch` with slot `slot` replaced by `tree` (one case's arrays)."""

    def put(b, x):
        b = np.array(b)
        b[slot] = x
        return b

    return jax.tree_util.tree_map(put, batch, tree)


def _portable(nbrs) -> dict:
    """A host neighbour list as plain arrays and sizes (its update function is a closure that
    cannot be pickled): for checkpoints."""
    return {
        "idx": np.asarray(nbrs.idx),
        "reference_position": np.asarray(nbrs.reference_position),
        "code": np.asarray(nbrs.error.code),
        "max_occupancy": int(nbrs.max_occupancy),
        "cell_list_capacity": int(nbrs.cell_list_capacity),
    }


def _restored(model: Model, portable: dict):
    """The neighbour list of `_portable` again, with the model's update function."""
    return neighbors.flat_list(
        portable["idx"],
        portable["reference_position"],
        partition.PartitionError(portable["code"]),
        portable["cell_list_capacity"],
        portable["max_occupancy"],
        model.neighbor_fn.update,
    )


def fault_message(faulty, kept, dt, max_speed) -> str:
    """The message of a fault in `faulty` (a state past it); `kept` is the last good state."""
    step, i, speed = int(faulty.fault_step), int(faulty.fault_particle), float(faulty.fault_speed)
    return (
        f"run stopped: particle {i} blew up at step {step} (t = {step * dt:.6f} s): speed {speed:.4g} m/s "
        f"(NaN or above the bound {max_speed:.3g} m/s); results are kept up to t = {int(kept.step) * dt:.6f} s"
    )


def snapshot_frames(snapshot, steps, every, particles, dt):
    """The particle snapshots among one chunk's records: those at a multiple of `every` steps,
    each with only the particles in the chute. `snapshot` holds (records, M, ...) arrays (host),
    `steps` the records' steps, `particles` every particle's. Returns a list of frames: time (s),
    step, and per particle in the chute its index `id`, position (m), velocity (m/s), spin (rad/s),
    species and radius (m), in the order of `id`."""
    frames = []
    for r in np.flatnonzero(np.asarray(steps) % every == 0):
        flowing = np.flatnonzero(snapshot["status"][r] == FLOWING)
        ids = np.asarray(snapshot["id"][r])[flowing]
        frames.append(
            {
                "time": int(steps[r]) * dt,
                "step": int(steps[r]),
                "id": ids.astype(np.int32),
                **{k: np.asarray(snapshot[k][r])[flowing] for k in ("position", "velocity", "spin")},
                "species": np.asarray(particles.species)[ids],
                "radius": np.asarray(particles.radius)[ids],
            }
        )
    return frames


class _Progress:
    """A tqdm bar of the steps of every case (stderr), whose total shrinks when a case ends
    before its last step, and which says when it waits for a compilation."""

    def __init__(self, enabled, total, label):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=label, unit="step", file=sys.stderr, mininterval=1.0, dynamic_ncols=True)
        self.label = label

    def compiling(self, size):
        if self.bar is not None:
            self.bar.set_description(f"{self.label} (compiling the chunk of {size} particles)")
            self.bar.refresh()

    def advance(self, steps, postfix):
        if self.bar is not None:
            self.bar.set_description(self.label)
            self.bar.update(steps)
            self.bar.set_postfix_str(postfix)

    def shrink(self, steps):
        if self.bar is not None and steps > 0:
            self.bar.total -= steps
            self.bar.refresh()

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _tangent_boundary(state, d_state, dt):
    """Per slot: time, mean v_z in the chute, its tangent and the largest |d position| (host)."""
    status, velocity, d_velocity, d_position, step = (
        np.asarray(x)
        for x in jax.device_get(
            (state.status, state.velocity[..., 2], d_state.velocity[..., 2], d_state.position, state.step)
        )
    )
    flowing = status == FLOWING
    n = np.maximum(flowing.sum(axis=1), 1)
    return {
        "time": step * dt,
        "velocity_z": np.where(flowing, velocity, 0.0).sum(axis=1) / n,
        "d_velocity_z": np.where(flowing, d_velocity, 0.0).sum(axis=1) / n,
        "tangent_max": np.where(flowing, np.linalg.norm(d_position, axis=-1), 0.0).max(axis=1),
    }


def run(
    model: Model,
    cases,
    *,
    n_slots=1,
    devices=None,
    transform="plain",
    tangent_damping=UNIFORM,
    observe=sample,
    capacities: Capacities | None = None,
    programs: Programs = PROGRAMS,
    last_step=None,
    progress=False,
    label="jaxchute",
    checkpoint=None,
    resume=None,
    remember=False,
    compile_ahead=False,
):
    """Run `cases` (a list of Case) through a batch of `n_slots` slots (a multiple of the number
    of `devices`, default one device) to their ends: every particle gone, `last_step` (default
    run.t_end) or a fault. `transform`: "plain" or "tangent" (forward mode in the angle, its
    tangents damped by each case's `keep` as `tangent_damping` says, chunk.TangentDamping);
    `observe`: the observation recorded every run.record_every steps (chunk.sample, or
    chunk.trajectory). `checkpoint` (checkpoint.Checkpointer): where the loop's state is written
    at chunk boundaries when it is due, and on an interrupt; `resume`: such a state (from
    `checkpoint.load`) to go on from, as if the run had not stopped. `remember`: start from the
    lists' room the last run of these cases kept beside the compilation cache (room.py; where
    `capacities` is not given), and keep this run's. `compile_ahead`: compile the programs of
    the larger subset sizes in the background while the first chunks run (chunk.Programs).
    Returns (one CaseRun per case in order, the
    grown Capacities)."""
    if not cases:
        return [], capacities
    devices = list(devices or [jax.devices()[0]])
    n_slots = max(n_slots, 1)
    if n_slots % len(devices):
        raise ValueError(f"{n_slots} slots do not divide over {len(devices)} devices")
    folder = runtime.cache_folder() if remember else None
    angles = [float(np.ravel(c.inputs.angle_deg)[0]) for c in cases]
    capacities = capacities or room.recall(folder, model.case, angles) or Capacities.initial(model)
    last = last_step_of(model) if last_step is None else int(last_step)
    tangent = transform == "tangent"
    mesh, place = _mesh(devices), _placer(_mesh(devices), devices[0])
    chunk_steps_max = model.records_per_chunk * model.record_every

    def start(c):
        """(inputs, particles, state, nbrs, keep) of case c at t = 0, on the host."""
        particles, state, nbrs = initial_state(model, cases[c].inflow, capacities)
        keep = np.asarray(cases[c].keep, model.dtype)
        return jax.device_get((cases[c].inputs, particles, state, nbrs, keep))

    n = len(cases)
    if resume is None:
        queue = list(range(len(cases)))
        slot_case = [None] * n_slots
        for s in spread(n_slots, len(devices)):
            slot_case[s] = queue.pop(0) if queue else None
        batch = _stack([start(c if c is not None else len(cases) - 1) for c in slot_case])
        records, snapshots, chunks = [[] for _ in range(n)], [[] for _ in range(n)], [[] for _ in range(n)]
        boundary = [{} for _ in range(n)]
        finals = [None] * n
        counts = [{"n_overflows": 0, "n_reach_reruns": 0} for _ in range(n)]
        elapsed = {c: 0.0 for c in slot_case if c is not None}
        d_host = None
    else:
        if len(resume["slot_case"]) != n_slots or len(resume["finals"]) != n:
            raise ValueError(
                f"the checkpoint holds {len(resume['finals'])} cases in {len(resume['slot_case'])} slots, "
                f"not {n} in {n_slots}"
            )
        queue, slot_case = list(resume["queue"]), list(resume["slot_case"])
        saved_inputs, saved_particles, saved_state, saved_nbrs, saved_keep = resume["batch"]
        batch = (saved_inputs, saved_particles, saved_state, _restored(model, saved_nbrs), saved_keep)
        records, snapshots, chunks = resume["records"], resume["snapshots"], resume["chunks"]
        boundary, counts, elapsed = resume["boundary"], resume["counts"], resume["elapsed"]
        finals = [None if f is None else (f[0], _restored(model, f[1]), *f[2:]) for f in resume["finals"]]
        capacities, d_host = resume["capacities"], resume["d_state"]
    inputs, particles, state, nbrs, keep = place(batch)
    host_particles = batch[1]
    d_state = (zero_tangent(state) if d_host is None else place(d_host)) if tangent else None
    now = time.perf_counter()
    started = {c: now - t for c, t in elapsed.items()}
    done_steps = sum(int(f[0].step) for f in finals if f is not None)
    bar = _Progress(progress, n * last, label)
    bar.advance(done_steps + int(np.sum(np.asarray(batch[2].step)[[c is not None for c in slot_case]])), "")
    everyone = False  # after a chunk that `reached` out of play: rerun it with every waiting particle
    good_steps = None  # after a fault: the next chunk's steps, up to the last record before it

    def loop_state():
        """What `resume` needs to go on from this chunk boundary (host arrays)."""
        host = jax.device_get((inputs, particles, state, nbrs, keep))
        t = time.perf_counter()
        return {
            "queue": list(queue),
            "slot_case": list(slot_case),
            "batch": (*host[:3], _portable(host[3]), host[4]),
            "records": records,
            "snapshots": snapshots,
            "chunks": chunks,
            "boundary": boundary,
            "finals": [None if f is None else (f[0], _portable(f[1]), *f[2:]) for f in finals],
            "counts": counts,
            "elapsed": {c: t - t0 for c, t0 in started.items() if finals[c] is None},
            "capacities": capacities,
            "d_state": jax.device_get(d_state) if tangent else None,
        }

    at_boundary = True  # the loop's variables are those of an accepted chunk boundary

    def finish(s, final, final_nbrs, d_final, fault=None):
        c = slot_case[s]
        finals[c] = (final, final_nbrs, d_final, fault, time.perf_counter() - started[c])
        bar.shrink(last - int(final.step))
        slot_case[s] = None

    def refill(slots):
        """Put the next cases waiting into the free `slots` (a host round trip)."""
        nonlocal inputs, particles, state, nbrs, keep, d_state, host_particles
        free = list(slots)[: len(queue)]  # more slots may have ended than cases wait
        if not free:
            return
        host = jax.device_get((inputs, particles, state, nbrs, keep))
        d_host = jax.device_get(d_state) if tangent else None
        for s in free:
            slot_case[s] = queue.pop(0)
            started[slot_case[s]] = time.perf_counter()
            host = _put(host, s, start(slot_case[s]))
            if tangent:
                d_host = jax.tree_util.tree_map(
                    lambda b: b if b.dtype == jax.dtypes.float0 else _put(b, s, np.zeros(b.shape[1:], b.dtype)), d_host
                )
        inputs, particles, state, nbrs, keep = place(host)
        d_state = place(d_host) if tangent else None
        host_particles = host[1]

    try:
        while any(c is not None for c in slot_case):
            if checkpoint is not None and checkpoint.due():
                checkpoint.save(loop_state())
            active = np.array([c is not None for c in slot_case])
            t_chunk = time.perf_counter()
            at = np.asarray(jax.device_get(state.step))
            steps = int(min(chunk_steps_max, np.min(last - at[active]), good_steps or chunk_steps_max))
            status, z, velocity_z = jax.device_get((state.status, state.position[..., 2], state.velocity[..., 2]))
            radius = host_particles.radius  # fixed per case: no copy from the device
            subset = in_play.subsets(status, z, velocity_z, radius, steps * model.dt, model.face_z, everyone, active)
            size = subset.index.shape[1]

            def shape(m):
                """What the program of a subset of m particles is compiled for (Programs.key)."""
                return (
                    m,
                    capacities.contact_room(m),
                    capacities.list_sizes(m),
                    mesh,
                    observe,
                    transform,
                    tangent_damping,
                    (capacities.facets, capacities.facet_pair_room(m)),
                )

            key, program = programs.chunk(model, *shape(size))
            if not programs.ran(model, key):
                bar.compiling(size)
            extra = (keep, d_state) if tangent else ()
            args = (jnp.asarray(steps, jnp.int32), inputs, state, nbrs, particles, place(subset), *extra)
            out = programs.call(model, key, program, args)  # compiled or loaded on a first call
            if compile_ahead:  # the larger sizes' programs, while this one runs (not while it compiles)
                for larger in (m for m in in_play.sizes(model.n) if m > size):
                    programs.compile_ahead(
                        model, programs.key(*shape(larger)), (*args[:5], _subset_like(args[5], larger), *extra)
                    )
            state_new, nbrs_new, part_nbrs, reached, samples = out[:5]
            d_new = out[5] if tangent else None
            live = [c for c in slot_case if c is not None]
            if np.any(np.asarray(neighbors.overflowed(part_nbrs))[active]):
                for c in live:
                    counts[c]["n_overflows"] += 1
                capacities = capacities.grown_lists(part_nbrs)
                fitted = fit(capacities, state, nbrs, *([d_state] if tangent else []))
                state, nbrs = place(fitted[0]), place(fitted[1])
                d_state = place(fitted[2]) if tangent else None
                continue
            facet_peak = int(np.max(np.asarray(jax.device_get(state_new.facet_peak))[active], initial=0))
            if facet_peak > capacities.facets:  # a particle had more candidate facets than its room
                for c in live:
                    counts[c]["n_overflows"] += 1
                capacities = capacities.grown_facets(facet_peak)
                n_facets = model.mesh.mesh.n if model.mesh is not None else 0
                fitted = fit(capacities, state, nbrs, *([d_state] if tangent else []), n_facets=n_facets)
                state, nbrs = place(fitted[0]), place(fitted[1])
                d_state = place(fitted[2]) if tangent else None
                continue
            pair_peak = int(np.max(np.asarray(jax.device_get(state_new.facet_pair_peak))[active], initial=0))
            if pair_peak > capacities.facet_pair_room(size):  # more candidate pairs of a mesh than their room
                for c in live:
                    counts[c]["n_overflows"] += 1
                capacities = capacities.grown_facet_pairs(size, pair_peak)
                continue
            peak = np.asarray(jax.device_get(state_new.contact_peak))[active]  # the contacts the chunk needed
            if np.any(peak > capacities.contact_room(size)):
                for c in live:
                    counts[c]["n_overflows"] += 1
                capacities = capacities.grown_contacts(size)
                continue
            if np.any(np.asarray(jax.device_get(reached))[active]):
                for c in live:
                    counts[c]["n_reach_reruns"] += 1
                everyone = True
                continue
            everyone = False
            fault_step = np.asarray(jax.device_get(state_new.fault_step))
            faulty = list(np.flatnonzero(active & (fault_step >= 0)))
            # a fault: first rerun the chunk up to the last record before it (every case keeps its
            # records up to there), then end the faulty cases at that boundary
            good = [(int(fault_step[s]) - 1 - int(at[s])) // model.record_every * model.record_every for s in faulty]
            if faulty and min(good) > 0:
                good_steps = min(good)
                continue
            good_steps = None
            if faulty:  # those cases end at this boundary (their last good record); rerun for the others
                host_new, host_old, host_nbrs = jax.device_get((state_new, state, nbrs))
                d_host = jax.device_get(d_state) if tangent else None
                for s in faulty:
                    kept = _take(host_old, int(s))
                    finish(
                        int(s),
                        kept,
                        _take(host_nbrs, int(s)),
                        _take(d_host, int(s)) if tangent else None,
                        fault_message(_take(host_new, int(s)), kept, model.dt, model.max_speed),
                    )
                refill(faulty)
                continue
            # an accepted chunk's need
            capacities = capacities.seen_contacts(size, int(peak.max())).seen_pairs(
                size, int(np.asarray(jax.device_get(state_new.list_peak))[active].max())
            )
            samples = jax.device_get(samples)
            at_boundary = False
            record_steps = np.asarray(samples["step"])  # (records, slots)
            fresh = np.diff(np.concatenate([at[None], record_steps]), axis=0) > 0
            state, nbrs, d_state = state_new, nbrs_new, d_new
            host_status, rebuilds = (np.asarray(x) for x in jax.device_get((state.status, state.n_rebuilds)))
            if model.collecting:  # the experiment ends once its beads rest in the box
                host_position, host_velocity = (np.asarray(x) for x in jax.device_get((state.position, state.velocity)))
            snapshot = samples.pop("snapshot", None)
            edge = _tangent_boundary(state, d_state, model.dt) if tangent else None
            wall = time.perf_counter() - t_chunk
            ended = []
            for s in np.flatnonzero(active):
                c = slot_case[s]
                keep_rows = fresh[:, s]
                records[c].append({k: np.asarray(v)[keep_rows, s] for k, v in samples.items()})
                chunks[c].append({"step": int(record_steps[-1, s]), "wall_s": wall, "n_rebuilds": int(rebuilds[s])})
                if snapshot is not None:
                    snapshots[c] += snapshot_frames(
                        {k: np.asarray(v)[keep_rows, s] for k, v in snapshot.items()},
                        record_steps[keep_rows, s],
                        model.snapshot_every,
                        _take(host_particles, s),
                        model.dt,
                    )
                if tangent:
                    for k, v in edge.items():
                        boundary[c].setdefault(k, []).append(v[s])
                rest = model.collecting and collection.at_rest(
                    host_status[s], host_position[s], host_velocity[s], model.length, model.rest_speed
                )
                if not np.any(host_status[s] <= FLOWING) or rest or record_steps[-1, s] >= last:
                    ended.append(int(s))
            if ended:
                host, host_nbrs = jax.device_get((state, nbrs))
                d_host = jax.device_get(d_state) if tangent else None
                for s in ended:
                    finish(s, _take(host, s), _take(host_nbrs, s), _take(d_host, s) if tangent else None)
                refill(ended)
            at_boundary = True
            done = sum(f is not None for f in finals)
            bar.advance(
                steps * int(active.sum()),
                f"cases done {done}/{n}" if n > 1 else f"t={int(np.max(record_steps[-1])) * model.dt:.3f}s",
            )
    except KeyboardInterrupt:
        if checkpoint is not None and at_boundary:
            checkpoint.save(loop_state())  # nothing computed up to the last boundary is lost
        raise
    finally:
        bar.close()
        programs.cancel_ahead(model)

    room.remember(folder, model.case, angles, capacities)
    out = []
    for c in range(n):
        final, final_nbrs, d_final, fault, wall = finals[c]
        series = {k: np.concatenate([r[k] for r in records[c]]) for k in records[c][0]} if records[c] else {}
        out.append(
            CaseRun(
                state=final,
                particles=host_particles_of(model, cases[c]),
                series=series,
                snapshots=snapshots[c],
                fault=fault,
                chunks=chunks[c],
                wall_time_s=wall,
                nbrs=final_nbrs,
                inflow=cases[c].inflow,
                d_state=d_final,
                boundary={k: np.asarray(v) for k, v in boundary[c].items()},
                **counts[c],
            )
        )
    return out, capacities


def host_particles_of(model: Model, case: Case):
    """The Particles of a case, on the host."""
    return jax.device_get(make_particles(model, case.inflow))
