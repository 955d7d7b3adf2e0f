#!/usr/bin/env python3
"""The step's pair layout on the dense periodic bed (issue 28): the half list with its
compaction of touching pairs and scatter-adds (step.pair_forces) against the full list in rows
(full_list.py: each particle sums its own row, its contacts' history in its row slots).

    python -m experiments.tools.bench_layout [--settled runs/bench_lammps/settle_24_1.h5]
        [--tiles 2,4] [--steps 500] [--check 600] [--lammps] [--out experiments/results/bench_layout.md]

Both layouts start from the same flowing bed (bench_lammps's settled one, tiled k x k: 4 k^2 as
many spheres as configs/periodic.toml), with no contact history, and each runs `--steps` steps
inside one jitted fori_loop (rebuilding when it must), once to compile and once timed: CPU time
(process_time) and wall time per step, particle-steps per second counting every sphere (the
base too, as LAMMPS does). Also the step with no rebuild, and a rebuild's cost (a step that
always rebuilds less one that never does). XLA's threads as the environment sets them
(XLA_FLAGS; the report states it).

`--check S` (float64, the untiled bed): S steps of both layouts from the same state, their
positions and velocities compared at steps 1, 10, 100 and S; the rows' antisymmetry (each
pair's two slots' forces and histories exactly opposite) and the pair forces' sum (momentum)
at the end.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import jaxchute

jaxchute.configure()

import jax
import jax.numpy as jnp
from jax import lax

from experiments.common import ROOT
from experiments.tools import full_list
from experiments.tools.profile_step import op_profile
from jaxchute import driver, lammps, neighbors, periodic, periodic_bed
from jaxchute.config import config_from_dict, replace, tomllib
from jaxchute.model import build, case_inputs, contact_fields
from jaxchute.results import load_group
from jaxchute.state import FLOWING
from jaxchute.step import advance, interact, step_parts, step_with_rebuild

ROW_MARGIN = 1.25  # the rows' room K over the most partners a particle has at the start


def set_skin(per_radius):
    """The periodic bed's lists with a skin of `per_radius` smallest radii (the code's own:
    domain.SKIN_PER_RADIUS = 1) instead: periodic_bed's cutoff and skin replaced for this process."""
    from jaxchute import sizes

    def reach(species):
        skin = per_radius * sizes.smallest(species) / 2
        return sizes.largest(species) + skin, skin

    periodic_bed.list_reach = reach
    periodic_bed.list_cutoff = lambda config: reach(config.species)[0]


def warm_case(settled, tile, precision, steps=20):
    """(model, inputs, particles, state, capacities) of the settled bed tiled `tile` x `tile`,
    after a short run (`steps`) that sizes the lists."""
    cfg = config_from_dict(tomllib.loads(settled["config_toml"]))
    bed = periodic_bed.continued(settled["final"])
    if tile > 1:
        cfg, bed = periodic_bed.tiled(cfg, bed, tile, tile)
    cfg = replace(cfg, run={"precision": precision, "t_end": steps * cfg.run.dt, "record_every": steps})
    model = build(cfg)
    inputs = case_inputs(model, cfg.chute.angle_deg)
    (run,), capacities = driver.run(model, [driver.Case(inputs, bed)], observe=periodic.profiles)
    state, particles = jax.tree_util.tree_map(jnp.asarray, (run.state, run.particles))
    return model, inputs, particles, state, capacities.fitted()


