"""Where a step's time goes, on a flowing paper-size state.

    python -m experiments.tools.profile_step [--t-warm 0.5] [--precision float32] [--angle 30] [--top 25]
    python -m experiments.tools.profile_step --periodic FILE.h5 [--tile K] [--t-warm 0.02]   # a periodic bed
    python -m experiments.tools.profile_step ... [--reps 1000]   # steps per timing (fewer for large N)

Runs the paper case to t_warm (a flowing bed), then, each inside one jitted `lax.fori_loop` (so
that no dispatch from Python is counted): the step as a run takes it (rebuilding when it must),
the step with no rebuild and the step rebuilding every time (their difference: a rebuild of the
list with the contact-state remap), with the lists' room fitted to the warm-up run's need as a
later run's is (`Capacities.fitted`). Then an op-level profile of the step: a `jax.profiler`
trace of the loop, its XLA ops' time attributed to the jaxchute source line each comes from (the
compiled program's stack frames), printed per op and per line. Also prints how many pairs and
wall contacts touch, out of the list's entries and the contact lists' room.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import jaxchute
from jaxchute import driver, neighbors, periodic, periodic_bed
from jaxchute.chunk import sample
from jaxchute.config import config_from_dict, load_config, replace, tomllib
from jaxchute.insertion import make_inflow
from jaxchute.model import build, case_inputs, contact_fields
from jaxchute.results import load_group
from jaxchute.state import FLOWING, FROZEN
from jaxchute.step import step_parts, step_with_rebuild

OUR_FILES = ("step.py", "full_list.py", "contact.py", "walls.py", "mesh.py", "neighbors.py", "chunk.py")


def per_call_ms(body, carry, reps, repeat=3):
    """Best of `repeat` timings of `reps` calls of body inside one jitted fori_loop, per call."""
    f = jax.jit(lambda c: lax.fori_loop(0, reps, lambda i, c: body(c), c))
    jax.block_until_ready(f(carry))
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(carry))
        best = min(best, time.perf_counter() - t0)
    return best / reps * 1e3


def _frames(hlo_text):
    """stack_frame_id -> [(file, function, line), ...] innermost first, from a compiled module's text."""

    def section(name):
        return re.search(rf"\n{name}\n(.*?)\n\n", hlo_text, re.S).group(1).splitlines()

    files = {int(x.split()[0]): x.split(None, 1)[1].strip('"').split("/")[-1] for x in section("FileNames")}
    funcs = {int(x.split()[0]): x.split(None, 1)[1].strip('"') for x in section("FunctionNames")}
    locations, frames = {}, {}
    for x in section("FileLocations"):
        m = re.match(r"(\d+) \{file_name_id=(\d+) function_name_id=(\d+) line=(\d+)", x)
        locations[int(m[1])] = (files[int(m[2])], funcs[int(m[3])], int(m[4]))
    for x in section("StackFrames"):
        m = re.match(r"(\d+) \{file_location_id=(\d+)(?: parent_frame_id=(\d+))?", x)
        frames[int(m[1])] = (int(m[2]), int(m[3]) if m[3] else 0)

    def chain(frame):
        out = []
        while frame in frames:
            location, parent = frames[frame]
            out.append(locations[location])
            if parent == frame:
                break
            frame = parent
        return [x for x in out if x[0] in OUR_FILES]

    return chain


def op_profile(fn, carry, reps):
    """(total us, [(us, op, source)], {source line: us}) per call of fn, from a profiler trace."""
    loop = jax.jit(lambda c: lax.fori_loop(0, reps, lambda i, c: fn(c), c)).lower(carry).compile()
    text = loop.as_text()
    chain = _frames(text)
    frame_of = {m[1]: int(m[2]) for m in re.finditer(r"\n\s*(?:ROOT )?%?([\w.\-]+) = .*?stack_frame_id=(\d+)", text)}
    jax.block_until_ready(loop(carry))
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            jax.block_until_ready(loop(carry))
        with gzip.open(glob.glob(f"{trace_dir}/**/*.json.gz", recursive=True)[0]) as trace:
            events = json.load(trace)
    events = events["traceEvents"] if isinstance(events, dict) else events
    spent = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e["name"] in frame_of:
            spent[e["name"]] += e.get("dur", 0) / reps
    ops, lines = [], collections.Counter()
    for op, us in spent.most_common():
        where = chain(frame_of[op])
        ops.append((us, op, " < ".join(f"{f}:{n} {fn_}" for f, fn_, n in where[:2]) or "(jax internals)"))
        lines[f"{where[0][0]}:{where[0][2]} {where[0][1]}" if where else "(jax internals)"] += us
    return sum(spent.values()), ops, lines


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--t-warm", type=float, default=0.5)
    p.add_argument("--precision", default="float32")
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--periodic", metavar="FILE.h5", help="a periodic run's results: warm up from its final bed")
    p.add_argument("--tile", type=int, default=1, help="with --periodic: k x k copies of its box")
    p.add_argument("--reps", type=int, default=1000, help="steps per timing (a twentieth for the rebuild rows)")
    a = p.parse_args()
    jaxchute.configure()
    if a.periodic:
        saved = load_group(a.periodic, "periodic")
        cfg = config_from_dict(tomllib.loads(saved["config_toml"]))
        cfg = replace(cfg, run={"precision": a.precision, "t_end": a.t_warm})
        bed = periodic_bed.continued(saved["final"])
        if a.tile > 1:
            cfg, bed = periodic_bed.tiled(cfg, bed, a.tile, a.tile)
        angle = cfg.chute.angle_deg
    else:
        cfg = load_config(None, [f'run.precision="{a.precision}"', f"run.t_end={a.t_warm}"] + a.set)
        bed, angle = make_inflow(cfg), a.angle
    model = build(cfg)
    inputs = case_inputs(model, angle)
    t0 = time.perf_counter()
    (run,), capacities = driver.run(
        model, [driver.Case(inputs, bed)], capacities=None, observe=periodic.profiles if a.periodic else sample
    )
    profile(model, inputs, run, capacities, time.perf_counter() - t0, a.reps, a.top, a.precision)


