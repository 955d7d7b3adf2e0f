#!/usr/bin/env python3
"""The periodic chute in jaxchute and in LAMMPS (issue 17, part 2): speed against N and the same
physics.

    python -m experiments.tools.bench_lammps [--config configs/periodic.toml] [--settle 1.0]
        [--tiles 2,4,8] [--steps 2000] [--physics 0.2] [--procs 1,2] [--runs runs/bench_lammps]
        [--out experiments/results/bench_lammps.md]

1. A bed of the config's mixture settles and flows for `--settle` s in jaxchute (cached under
   RUNS/settle.h5): the flowing state both codes start from.
2. Speed: that bed tiled `k x k` times in the plane (k of --tiles: 4 k^2 as many spheres, the same
   depth), each code runs `--steps` steps from it: jaxchute twice (the first compiles; the second
   is timed), LAMMPS (`jaxchute export-lammps`'s deck) on each of --procs MPI processes, its own
   'Loop time'. Particle-steps per second count every sphere, the frozen base too (as LAMMPS's
   atom-steps do), and the ratios are jaxchute / LAMMPS in the same run of this script.
3. Physics: from the untiled bed, both codes run `--physics` s more; their depth profiles of the
   velocity along the flow and of the solid fraction, averaged over the window, are compared bin
   by bin against the noise (4 blocks of the window: the SE of the block means).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

import jaxchute

jaxchute.configure()

from experiments.common import ROOT, timed
from jaxchute import lammps, periodic, periodic_bed
from jaxchute.config import load_config, replace
from jaxchute.results import load_group

BLOCKS = 4


def settle(config, seconds, path: Path):
    """The bed after `seconds` of flow from the config's own bed (cached at `path`)."""
    if not path.is_file():
        cfg = replace(config, run={"t_end": seconds})
        t0 = time.perf_counter()
        results, _ = periodic.simulate(cfg, progress=True)
        periodic.write(path, results, command=f"bench_lammps settle {seconds} s")
        print(f"settled {seconds} s in {time.perf_counter() - t0:.1f} s", flush=True)
    return load_group(path, "periodic")


def run_jaxchute(config, bed, steps):
    """(wall s of the compiled run, of the first run, results): the first run compiles; the
    second, timed, starts from the room the first fitted, as a later run of the case does
    (`room.remember` and `recall`, which `jaxchute run` uses)."""
    cfg = replace(config, run={"t_end": steps * config.run.dt})
    t0 = time.perf_counter()
    _, capacities = periodic.simulate(cfg, start=bed)
    first = time.perf_counter() - t0
    later = capacities.fitted()
    periodic.simulate(cfg, start=bed, capacities=later)  # compiles the fitted room's programs
    t0 = time.perf_counter()
    results, _ = periodic.simulate(cfg, start=bed, capacities=later)
    return time.perf_counter() - t0, first, results


def run_lammps(config, bed, steps, procs, where: Path, dump_every=0):
    """(LAMMPS's loop seconds, its log) of `steps` steps on `procs` MPI processes."""
    lammps.write_deck(config, bed, where, steps, dump_every)
    seconds, log, _, _ = run_deck(where, steps, procs)
    return seconds, log


def run_deck(where: Path, steps, procs):
    """(LAMMPS's loop seconds, its log, the whole process's wall s and CPU s) of the deck
    `lammps.write_deck` wrote in `where`, of `steps` steps, on `procs` MPI processes."""
    cmd = [shutil.which("lmp"), "-in", "in.periodic", "-log", "log.lammps"]
    if procs > 1:
        cmd = ["mpirun", "--allow-run-as-root", "--oversubscribe", "-np", str(procs), *cmd]
    code, wall, cpu = timed(cmd, where, where / "stdout.txt", where / "stderr.txt")
    out = (where / "stdout.txt").read_text()
    if code:
        raise RuntimeError(f"LAMMPS failed in {where}: {out[-2000:]}{(where / 'stderr.txt').read_text()[-2000:]}")
    seconds, n_steps, _ = lammps.loop_time(out)
    if n_steps != steps:
        raise RuntimeError(f"LAMMPS ran {n_steps} steps, not {steps}")
    return seconds, out, wall, cpu