class Layouts:
    """Both layouts' one-step functions and start carries on one warm state."""

    def __init__(self, model, inputs, particles, state, capacities):
        n = model.n
        self.n, self.model, self.particles, self.inputs = n, model, particles, inputs
        sizes = capacities.list_sizes(n)
        self.room = capacities.contact_room(n)
        grid = model.domain.grid
        nbrs = neighbors.allocate(model.neighbor_fn, grid, state.position, *sizes, particles.radius)
        half_state = state.set(pair=contact_fields(model.law, nbrs.idx.shape[1], model.dtype))
        _, most = full_list.rows_from_pairs(nbrs.idx, n, 1)
        self.k = int(math.ceil(ROW_MARGIN * int(most)))
        rows, _ = full_list.rows_from_pairs(nbrs.idx, n, self.k)
        row_state = state.set(pair=contact_fields(model.law, n * self.k, model.dtype))
        row_state = row_state.set(pair={f: v.reshape(n, self.k, -1) for f, v in row_state.pair.items()})
        self.half_start = (half_state, nbrs)
        self.row_start = (row_state, nbrs, rows, jnp.stack([most, jnp.zeros_like(most)]))
        self.wall_room = capacities.wall_room(n)
        self.parts = step_parts(model, particles, inputs, self.room, wall_room=self.wall_room)
        self.pairs_listed = int(jnp.sum(nbrs.idx[0] < n))

    def half_step(self, rebuild=None):
        parts = self.parts if rebuild is None else self.parts._replace(needs_rebuild=lambda s, nb: jnp.asarray(rebuild))

        def step(carry):
            s, nb, _ = step_with_rebuild(*carry, parts)
            return s, nb

        return step

    def row_step(self, rebuild=None, width=None, watch=False):
        """The step on the rows (the law on every slot, or on `width` touching slots a row);
        with `watch`, the carry's last entry is the most partners a particle had at a rebuild
        and the most contacts it had in a step (an untimed run: the rows' room checked)."""
        model, particles, inputs, n, k = self.model, self.particles, self.inputs, self.n, self.k
        grid = model.domain.grid

        def step(carry):
            state, nbrs, rows, most = carry
            state = advance(state, particles, model)
            if rebuild is None:
                need = neighbors.needs_rebuild(state.position, nbrs.reference_position, state.status <= FLOWING, grid)
            else:
                need = jnp.asarray(rebuild)

            def rebuilt():
                new = model.neighbor_fn.update(state.position - grid.origin, nbrs, radius=particles.radius)
                new_rows, new_most = full_list.rows_from_pairs(new.idx, n, k)
                return new, new_rows, full_list.remap_rows(state.pair, rows, new_rows, n), most.at[0].max(new_most)

            nbrs, rows, pair, most = lax.cond(need, rebuilt, lambda: (nbrs, rows, state.pair, most))
            state = state.set(pair=pair, n_rebuilds=state.n_rebuilds + need.astype(jnp.int32))
            if watch:
                contacts = jnp.max(jnp.sum(full_list.touching_slots(state, particles, rows, model), axis=1))
                most = most.at[1].max(contacts)
            state = interact(
                state,
                particles,
                rows,
                inputs,
                inputs.gravity,
                model,
                self.room,
                pairs=partial(full_list.row_forces, width=width),
                wall_room=self.wall_room,
            )
            return state, nbrs, rows, most

        return step


def timed(step, carry, steps):
    """(CPU s per step, wall s per step, final carry) of `steps` steps in one jitted loop, the
    second of two calls (the first compiles)."""
    loop = jax.jit(lambda c: lax.fori_loop(0, steps, lambda i, c: step(c), c))
    jax.block_until_ready(loop(carry))
    cpu, wall = time.process_time(), time.perf_counter()
    out = jax.block_until_ready(loop(carry))
    return (time.process_time() - cpu) / steps, (time.perf_counter() - wall) / steps, out


