"""A grid of angles and seeds as ONE vmapped, jitted program.

    results = sweep(config, angles=[15, 30, 45, 60], seeds=[0, 1])   # angle-major order

The cases run through the driver (driver.py) in a batch of slots: the per-case Particles,
States and neighbour lists are stacked along a leading axis, one slot per case in progress,
each slot taking the next case waiting when its case ends (its chute empty, t_end reached, or
a fault), so short cases do not wait for long ones. With more than one device the slots are
sharded over a 1-D mesh, each device running its slots as a batch of its own. The number of
slots is `default_batch_size` (or `batch_size`); over several machines,
jaxchute/distributed.py gives each process its share of the cases. A case gives the same
numbers here as in a single run (driver.py says why).
"""

from __future__ import annotations

import math
import os

import jax
import numpy as np

from jaxchute import driver, filling, parameters
from jaxchute.engine import case_config, collect
from jaxchute.insertion import make_inflow
from jaxchute.model import build, case_inputs, column_depth_of, initial_state
from jaxchute.packing import packed_inflow
from jaxchute.room import Capacities

__all__ = ["sweep", "run_cases", "run_variants", "case_config", "pad_cases", "default_batch_size"]


def pad_cases(n_cases, n_devices):
    """Indices of the padded batch: 0..n_cases-1, then the last case repeated up to a multiple of n_devices."""
    padded = math.ceil(n_cases / n_devices) * n_devices
    return list(range(n_cases)) + [n_cases - 1] * (padded - n_cases)


def sweep(config, angles, seeds=None, progress=False, batch_size=None, **options):
    """Run every (angle, seed) of the grid; returns one `Results` per case, angle-major:
    [(a0, s0), (a0, s1), ..., (a1, s0), ...]. `seeds` defaults to insertion.seed. `options`:
    those of `run_cases` (remember, compile_ahead, ...)."""
    seeds = [config.insertion.seed] if seeds is None else [int(s) for s in seeds]
    return run_cases(config, [(float(a), s) for a in angles for s in seeds], progress, batch_size, **options)


def case_bytes(model):
    """An estimate of the memory (bytes) one case of a batch needs: its State, list and
    Particles, times 4 for the chunk's temporaries (the contact list, the new contact state,
    the rebuild's cell list and remap; measured: 2-3x the state on the paper case)."""
    inflow = packed_inflow(model.case) if model.case.fill.enabled else make_inflow(model.case, seed=0)
    particles, state, nbrs = initial_state(model, inflow, Capacities.initial(model))
    arrays = jax.tree_util.tree_leaves((particles, state, nbrs.idx, nbrs.reference_position))
    return 4 * sum(int(np.asarray(x).nbytes) for x in arrays)


def device_bytes(device):
    """Memory (bytes) of `device`: its allocator's limit where it reports one (GPU), else half
    of this machine's physical memory (CPU)."""
    stats = device.memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"])
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2


CPU_SLOT_PARTICLES = 2000  # particles that one CPU device holds side by side in a batch