def profile(model, inputs, run, capacities, wall, reps, top, precision):
    """Print the step's timings and its op-level profile on the final state of a warm-up `run`
    (driver.run's CaseRun of `model` with `inputs`, its `capacities`, `wall` s): `reps` steps
    per timing, the `top` ops and source lines."""
    state, particles = jax.tree_util.tree_map(jnp.asarray, (run.state, run.particles))
    n_steps, n = int(state.step), model.n
    later = capacities.fitted()  # the room of a later run of the case
    sizes, contact_room = later.list_sizes(n), later.contact_room(n)
    print(
        f"warm-up run: {n_steps} steps in {wall:.1f} s (incl. compile); rebuilds {int(state.n_rebuilds)} "
        f"({1000 * int(state.n_rebuilds) / n_steps:.1f} per 1000 steps); list sizes {sizes}, "
        f"contact lists {contact_room} (pairs), {later.wall_room(n)} (walls); "
        f"flowing {int(jnp.sum(state.status == FLOWING))} of {n}"
    )
    nbrs = neighbors.allocate(model.neighbor_fn, model.domain.grid, state.position, *sizes, particles.radius)
    state = state.set(pair=contact_fields(model.law, nbrs.idx.shape[1], model.dtype))  # open contacts: none kept
    parts = step_parts(
        model,
        particles,
        inputs,
        contact_room,
        facet_room=later.facet_pair_room(n),
        spill_room=later.facet_spill,
        wall_room=later.wall_room(n),
    )

    position = np.asarray(state.position, float)
    radius = np.asarray(particles.radius, float)
    kind = np.isin(np.asarray(state.status), (FLOWING, FROZEN))
    i, j = (np.asarray(x) for x in nbrs.idx)
    i, j = i[i < n], j[i < n]
    gap = np.asarray(neighbors.minimum_image(jnp.asarray(position[i] - position[j]), model.domain.grid))
    touching = (np.linalg.norm(gap, axis=-1) < radius[i] + radius[j]) & kind[i] & kind[j]
    flowing = np.asarray(state.status) == FLOWING
    facets = np.asarray(state.facets)
    if model.domain.mesh is not None:  # its candidate facets per particle, padded with the facet count
        near = np.sum(facets < model.domain.mesh.mesh.n, axis=1)[flowing]
        walls = (
            f"{model.domain.mesh.mesh.n} facets, candidates per flowing particle mean {near.mean():.2f}, "
            f"max {near.max()} (room {facets.shape[1]})"
        )
    else:
        on_pipe = flowing & (np.hypot(position[:, 0], position[:, 1]) > model.domain.rim_radius - radius)
        walls = f"particles on the half-pipe {int(on_pipe.sum())} (room {later.wall_room(n)})"
    print(f"touching pairs {int(touching.sum())}, {walls}; list entries {len(i)} in room for {nbrs.idx.shape[1]}")

    def with_rebuilds(answer):
        """The step with the lists' (and a mesh's facets') rebuild decision fixed to `answer`."""
        fixed = parts._replace(needs_rebuild=lambda s, nb: jnp.asarray(answer))
        if parts.needs_facets is not None:
            fixed = fixed._replace(needs_facets=lambda s: jnp.asarray(answer))
        return fixed

    def full_step(carry):
        s, nb, _ = step_with_rebuild(*carry, parts)
        return s, nb

    def step_no_rebuild(carry):
        s, nb, _ = step_with_rebuild(*carry, with_rebuilds(False))
        return s, nb

    def step_always_rebuild(carry):
        s, nb, _ = step_with_rebuild(*carry, with_rebuilds(True))
        return s, nb

    # A rebuild timed on its own in a loop is loop-invariant (the same positions every time) and
    # XLA hoists it out of the loop: its cost is the step that always rebuilds less the step that never does.
    never = per_call_ms(step_no_rebuild, (state, nbrs), reps)
    always = per_call_ms(step_always_rebuild, (state, nbrs), max(1, reps // 20))
    rows = [
        ("step, rebuilding when it must", per_call_ms(full_step, (state, nbrs), reps)),
        ("step with no rebuild", never),
        ("step rebuilding every time", always),
        ("  a rebuild (the difference)", always - never),
    ]
    print(f"N = {n}, {precision}")
    for name, ms in rows:
        print(f"{name:32s} {ms:8.3f} ms   {n / ms * 1e3:10.3g} particle-steps/s")

    total, ops, lines = op_profile(full_step, (state, nbrs), max(1, reps // 2))
    print(f"\nop-level profile of the step (jax.profiler trace; {total:.0f} us per step in XLA ops)")
    for us, op, where in ops[:top]:
        print(f"{us:8.1f} us  {op[:30]:30s} {where}")
    print("\nby source line (innermost jaxchute frame of each op)")
    for where, us in lines.most_common(top):
        print(f"{us:8.1f} us  {100 * us / total:5.1f} %  {where}")


if __name__ == "__main__":
    main()
