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
- ends a case whose domain says it has ended (domain.ended: its chute is empty, or with the
  collection box its beads all rest in it), or that reached its last step, and puts the next case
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
from typing import NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec, SingleDeviceSharding

from jaxchute import domain, in_play, neighbors, room, runtime
from jaxchute._jaxmd import partition
from jaxchute.chunk import PROGRAMS, UNIFORM, Programs, sample, zero_tangent
from jaxchute.model import CaseInputs, Model, fit, initial_state, make_particles, resumed_state, start_room
from jaxchute.room import Capacities
from jaxchute.state import FLOWING


class SimulationFault(RuntimeError):
    """A NaN or a runaway particle: the message names step, time and particle."""


@dataclass
class Case:
    """One case to run: its inputs (model.case_inputs), its inflow (insertion.Inflow), a label
    for progress, for forward-mode runs the factor `keep` (exp(-damping dt)) by which its
    tangents are multiplied at every step, and `start`: None (t = 0 from the inflow) or the
    state a run ended with to go on from at t = 0 (model.resumed_state; filling.Settled.start)."""

    inputs: CaseInputs
    inflow: object
    label: str = ""
    keep: float = 1.0
    start: dict | None = None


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


class Slots:
    """Which case each slot of the batch holds (`slot_case`, None: none) and the cases waiting
    for a slot (`queue`, in order)."""

    def __init__(self, slot_case, queue):
        self.slot_case, self.queue = list(slot_case), list(queue)

    @classmethod
    def first(cls, n_cases: int, n_slots: int, n_devices: int) -> Slots:
        """The first cases in the slots, one slot of each device in turn (`spread`)."""
        queue, slot_case = list(range(n_cases)), [None] * n_slots
        for s in spread(n_slots, n_devices):
            slot_case[s] = queue.pop(0) if queue else None
        return cls(slot_case, queue)

    def busy(self) -> bool:
        return any(c is not None for c in self.slot_case)

    def active(self) -> np.ndarray:
        """(slots,) bool: the slots that hold a case."""
        return np.array([c is not None for c in self.slot_case])

    def live(self) -> list:
        """The cases in the slots."""
        return [c for c in self.slot_case if c is not None]

    def fill(self, free) -> list:
        """Put the next waiting cases into the `free` slots; returns the (slot, case) filled (more
        slots may have ended than cases wait)."""
        filled = []
        for s in list(free)[: len(self.queue)]:
            self.slot_case[s] = self.queue.pop(0)
            filled.append((s, self.slot_case[s]))
        return filled


@dataclass
class Ledger:
    """What a run keeps of each case (host values, by case): its records, snapshot frames,
    chunks (last step, wall s, rebuilds), forward-mode boundary values, overflow and reach-rerun
    counts, and once it has ended its final (state, list, tangent, fault, wall s); `started`:
    when each case still running started (time.perf_counter)."""

    records: list
    snapshots: list
    chunks: list
    boundary: list
    counts: list
    finals: list
    started: dict

    @classmethod
    def fresh(cls, n: int, running) -> Ledger:
        now = time.perf_counter()
        return cls(
            records=[[] for _ in range(n)],
            snapshots=[[] for _ in range(n)],
            chunks=[[] for _ in range(n)],
            boundary=[{} for _ in range(n)],
            counts=[{"n_overflows": 0, "n_reach_reruns": 0} for _ in range(n)],
            finals=[None] * n,
            started={c: now for c in running},
        )

    @classmethod
    def resumed(cls, model: Model, saved: dict) -> Ledger:
        """The ledger of a checkpoint's loop state (`saved`, as `checkpoint_state` wrote it)."""
        now = time.perf_counter()
        return cls(
            records=saved["records"],
            snapshots=saved["snapshots"],
            chunks=saved["chunks"],
            boundary=saved["boundary"],
            counts=saved["counts"],
            finals=[None if f is None else (f[0], _restored(model, f[1]), *f[2:]) for f in saved["finals"]],
            started={c: now - t for c, t in saved["elapsed"].items()},
        )

    def count(self, cases, what: str) -> None:
        for c in cases:
            self.counts[c][what] += 1

    def finish(self, c: int, final, final_nbrs, d_final, fault=None) -> None:
        self.finals[c] = (final, final_nbrs, d_final, fault, time.perf_counter() - self.started[c])

    def done(self) -> int:
        return sum(f is not None for f in self.finals)

    def steps_done(self) -> int:
        return sum(int(f[0].step) for f in self.finals if f is not None)

    def case_runs(self, model: Model, cases) -> list:
        """One CaseRun per case, in order (every case has ended)."""
        out = []
        for c, case in enumerate(cases):
            final, final_nbrs, d_final, fault, wall = self.finals[c]
            records = self.records[c]
            series = {k: np.concatenate([r[k] for r in records]) for k in records[0]} if records else {}
            out.append(
                CaseRun(
                    state=final,
                    particles=host_particles_of(model, case),
                    series=series,
                    snapshots=self.snapshots[c],
                    fault=fault,
                    chunks=self.chunks[c],
                    wall_time_s=wall,
                    nbrs=final_nbrs,
                    inflow=case.inflow,
                    d_state=d_final,
                    boundary={k: np.asarray(v) for k, v in self.boundary[c].items()},
                    **self.counts[c],
                )
            )
        return out