def profile_blocks(config, frames):
    """Per block of frames: (v_z per bin m/s, solid fraction per bin) of the dumped flow, binned as
    periodic.profiles bins it (centres)."""
    p = config.periodic
    bins = periodic.n_bins(config)
    y0 = -p.base_diameter / 2
    cell = p.profile_bin * p.width * p.length
    out = []
    for block in np.array_split(np.arange(len(frames)), BLOCKS):
        mass, momentum, volume = np.zeros(bins), np.zeros(bins), np.zeros(bins)
        for k in block:
            f = frames[k]
            b = np.clip(np.floor((f["position"][:, 1] - y0) / p.profile_bin).astype(int), 0, bins - 1)
            v = np.pi / 6 * f["diameter"] ** 3
            np.add.at(mass, b, v)  # one density: volume-weighted = mass-weighted
            np.add.at(momentum, b, v * f["velocity"][:, 2])
            np.add.at(volume, b, v)
        out.append((np.where(mass > 0, momentum / np.maximum(mass, 1e-300), np.nan), volume / (cell * len(block))))
    return out


def jaxchute_blocks(config, results):
    """The same blocks of a jaxchute run's records."""
    s = results["series"] if isinstance(results, dict) else None
    prof = results.profiles if s is None else results["profiles"]
    cell = config.periodic.profile_bin * config.periodic.width * config.periodic.length
    out = []
    for block in np.array_split(np.arange(len(prof["time"])), BLOCKS):
        sf = np.asarray(prof["solid_fraction"])[block]
        vz = np.asarray(prof["velocity"])[block][..., 2]
        w = sf * cell
        vz_mean = np.where(w.sum(0) > 0, np.nansum(np.nan_to_num(vz) * w, 0) / np.maximum(w.sum(0), 1e-300), np.nan)
        out.append((vz_mean, sf.mean(0)))
    return out