def speed(layouts: Layouts, steps, widths):
    """Rows of the speed table: per layout, (name, CPU us/step, wall us/step, rebuilds, the
    no-rebuild step's CPU us, a rebuild's CPU ms)."""
    out = []
    variants = [("half list, compaction + scatter-add", layouts.half_step, layouts.half_start, None)]
    variants.append((f"rows, law on all K = {layouts.k} slots", layouts.row_step, layouts.row_start, None))
    for width in widths:
        variants.append(
            (
                f"rows, law on {width} touching slots a row",
                partial(layouts.row_step, width=width),
                layouts.row_start,
                width,
            )
        )
    for name, make, start, width in variants:
        cpu, wall, end = timed(make(), start, steps)
        never, _, _ = timed(make(rebuild=False), start, steps)
        always, _, _ = timed(make(rebuild=True), start, max(1, steps // 20))
        rebuilds = int(end[0].n_rebuilds - start[0].n_rebuilds)
        if len(end) == 4:  # the rows' room over the same steps, untimed
            watched = jax.jit(lambda c, make=make: lax.fori_loop(0, steps, lambda i, c: make(watch=True)(c), c))
            most_partners, most_contacts = (int(x) for x in watched(start)[3])
            room = f"; partners <= {most_partners} of K {layouts.k}, contacts <= {most_contacts}"
            if most_partners > layouts.k or (width and most_contacts > width):
                room += " OVERFLOW"
            name += room
        out.append((name, cpu * 1e6, wall * 1e6, rebuilds, never * 1e6, (always - never) * 1e3))
    return out


def row_partner_slot(rows, n):
    """(N, K) the slot of i in row rows[i, k] (K where rows[i, k] is padding)."""
    j = jnp.minimum(rows, n - 1)
    at = jnp.sum(rows[j] < jnp.arange(n)[:, None, None], axis=-1)  # rows ascending: i's place in row j
    return jnp.where(rows < n, at, rows.shape[1])


def check(settled, steps, widths):
    """Lines of the float64 comparison of the layouts (module docstring); the antisymmetry on
    the last rows' run."""
    model, inputs, particles, state, capacities = warm_case(settled, 1, "float64")
    layouts = Layouts(model, inputs, particles, state, capacities)
    n = layouts.n
    marks = sorted({1, 10, 100, steps})

    def record(step, start):
        def body(c, _):
            c = step(c)
            return c, (c[0].position, c[0].velocity)

        return jax.jit(lambda c: lax.scan(body, c, None, length=steps))(start)

    half_end, (x_half, v_half) = record(layouts.half_step(), layouts.half_start)
    grid = model.domain.grid
    diameter = float(jnp.min(particles.radius)) * 2
    speed_scale = float(jnp.sqrt(jnp.mean(jnp.sum(v_half[-1] ** 2, axis=-1))))
    lines = [
        f"float64, {n} spheres (the untiled bed), {steps} steps of each layout from the same state "
        f"(half list: {int(half_end[0].n_rebuilds - state.n_rebuilds)} rebuilds); rows K = {layouts.k}.",
        "",
        "| layout | step | max abs(x_rows - x_half) / d_small | max abs(v_rows - v_half) / v_rms |",
        "|---|---|---|---|",
    ]
    for width in (None, *widths):
        row_end, (x_row, v_row) = record(layouts.row_step(watch=True, width=width), layouts.row_start)
        name = f"rows, law on {'all slots' if width is None else f'{width} touching slots'}"
        for m in marks:
            dx = neighbors.minimum_image(x_row[m - 1] - x_half[m - 1], grid)
            dv = v_row[m - 1] - v_half[m - 1]
            lines.append(
                f"| {name} | {m} | {float(jnp.max(jnp.abs(dx))) / diameter:.2e} | "
                f"{float(jnp.max(jnp.abs(dv))) / speed_scale:.2e} |"
            )
        lines.append(
            f"| ({int(row_end[0].n_rebuilds - state.n_rebuilds)} rebuilds, partners <= {int(row_end[3][0])}, "
            f"contacts <= {int(row_end[3][1])}) | | | |"
        )
    # antisymmetry and momentum on the rows' last state: its history (carried through the run),
    # and each slot's force and new history from the law once more
    state_end, _, rows, _ = row_end
    slot_force, _, new_state, _ = full_list.slot_contacts(state_end, particles, rows, model, inputs.pair_material)
    other = row_partner_slot(rows, n)
    listed = rows < n
    both = listed & (other < layouts.k)
    j, k_other = jnp.minimum(rows, n - 1), jnp.minimum(other, layouts.k - 1)

    def worst_sum(x):
        return float(jnp.max(jnp.abs(jnp.where(both[..., None], x + x[j, k_other], 0.0))))

    history = state_end.pair["history"]
    total = jnp.sum(slot_force, axis=(0, 1))
    scale = jnp.sum(jnp.abs(slot_force))
    lines += [
        "",
        f"Rows' antisymmetry at the end ({int(jnp.sum(listed))} listed slots, "
        f"{int(jnp.sum(jnp.any(history != 0, -1)))} with a history; every listed slot's mirror found: "
        f"{bool(jnp.all(both == listed))}): max |xi_ij + xi_ji| of the carried history = {worst_sum(history):.1e} m, "
        f"max |F_ij + F_ji| = {worst_sum(slot_force):.1e} N and of the new history "
        f"{worst_sum(new_state['history']):.1e} m (bit for bit: 0 expected); momentum: "
        f"max |sum of all pair forces| / sum |F| = {float(jnp.max(jnp.abs(total)) / scale):.1e}.",
    ]
    return lines


def profile(settled, args, top=12):
    """Lines of each layout's op-level profile by source line (profile_step.op_profile)."""
    layouts = Layouts(*warm_case(settled, args.profile, args.precision))
    lines = []
    for name, make, start in (
        ("half list", layouts.half_step, layouts.half_start),
        ("rows", layouts.row_step, layouts.row_start),
    ):
        total, _, by_line = op_profile(make(False), start, max(1, args.steps // 4))
        lines += [f"{name}: {total:.0f} us a step in XLA ops", "", "| us | % | source line |", "|---|---|---|"]
        lines += [f"| {us:.0f} | {100 * us / total:.0f} | `{where}` |" for where, us in by_line.most_common(top)]
        lines.append("")
    return lines


def run_lammps(config, bed, steps, where: Path):
    """LAMMPS's loop seconds of `steps` steps on one process."""
    lammps.write_deck(config, bed, where, steps, 0)
    done = subprocess.run(
        [shutil.which("lmp"), "-in", "in.periodic", "-log", "log.lammps"], cwd=where, capture_output=True, text=True
    )
    if done.returncode:
        raise RuntimeError(f"LAMMPS failed in {where}: {done.stdout[-2000:]}{done.stderr[-2000:]}")
    return lammps.loop_time(done.stdout)[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--settled", default=str(ROOT / "runs" / "bench_lammps" / "settle_24_1.h5"))
    ap.add_argument("--tiles", default="2,4")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--precision", default="float32")
    ap.add_argument("--widths", default="10", help="rows' law on this many touching slots a row (variants)")
    ap.add_argument("--check", type=int, default=600, help="steps of the float64 comparison (0: none)")
    ap.add_argument("--lammps", action="store_true", help="LAMMPS on one process, the same beds and steps")
    ap.add_argument("--skin", type=float, help="the lists' skin in smallest radii (default the code's, 1)")
    ap.add_argument("--profile", type=int, default=0, help="the op-level profile of each layout's step at this tile")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "bench_layout.md"))
    args = ap.parse_args(argv)
    settled = load_group(args.settled, "periodic")
    if args.skin is not None:
        set_skin(args.skin)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "jaxchute", "experiments/tools"], cwd=ROOT, capture_output=True, text=True
    ).stdout
    lines = [
        "# The step's pair layout on the dense periodic bed",
        "",
        f"Written by `python -m experiments.tools.bench_layout {' '.join(argv or sys.argv[1:])}` on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} at {commit.strip()}"
        f"{' (+ uncommitted)' if dirty else ''}; "
        f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start; "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '(unset)')!r}; {args.precision}; {args.steps} steps a timing; "
        f"skin {1.0 if args.skin is None else args.skin:g} smallest radii.",
        "",
        "| spheres | layout | CPU us/step | wall us/step | M particle-steps/s (CPU) | M particle-steps/s (wall) | "
        "rebuilds | CPU us/step, no rebuild | a rebuild (CPU ms) | rows / half list (CPU) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k in [int(t) for t in args.tiles.split(",") if t]:
        layouts = Layouts(*warm_case(settled, k, args.precision))
        n = layouts.n
        rows = speed(layouts, args.steps, [int(w) for w in args.widths.split(",") if w])
        base_cpu = rows[0][1]
        for name, cpu, wall, rebuilds, never, rebuild_ms in rows:
            lines.append(
                f"| {n} | {name} | {cpu:.0f} | {wall:.0f} | {n / cpu:.2f} | {n / wall:.2f} | {rebuilds} | "
                f"{never:.0f} | {rebuild_ms:.1f} | {cpu / base_cpu:.2f} |"
            )
            print(lines[-1], flush=True)
        if args.lammps:
            cfg = config_from_dict(tomllib.loads(settled["config_toml"]))
            bed = periodic_bed.continued(settled["final"])
            big, big_bed = periodic_bed.tiled(cfg, bed, k, k) if k > 1 else (cfg, bed)
            seconds = run_lammps(big, big_bed, args.steps, ROOT / "runs" / "bench_layout" / f"lammps_{n}")
            us = seconds / args.steps * 1e6
            lines.append(f"| {n} | LAMMPS, 1 process (its loop time) | | {us:.0f} | | {n / us:.2f} | | | | |")
            print(lines[-1], flush=True)
        lines.append(f"|  | ({layouts.pairs_listed} pairs listed, contact room {layouts.room}) | | | | | | | | |")
    if args.profile:
        lines += [
            "",
            f"## Where each layout's step goes (no rebuild, tile {args.profile})",
            "",
            *profile(settled, args),
        ]
    if args.check:
        lines += [
            "",
            "## Correctness in float64",
            "",
            *check(settled, args.check, [int(w) for w in args.widths.split(",") if w]),
        ]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