class Verdict(NamedTuple):
    """What to do with a chunk just run (`judge`). action: "grow" (the lists' room is
    `capacities`; the state and list refitted to it where `refit`), "everyone" (rerun with every
    waiting particle in play), "truncate" (rerun only `steps`, up to the last record before a
    fault), "end" (the cases in the `faulty` slots end at this boundary, the others rerun) or
    "accept" (`capacities`: with the chunk's needs seen). `count`: the counter it adds to
    every live case (Ledger.counts), if any."""

    action: str
    capacities: object
    refit: bool = False
    steps: int = 0
    faulty: tuple = ()
    count: str | None = None


def judge(capacities: Capacities, size: int, active, at, record_every: int, state_new, part_nbrs, reached) -> Verdict:
    """The verdict on a chunk of subsets of `size` particles from the steps `at` (slots,) of the
    `active` slots: its new state `state_new`, the lists of its subsets `part_nbrs` and whether
    a particle out of play came within `reached` (a batch each). Checked in this order: the
    lists' room (pairs and rows, candidate facets per particle, candidate facet pairs, particles
    in the facet table's wide cells, the pairs' and the walls' contacts),
    the reach, faults. Reads device values; changes nothing."""

    def most(x):
        return np.asarray(jax.device_get(x))[active]

    if np.any(np.asarray(neighbors.overflowed(part_nbrs))[active]):
        return Verdict("grow", capacities.grown_lists(part_nbrs), refit=True, count="n_overflows")
    facet_peak = int(np.max(most(state_new.facet_peak), initial=0))
    if facet_peak > capacities.facets:  # a particle had more candidate facets than its room
        return Verdict("grow", capacities.grown_facets(facet_peak), refit=True, count="n_overflows")
    pair_peak = int(np.max(most(state_new.facet_pair_peak), initial=0))
    if pair_peak > capacities.facet_pair_room(size):  # more candidate pairs of a mesh than their room
        return Verdict("grow", capacities.grown_facet_pairs(size, pair_peak), count="n_overflows")
    spill_peak = int(np.max(most(state_new.facet_spill_peak), initial=0))
    if spill_peak > capacities.facet_spill:  # more particles in the facet table's wide cells than their room
        return Verdict("grow", capacities.grown_facet_spill(spill_peak), count="n_overflows")
    peak = most(state_new.contact_peak)  # the contacts the chunk needed
    if np.any(peak > capacities.contact_room(size)):
        return Verdict("grow", capacities.grown_contacts(size), count="n_overflows")
    wall_peak = most(state_new.wall_peak)
    if np.any(wall_peak > capacities.wall_room(size)):
        return Verdict("grow", capacities.grown_walls(size), count="n_overflows")
    if np.any(most(reached)):
        return Verdict("everyone", capacities, count="n_reach_reruns")
    fault_step = np.asarray(jax.device_get(state_new.fault_step))
    faulty = tuple(int(s) for s in np.flatnonzero(active & (fault_step >= 0)))
    # a fault: first rerun the chunk up to the last record before it (every case keeps its
    # records up to there), then end the faulty cases at that boundary
    good = [(int(fault_step[s]) - 1 - int(at[s])) // record_every * record_every for s in faulty]
    if faulty and min(good) > 0:
        return Verdict("truncate", capacities, steps=min(good))
    if faulty:
        return Verdict("end", capacities, faulty=faulty)
    seen = capacities.seen_contacts(size, int(peak.max())).seen_walls(size, int(wall_peak.max()))
    return Verdict("accept", seen.seen_pairs(size, int(most(state_new.list_peak).max())))


def _keep_chunk(
    model, ledger, slots, at, samples, state, d_state, host_particles, last, t_chunk, until=None, compile_s=0.0
):
    """Keep an accepted chunk in the ledger, for each case in the slots: its new records (those
    past its steps `at`), snapshot frames, chunk entry and forward-mode boundary values.
    `samples`: the chunk's records (host); `state`, `d_state`: the batch after it; `compile_s`:
    the seconds of the chunk's wall spent on the first call of its program (`_call_chunk`).
    Returns (the slots whose cases have ended, by their domain, by `until` or at `last`; the last
    step recorded)."""
    record_steps = np.asarray(samples["step"])  # (records, slots)
    fresh = np.diff(np.concatenate([at[None], record_steps]), axis=0) > 0
    host_status, rebuilds = (np.asarray(x) for x in jax.device_get((state.status, state.n_rebuilds)))
    if model.domain.rest_speed is not None or until is not None:  # a case may end at rest
        host_position, host_velocity = (np.asarray(x) for x in jax.device_get((state.position, state.velocity)))
    else:
        host_position = host_velocity = np.zeros((len(slots.slot_case), 0))
    snapshot = samples.pop("snapshot", None)
    edge = _tangent_boundary(state, d_state, model.dt) if d_state is not None else None
    wall = time.perf_counter() - t_chunk
    ended = []
    for s in np.flatnonzero(slots.active()):
        c = slots.slot_case[s]
        keep_rows = fresh[:, s]
        ledger.records[c].append({k: np.asarray(v)[keep_rows, s] for k, v in samples.items()})
        ledger.chunks[c].append(
            {"step": int(record_steps[-1, s]), "wall_s": wall, "n_rebuilds": int(rebuilds[s]), "compile_s": compile_s}
        )
        if snapshot is not None:
            ledger.snapshots[c] += snapshot_frames(
                {k: np.asarray(v)[keep_rows, s] for k, v in snapshot.items()},
                record_steps[keep_rows, s],
                model.snapshot_every,
                _take(host_particles, s),
                model.dt,
            )
        if edge is not None:
            for k, v in edge.items():
                ledger.boundary[c].setdefault(k, []).append(v[s])
        if (
            domain.ended(model.domain, host_status[s], host_position[s], host_velocity[s])
            or (until is not None and until(host_status[s], host_velocity[s], _take(host_particles, s)))
            or record_steps[-1, s] >= last
        ):
            ended.append(int(s))
    return ended, int(np.max(record_steps[-1]))


def _key_args(capacities: Capacities, m: int, options) -> tuple:
    """What the program of a subset of m particles is compiled for (chunk.Programs.key), with
    `options` (device mesh, observe, transform, tangent damping)."""
    mesh, observe, transform, tangent_damping = options
    return (
        m,
        (capacities.contact_room(m), capacities.wall_room(m)),
        capacities.list_sizes(m),
        mesh,
        observe,
        transform,
        tangent_damping,
        (capacities.facets, capacities.facet_pair_room(m), capacities.facet_spill),
    )


def _call_chunk(programs: Programs, model: Model, capacities: Capacities, options, args, bar):
    """(the chunk's outputs for `args` (steps, inputs, state, nbrs, particles, subset, ...), s of
    a first call): its program compiled (or loaded) on a first call of its shape. A first call's
    seconds are its tracing, lowering and compiling or loading (or the wait for a program
    compiled ahead): the chunk itself runs asynchronously, after the call returns; 0.0 after."""
    size = args[5].index.shape[1]
    key, program = programs.chunk(model, *_key_args(capacities, size, options))
    first = not programs.ran(model, key)
    if first:
        bar.compiling(size)
    t = time.perf_counter()
    out = programs.call(model, key, program, args)
    return out, (time.perf_counter() - t if first else 0.0)


def _compile_ahead(programs: Programs, model: Model, capacities: Capacities, options, args):
    """Compile, in the background, the programs of the subset sizes larger than `args`'."""
    size = args[5].index.shape[1]
    for larger in (m for m in in_play.sizes(model.n) if m > size):
        key = programs.key(*_key_args(capacities, larger, options))
        programs.compile_ahead(model, key, (*args[:5], _subset_like(args[5], larger), *args[6:]))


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
    until=None,
):
    """Run `cases` (a list of Case) through a batch of `n_slots` slots (a multiple of the number
    of `devices`, default one device) to their ends: the domain's end (domain.ended),
    `until(status, velocity, particles)` (host arrays of one case) at a chunk boundary (a
    settle's rest: filling.at_rest), `last_step` (default run.t_end) or a fault. `transform`:
    "plain" or "tangent" (forward mode in the angle, its tangents damped by each case's `keep`
    as `tangent_damping` says, chunk.TangentDamping); `observe`: the observation recorded every run.record_every steps
    (chunk.sample, or chunk.trajectory). `checkpoint` (checkpoint.Checkpointer): where the
    loop's state is written at chunk boundaries when it is due, and on an interrupt; `resume`:
    such a state (from `checkpoint.load`) to go on from, as if the run had not stopped.
    `remember`: start from the lists' room the last run of these cases kept beside the
    compilation cache (room.py; where `capacities` is not given), and keep this run's.
    `compile_ahead`: compile the programs of the larger subset sizes in the background while
    the first chunks run (chunk.Programs). Returns (one CaseRun per case in order, the grown
    Capacities)."""
    if not cases:
        return [], capacities
    devices = list(devices or [jax.devices()[0]])
    n_slots = max(n_slots, 1)
    if n_slots % len(devices):
        raise ValueError(f"{n_slots} slots do not divide over {len(devices)} devices")
    folder = runtime.cache_folder() if remember else None
    angles = [float(np.ravel(c.inputs.angle_deg)[0]) for c in cases]
    capacities = capacities or room.recall(folder, model.case, angles) or Capacities.initial(model)
    for case in cases:
        if case.start is not None:  # room for its open contacts and candidate facets
            capacities = capacities.holding(*start_room(case.start))
    last = last_step_of(model) if last_step is None else int(last_step)
    tangent = transform == "tangent"
    mesh, place = _mesh(devices), _placer(_mesh(devices), devices[0])
    options = (mesh, observe, transform, tangent_damping)  # what a chunk's program is compiled for
    chunk_steps_max = model.records_per_chunk * model.record_every
    n_facets = model.domain.mesh.mesh.n if model.domain.mesh is not None else 0  # the padding facet

    def start(c):
        """(inputs, particles, state, nbrs, keep) of case c at t = 0, on the host."""
        case = cases[c]
        if case.start is None:
            particles, state, nbrs = initial_state(model, case.inflow, capacities, host=True)
        else:
            particles, state, nbrs = resumed_state(model, case.inflow, capacities, case.start, host=True)
        keep = np.asarray(case.keep, model.dtype)
        return jax.device_get((case.inputs, particles, state, nbrs, keep))

    n = len(cases)
    if resume is None:
        slots = Slots.first(n, n_slots, len(devices))
        ledger = Ledger.fresh(n, slots.live())
        batch = _stack([start(c if c is not None else n - 1) for c in slots.slot_case])
        d_host = None
    else:
        if len(resume["slot_case"]) != n_slots or len(resume["finals"]) != n:
            raise ValueError(
                f"the checkpoint holds {len(resume['finals'])} cases in {len(resume['slot_case'])} slots, "
                f"not {n} in {n_slots}"
            )
        slots, ledger = Slots(resume["slot_case"], resume["queue"]), Ledger.resumed(model, resume)
        saved_inputs, saved_particles, saved_state, saved_nbrs, saved_keep = resume["batch"]
        batch = (saved_inputs, saved_particles, saved_state, _restored(model, saved_nbrs), saved_keep)
        capacities, d_host = resume["capacities"], resume["d_state"]
    inputs, particles, state, nbrs, keep = place(batch)
    host_particles = batch[1]
    d_state = (zero_tangent(state) if d_host is None else place(d_host)) if tangent else None
    bar = _Progress(progress, n * last, label)
    bar.advance(ledger.steps_done() + int(np.sum(np.asarray(batch[2].step)[slots.active()])), "")
    everyone = False  # after a chunk that `reached` out of play: rerun it with every waiting particle
    good_steps = None  # after a fault: the next chunk's steps, up to the last record before it

    def checkpoint_state():
        """What `resume` needs to go on from this chunk boundary (host arrays)."""
        host = jax.device_get((inputs, particles, state, nbrs, keep))
        t = time.perf_counter()
        return {
            "queue": list(slots.queue),
            "slot_case": list(slots.slot_case),
            "batch": (*host[:3], _portable(host[3]), host[4]),
            "records": ledger.records,
            "snapshots": ledger.snapshots,
            "chunks": ledger.chunks,
            "boundary": ledger.boundary,
            "finals": [None if f is None else (f[0], _portable(f[1]), *f[2:]) for f in ledger.finals],
            "counts": ledger.counts,
            "elapsed": {c: t - t0 for c, t0 in ledger.started.items() if ledger.finals[c] is None},
            "capacities": capacities,
            "d_state": jax.device_get(d_state) if tangent else None,
        }

    at_boundary = True  # the loop's variables are those of an accepted chunk boundary

    def end(ended, host_state, host_nbrs, faults=None):
        """End the cases of the `ended` slots with their states in the host batch `host_state`
        (and `faults`: a fault's message by slot), and put the next waiting cases into their
        slots (a host round trip)."""
        nonlocal inputs, particles, state, nbrs, keep, d_state, host_particles
        d_host = jax.device_get(d_state) if tangent else None
        for s in ended:
            c = slots.slot_case[s]
            final = _take(host_state, s)
            ledger.finish(c, final, _take(host_nbrs, s), _take(d_host, s) if tangent else None, (faults or {}).get(s))
            bar.shrink(last - int(final.step))
            slots.slot_case[s] = None
        filled = slots.fill(ended)
        if not filled:
            return
        host = jax.device_get((inputs, particles, state, nbrs, keep))
        for s, c in filled:
            ledger.started[c] = time.perf_counter()
            host = _put(host, s, start(c))
            if tangent:
                d_host = jax.tree_util.tree_map(
                    lambda b: b if b.dtype == jax.dtypes.float0 else _put(b, s, np.zeros(b.shape[1:], b.dtype)), d_host
                )
        inputs, particles, state, nbrs, keep = place(host)
        d_state = place(d_host) if tangent else None
        host_particles = host[1]

    try:
        while slots.busy():
            if checkpoint is not None and checkpoint.due():
                checkpoint.save(checkpoint_state())
            active = slots.active()
            t_chunk = time.perf_counter()
            at = np.asarray(jax.device_get(state.step))
            steps = int(min(chunk_steps_max, np.min(last - at[active]), good_steps or chunk_steps_max))
            # whole arrays, sliced on the host: a slice on the device is a program to compile
            status, position, velocity = jax.device_get((state.status, state.position, state.velocity))
            z, velocity_z = position[..., 2], velocity[..., 2]
            radius = host_particles.radius  # fixed per case: no copy from the device
            subset = in_play.subsets(
                status, z, velocity_z, radius, steps * model.dt, model.domain.face_z, everyone, active
            )
            size = subset.index.shape[1]
            extra = (keep, d_state) if tangent else ()
            args = (np.asarray(steps, np.int32), inputs, state, nbrs, particles, place(subset), *extra)
            out, compile_s = _call_chunk(programs, model, capacities, options, args, bar)
            if compile_ahead:  # the larger sizes' programs, while this one runs (not while it compiles)
                _compile_ahead(programs, model, capacities, options, args)
            state_new, nbrs_new, part_nbrs, reached, samples = out[:5]
            verdict = judge(capacities, size, active, at, model.record_every, state_new, part_nbrs, reached)
            if verdict.count:
                ledger.count(slots.live(), verdict.count)
            capacities = verdict.capacities
            if verdict.action == "everyone":
                everyone = True
            elif verdict.action != "grow":  # a grown room reruns the chunk as it was
                everyone = False
                good_steps = verdict.steps if verdict.action == "truncate" else None
            if verdict.refit:
                fitted = fit(capacities, state, nbrs, *([d_state] if tangent else []), n_facets=n_facets)
                state, nbrs = place(fitted[0]), place(fitted[1])
                d_state = place(fitted[2]) if tangent else None
            if verdict.action == "end":  # those cases end at this boundary (their last good record)
                host_new, host_old, host_nbrs = jax.device_get((state_new, state, nbrs))
                faults = {
                    s: fault_message(_take(host_new, s), _take(host_old, s), model.dt, model.domain.max_speed)
                    for s in verdict.faulty
                }
                end(verdict.faulty, host_old, host_nbrs, faults)
            if verdict.action != "accept":
                continue
            at_boundary = False
            state, nbrs, d_state = state_new, nbrs_new, (out[5] if tangent else None)
            ended, reached_step = _keep_chunk(
                model,
                ledger,
                slots,
                at,
                jax.device_get(samples),
                state,
                d_state,
                host_particles,
                last,
                t_chunk,
                until,
                compile_s,
            )
            if ended:
                end(ended, *jax.device_get((state, nbrs)))
            at_boundary = True
            bar.advance(
                steps * int(active.sum()),
                f"cases done {ledger.done()}/{n}" if n > 1 else f"t={reached_step * model.dt:.3f}s",
            )
    except KeyboardInterrupt:
        if checkpoint is not None and at_boundary:
            checkpoint.save(checkpoint_state())  # nothing computed up to the last boundary is lost
        raise
    finally:
        bar.close()
        programs.cancel_ahead(model)

    room.remember(folder, model.case, angles, capacities)
    return ledger.case_runs(model, cases), capacities


def host_particles_of(model: Model, case: Case):
    """The Particles of a case, on the host."""
    return make_particles(model, case.inflow, host=True)