def compare(blocks_a, blocks_b, depth, bed_bins):
    """Rows of the profiles' comparison: per bin of the bed, means and SEs over blocks."""
    rows = []
    for name, q in (("v_z (m/s)", 0), ("solid fraction", 1)):
        a = np.array([b[q] for b in blocks_a])
        b = np.array([b[q] for b in blocks_b])
        for k in bed_bins:
            ma, mb = np.nanmean(a[:, k]), np.nanmean(b[:, k])
            se = math.hypot(np.nanstd(a[:, k], ddof=1), np.nanstd(b[:, k], ddof=1)) / math.sqrt(BLOCKS)
            rows.append((name, depth[k], ma, mb, mb - ma, (mb - ma) / se if se > 0 else math.nan))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "periodic.toml"))
    ap.add_argument("--settle", type=float, default=1.0, help="s of flow before the benchmark")
    ap.add_argument("--tiles", default="2,4,8", help="k of the tilings: k x k copies of the settled box")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--physics", type=float, default=0.2, help="s of flow compared (0: none)")
    ap.add_argument("--procs", default="1,2", help="LAMMPS's MPI processes")
    ap.add_argument("--runs", default=str(ROOT / "runs" / "bench_lammps"))
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "bench_lammps.md"))
    args = ap.parse_args(argv)
    runs = Path(args.runs)
    runs.mkdir(parents=True, exist_ok=True)
    config = load_config(args.config)
    settled = settle(config, args.settle, runs / f"settle_{config.chute.angle_deg:g}_{args.settle:g}.h5")
    bed = periodic_bed.continued(settled["final"])
    procs = [int(p) for p in args.procs.split(",") if p]
    lines = [
        "# The periodic chute: jaxchute against LAMMPS",
        "",
        f"Written by `python -m experiments.tools.bench_lammps {' '.join(argv or sys.argv[1:])}` on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {os.cpu_count()} cores, load average "
        f"{os.getloadavg()[0]:.1f} at the start; LAMMPS `{shutil.which('lmp')}`.",
        "",
        f"The case: `{os.path.relpath(args.config, ROOT)}` ({config.periodic.n_particles} spheres of the mixture on "
        f"{periodic_bed.n_base(config)} base spheres, {config.chute.angle_deg:g} deg), after {args.settle:g} s of "
        "flow, tiled in the plane; both codes start from the same bed (zero spins, no contact history) and run "
        f"{args.steps} steps of {config.run.dt:g} s. Particle-steps per second count every sphere (the base too).",
        "",
        "| "
        + " | ".join(
            ["spheres", "flowing", "jaxchute first run (s)", "jaxchute compiled (s)", "jaxchute (M particle-steps/s)"]
            + [f"LAMMPS {p} proc (s) | LAMMPS {p} proc (M/s) | jaxchute / LAMMPS {p}" for p in procs]
        )
        + " |",
        "|" + "---|" * (5 + 3 * len(procs)),
    ]
    record = []
    for k in [int(t) for t in args.tiles.split(",") if t]:
        big, big_bed = periodic_bed.tiled(config, bed, k, k) if k > 1 else (config, bed)
        n = len(big_bed)
        wall, first, _ = run_jaxchute(big, big_bed, args.steps)
        rate = n * args.steps / wall / 1e6
        row = [str(n), str(big.periodic.n_particles), f"{first:.1f}", f"{wall:.1f}", f"{rate:.2f}"]
        entry = {"spheres": n, "jaxchute_s": wall, "jaxchute_first_s": first}
        for p in procs:
            seconds, _ = run_lammps(big, big_bed, args.steps, p, runs / f"lammps_{n}_{p}")
            lrate = n * args.steps / seconds / 1e6
            row += [f"{seconds:.1f}", f"{lrate:.2f}", f"{rate / lrate:.2f}"]
            entry[f"lammps_{p}_s"] = seconds
        record.append(entry)
        lines.append("| " + " | ".join(row) + " |")
        print(lines[-1], flush=True)
    (runs / "speed.json").write_text(json.dumps(record, indent=1))
    if args.physics > 0:
        steps = math.ceil(args.physics / config.run.dt)
        every = config.run.record_every
        cfg = replace(config, run={"t_end": args.physics})
        jax_results, _ = periodic.simulate(cfg, start=bed)
        seconds, _ = run_lammps(config, bed, steps, 1, runs / "physics", dump_every=every)
        frames = lammps.read_dump(runs / "physics" / "dump.periodic")[1:]  # the records after step 0
        depth = jax_results.profiles["depth"]
        steady_sf = np.mean(jax_results.profiles["solid_fraction"], axis=0)
        bed_bins = np.flatnonzero(steady_sf > 0.3)
        rows = compare(jaxchute_blocks(config, jax_results), profile_blocks(config, frames), depth, bed_bins)
        lines += [
            "",
            f"## The same physics: {args.physics:g} s more from the untiled bed",
            "",
            f"Depth profiles averaged over the window, in {BLOCKS} blocks; difference LAMMPS - jaxchute in units of "
            "the combined SE of the block means; the bins where jaxchute's mean solid fraction is above 0.3.",
            "",
            "| quantity | height above the base plane (mm) | jaxchute | LAMMPS | LAMMPS - jaxchute | in SE |",
            "|---|---|---|---|---|---|",
            *[f"| {q} | {1e3 * y:.1f} | {a:.4f} | {b:.4f} | {d:+.4f} | {z:+.1f} |" for q, y, a, b, d, z in rows],
        ]
        z = np.array([r[5] for r in rows])
        lines += [
            "",
            f"{np.sum(np.abs(z) <= 2)} of {len(z)} bins within 2 SE, {np.sum(np.abs(z) <= 3)} within 3 SE "
            f"(jaxchute run {jax_results.wall_time_s:.0f} s, LAMMPS {seconds:.0f} s on 1 process).",
        ]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