def default_batch_size(model, devices):
    """The slots of a sweep's batch (a multiple of the device count). On CPU, as many cases per
    device as hold CPU_SLOT_PARTICLES particles together, at least one: a vmapped batch of the
    paper's 2000-particle cases on one CPU device is no faster than its cases one after another
    (261 s against 209 s for the 4 angles' first 0.5 s, experiments/tools/bench_sweep.py), while small
    cases are dominated by a step's fixed cost, which a batch shares. Elsewhere as many cases as
    fit the devices' memory (`case_bytes` per case)."""
    if getattr(devices[0], "platform", None) == "cpu":
        return max(1, CPU_SLOT_PARTICLES // model.n) * len(devices)
    per_device = max(1, device_bytes(devices[0]) // case_bytes(model))
    return per_device * len(devices)


def inflows_of(config, cases) -> dict:
    """{seed: its inflow} of the (angle, seed) `cases`: one inflow per distinct seed (with [fill],
    its packed fill)."""
    if config.fill.enabled:
        return {s: packed_inflow(case_config(config, 0.0, s)) for s in dict.fromkeys(s for _, s in cases)}
    return {s: make_inflow(case_config(config, 0.0, s), seed=s) for s in dict.fromkeys(s for _, s in cases)}


def n_slots_for(config, n_cases, batch_size=None, devices=None) -> int:
    """The slots of the batch of a sweep of `n_cases`: `batch_size` (default
    `default_batch_size`), rounded to a multiple of the device count, at most the cases padded
    to one."""
    devices = list(devices or jax.local_devices())
    if batch_size is None:
        batch_size = default_batch_size(build(config), devices)
    return len(pad_cases(min(max(batch_size, 1), n_cases), len(devices)))


def run_variants(
    config,
    variants,
    progress=False,
    batch_size=None,
    label="variants",
    column_depth=None,
    checkpoint=None,
    resume=None,
):
    """Run cases that differ from `config` in the keys a run takes per case (parameters.DESIGN:
    the angle, [material] and [wall]'s contact properties, the inflow's speed and mass rate,
    the meshes' rpm): `variants` is a list of (case config, seed), all ONE vmapped batch of one
    Model (built from `config` at the fastest of the cases' rpm, parameters.fastest, with room
    for the deepest waiting column among the cases' inflows), each case with
    its own CaseInputs (model.case_inputs of its config) and inflow. Returns one `Results` per
    case, in order, each of its own config. `column_depth` (m): room for at least so deep a
    column (parameters.deepest_column: the same Model, no new trace, over many calls).
    `checkpoint`, `resume`: as `driver.run` (the same variants, batch size and depth)."""
    variants = [(cfg, int(s)) for cfg, s in variants]
    if not variants:
        return []
    inflows = [make_inflow(case_config(cfg, cfg.chute.angle_deg, s), seed=s) for cfg, s in variants]
    depth = max([column_depth or 0.0] + [column_depth_of(cfg, inflow) for (cfg, _), inflow in zip(variants, inflows)])
    config = parameters.fastest(config, [cfg for cfg, _ in variants])
    model = build(config, column_depth=depth)
    devices = list(jax.local_devices())
    n_slots = n_slots_for(config, len(variants), batch_size, devices)
    cases = [
        driver.Case(case_inputs(model, cfg.chute.angle_deg, cfg), inflow, f"{label} case {k} seed {s}")
        for k, ((cfg, s), inflow) in enumerate(zip(variants, inflows))
    ]
    runs, capacities = driver.run(
        model,
        cases,
        n_slots=n_slots,
        devices=devices,
        progress=progress,
        label=f"{label}: {len(cases)} cases in {n_slots} slots",
        checkpoint=checkpoint,
        resume=resume,
    )
    return [collect(case_config(cfg, cfg.chute.angle_deg, s), run, capacities) for (cfg, s), run in zip(variants, runs)]


def run_cases(
    config,
    cases,
    progress=False,
    batch_size=None,
    devices=None,
    capacities=None,
    checkpoint=None,
    resume=None,
    remember=False,
    compile_ahead=False,
    settled=None,
):
    """Run the (angle, seed) `cases` through one vmapped batch of `batch_size` slots (default
    `default_batch_size`; rounded to a multiple of the device count, at most the cases padded
    to one), sharded over `devices` (default this process's devices, `jax.local_devices()`):
    each slot runs one case at a time and takes the next case waiting when its case ends.
    `checkpoint`, `resume`, `remember`, `compile_ahead`: as `driver.run` (checkpoint.py,
    room.py). With [fill] each case starts from its settled fill, `settled` (one
    filling.Settled per case; default filling.settled_states: read from fill.state, or settled
    in one batch first). Returns one `Results` per case, in order."""
    cases = [(float(a), int(s)) for a, s in cases]
    if not cases:
        return []
    model = build(config)
    devices = list(devices or jax.local_devices())
    n_slots = n_slots_for(config, len(cases), batch_size, devices)
    if config.fill.enabled and resume is None:
        if settled is None:
            settled, _ = filling.settled_states(config, cases, progress, n_slots=n_slots, devices=devices)
        batch = [
            driver.Case(case_inputs(model, a), st.inflow, f"{a:g} deg seed {s}", start=st.start)
            for (a, s), st in zip(cases, settled)
        ]
    else:
        inflows = inflows_of(config, cases)
        batch = [driver.Case(case_inputs(model, a), inflows[s], f"{a:g} deg seed {s}") for a, s in cases]
    runs, capacities = driver.run(
        model,
        batch,
        n_slots=n_slots,
        devices=devices,
        capacities=capacities,
        progress=progress,
        label=f"sweep of {len(cases)} cases in {n_slots} slots",
        checkpoint=checkpoint,
        resume=resume,
        remember=remember,
        compile_ahead=compile_ahead,
    )
    out = []
    for (a, s), run in zip(cases, runs):
        r = collect(case_config(config, a, s), run, capacities)
        r.extra_attrs.update({"sweep_n_cases": len(cases), "sweep_n_slots": n_slots, "sweep_n_devices": len(devices)})
        out.append(r)
    return out
