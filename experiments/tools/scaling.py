#!/usr/bin/env python3
"""Cost against N (issue 17, part 3): particle-steps per second, peak memory, compile time, list
rebuilds and capacity growths of the study's chute and of the periodic chute, 2k to 128k
particles (and ~10^6 for the periodic chute where memory allows).

    python -m experiments.tools.scaling [--chutes study,study-wider,periodic] [--sizes 2000,8000,32000,128000]
        [--million auto|yes|no] [--settle 0.5] [--particle-steps 1e7] [--runs runs/scaling]
        [--out experiments/results/scaling.md] [--figure experiments/results/scaling.png]
    python -m experiments.tools.scaling --table-only      # the table and figure again from RUNS/*.json

Each (chute, N) runs in a subprocess of its own under `nice -n 15` (`--one CHUTE N`), with the
compilation cache off, so that its peak resident memory (ru_maxrss) and compile time are its own.
In it, two runs: run A from the start state compiles the chunk and grows the lists; run B, of T
steps (T = particle-steps / N, at least 1000; 100 at 10^6), with A's grown capacities, is timed:
the wall time of the whole `driver.run`, as experiments/tools/bench_lammps.py times
`periodic.simulate` (and its CPU seconds). Where B's lists still grew (an overflow rerun: a
compilation and the chunk again), B runs again, up to TIMED_RETRIES times, and the last is the
timing; the growths are reported. Particle-steps count every particle (the periodic chute's
frozen base too, as LAMMPS's atom-steps).

- periodic: `configs/periodic.toml` (2000 flowing spheres on 286 base spheres, 24 deg) settled
  for `--settle` s (bench_lammps.settle, cached in RUNS) and tiled k x k in the plane
  (periodic_bed.tiled): k = 1, 2, 4, 8 give 2286, 9144, 36576, 146304 spheres, k = 21 1,008,126.
  Both runs start from the tiled bed (the same depth, the same flow), as bench_lammps's.
- The study's chute (`configs/paper.toml`, 30 deg). Its 1.3 m half-pipe of radius 25 mm holds
  only ~70k beads when full, and running the inflow until the chute holds most particles takes
  ~50k steps (0.5 s), hours at 128k on this CPU; so the runs start from particles in flight
  (`in_flight`): the N particles of the mixture on a lattice of 1.05 large diameters in the
  bottom of the half-pipe (the same count of the lowest sites in each cross-section), along z
  from just past the insertion face to 0.3 m before the exit, all released at t = 0 at 1 m/s
  down the chute. Run A (T steps, at least STUDY_WARM_STEPS) lets the lattice collapse into a
  sheared, bouncing stream; run B starts from A's final places and velocities (spins and contact
  histories zero, as a periodic bed's start) and is timed: every particle flows, none has left,
  so the subset of the particles in play is all of them. Two ways to scale it:
  - study ("longer"): the in-flight stretch of the chute x N / 2000 (1.3 m at 2000, 45 m at
    128k), the study's cross-section: the same stream, more of it, as the periodic chute's
    tiles: what grows faster than N here is the engine's;
  - study-wider: the radius and the insertion face x sqrt(N / 2000), the mass rate x N / 2000
    (the brief's suggestion: the stream's depth in chute radii and its fill time, 0.41 s, stay
    the study's): the stream is sqrt(N / 2000) times deeper in diameters, so it is denser (more
    list pairs and contacts per particle): a different flow at each N, whose cost per particle
    grows with its density as well as with the engine.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from experiments.common import ROOT

PERIODIC_CONFIG = ROOT / "configs" / "periodic.toml"
STUDY_N = 2000  # the study's particles, at which the chute is the study's
LATTICE = 1.05  # the in-flight lattice's spacing, in large diameters
FLIGHT_SPEED = 1.0  # m/s down the chute at release
EXIT_MARGIN = 0.3  # m between the lattice's end and the exit
TIMED_RETRIES = 2  # runs B again after one whose lists grew (each growth compiles the chunk anew)
STUDY_WARM_STEPS = 3000  # run A of the study's chute at least: the lattice collapses into a bed
MILLION_STEPS = 100
MILLION_TILES = 21


LABELS = {
    "study": "study's chute, longer",
    "study-wider": "study's chute, wider",
    "periodic": "periodic chute",
}


def study_config(n: int, wider: bool):
    """The study's case scaled to n particles. `wider`: radius and face x sqrt(n / 2000), mass rate
    x n / 2000; else longer: the in-flight stretch of the chute (`in_flight`) x n / 2000, the
    cross-section, face and mass rate the study's."""
    from jaxchute import sizes
    from jaxchute.config import load_config

    base = load_config(None)
    ins, chute = base.insertion, base.chute
    if not wider:
        a = LATTICE * sizes.largest(base.species)
        stretch = chute.length - EXIT_MARGIN - chute.insertion_z - a
        length = chute.insertion_z + a + stretch * n / STUDY_N + EXIT_MARGIN
        return load_config(None, [f"insertion.n_particles={n}", f"chute.length={length!r}"])
    s = math.sqrt(n / STUDY_N)
    return load_config(
        None,
        [
            f"insertion.n_particles={n}",
            f"chute.radius={chute.radius * s!r}",
            f"insertion.face_x=[{ins.face_x[0] * s!r}, {ins.face_x[1] * s!r}]",
            f"insertion.face_y=[{ins.face_y[0] * s!r}, {ins.face_y[1] * s!r}]",
            f"insertion.mass_rate={ins.mass_rate * n / STUDY_N!r}",
        ],
    )


def in_flight(config, rng):
    """Inflow: the config's n particles of the mixture in flight, on a jittered lattice of LATTICE
    large diameters in the bottom of the half-pipe (the lowest sites of each cross-section, the
    same count in each), from one spacing past the insertion face to EXIT_MARGIN before the exit,
    released at t = 0 at FLIGHT_SPEED along z."""
    from jaxchute import sizes
    from jaxchute.insertion import Inflow, draw_particles

    n, radius = config.insertion.n_particles, config.chute.radius
    a = LATTICE * sizes.largest(config.species)
    zs = np.arange(config.chute.insertion_z + a, config.chute.length - EXIT_MARGIN, a)
    k = np.arange(-math.floor(radius / a), math.floor(radius / a) + 1)
    x, y = (v.ravel() for v in np.meshgrid(a * k, -radius + a * np.arange(1, len(k) + 1), indexing="ij"))
    inside = (np.hypot(x, y) <= radius - a / 2) & (y < 0)
    x, y = x[inside], y[inside]
    order = np.lexsort((np.abs(x), y))  # lowest first, from the middle out
    per_slice = math.ceil(n / len(zs))
    if per_slice > len(order):
        raise ValueError(f"{n} particles do not fit the half-pipe of radius {radius} m on the lattice")
    section = np.column_stack([x[order[:per_slice]], y[order[:per_slice]]])
    sites = np.column_stack([np.tile(section, (len(zs), 1)), np.repeat(zs, per_slice)])
    sites = sites[np.sort(rng.choice(len(sites), n, replace=False))]
    position = sites + 0.02 * a * rng.uniform(-1, 1, sites.shape)
    species, diameter = draw_particles(config, rng, n)
    return Inflow(
        species=species,
        diameter=diameter,
        release_time=np.zeros(n),
        position=position,
        velocity=np.tile([0.0, 0.0, FLIGHT_SPEED], (n, 1)),
    )


def steps_for(n: int, particle_steps: float) -> int:
    """The steps of each run at n particles: `particle_steps` / n, at least 1000 (MILLION_STEPS from 10^6)."""
    if n >= 900_000:
        return MILLION_STEPS
    return max(1000, int(round(particle_steps / n, -2)))


def settled_path(config, seconds, runs: Path) -> Path:
    """Where the settled periodic bed is cached."""
    return runs / f"settle_{config.chute.angle_deg:g}_{seconds:g}.h5"


def cpu_seconds() -> float:
    """CPU seconds (user + system) this process has used so far, all its threads."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def rss_bytes() -> int:
    """This process's peak resident memory so far (bytes; ru_maxrss is in kB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def one(chute: str, n: int, settle_s: float, runs: Path, particle_steps: float) -> dict:
    """Run A and the timed run B of one chute at n particles (this process: a subprocess of main)."""
    import jax

    import jaxchute

    jaxchute.configure()
    compile_s = collections.Counter()
    phase = {"now": "setup"}
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, seconds, **_: compile_s.update({phase["now"]: seconds}) if "/compile/" in event else None
    )
    from experiments.tools.bench_lammps import settle
    from jaxchute import driver, neighbors, periodic, periodic_bed
    from jaxchute.chunk import sample
    from jaxchute.config import load_config
    from jaxchute.footprint import memory_estimate
    from jaxchute.insertion import Inflow
    from jaxchute.model import build, case_inputs
    from jaxchute.room import Capacities
    from jaxchute.state import EXITED, FLOWING, LOST, open_contacts

    t_setup = time.perf_counter()
    if chute == "periodic":
        base = load_config(str(PERIODIC_CONFIG))
        bed = periodic_bed.continued(settle(base, settle_s, settled_path(base, settle_s, runs))["final"])
        k = max(1, round(math.sqrt(n / base.periodic.n_particles)))  # n: the flowing spheres asked for
        config, start = periodic_bed.tiled(base, bed, k, k) if k > 1 else (base, bed)
        observe = periodic.profiles
    else:
        config = study_config(n, wider=chute == "study-wider")
        start = in_flight(config, np.random.default_rng(0))
        observe = sample
    model = build(config)
    n = model.n
    steps = steps_for(n, particle_steps)
    inputs = case_inputs(model, config.chute.angle_deg)
    setup_s = time.perf_counter() - t_setup
    rss_start = rss_bytes()

    def run(inflow, capacities, label, last_step):
        phase["now"] = label
        t0 = time.perf_counter()
        (out,), grown = driver.run(
            model, [driver.Case(inputs, inflow, label)], observe=observe, capacities=capacities, last_step=last_step
        )
        return out, grown, time.perf_counter() - t0

    initial = Capacities.initial(model)
    steps_a = steps if chute == "periodic" else max(steps, STUDY_WARM_STEPS)
    run_a, caps_a, wall_a = run(start, None, "A", steps_a)
    status_a = np.asarray(run_a.state.status)
    if chute == "periodic":
        start_b = start
    else:
        start_b = Inflow(
            species=start.species,
            diameter=start.diameter,
            release_time=np.zeros(n),
            position=np.asarray(run_a.state.position, float),
            velocity=np.where((status_a == FLOWING)[:, None], np.asarray(run_a.state.velocity, float), 0.0),
        )
    overflows_b, compile_b = [], []
    caps_b = caps_a
    for _ in range(1 + TIMED_RETRIES):  # B again where its lists grew: a timing with no compilation
        before = (cpu_seconds(), compile_s["B"])
        run_b, caps_b, wall_b = run(start_b, caps_b, "B", steps)
        cpu_b = cpu_seconds() - before[0]
        overflows_b.append(run_b.n_overflows)
        compile_b.append(compile_s["B"] - before[1])
        if not run_b.n_overflows:
            break
    status_b = np.asarray(run_b.state.status)
    idx = np.asarray(run_b.nbrs.idx)
    pairs_used = int(np.sum(idx[0] < n))
    contacts_open = int(np.sum(np.asarray(open_contacts(jax.tree_util.tree_map(np.asarray, run_b.state.pair)))))
    dims, _ = neighbors._cells(model.domain.grid)
    n_cells = int(np.prod(dims + 2))
    estimate = memory_estimate(config)
    return {
        "chute": chute,
        "n": n,
        "flowing": int(np.sum(status_b == FLOWING)),
        "left": int(np.sum((status_b == EXITED) | (status_b == LOST))),
        "steps": steps,
        "steps_a": steps_a,
        "setup_s": setup_s,
        "wall_a_s": wall_a,
        "wall_b_s": wall_b,
        "rate": n * steps / wall_b,
        "cpu_b_s": cpu_b,
        "compile_a_s": compile_s["A"],
        "compile_b_s": compile_b,
        "compile_setup_s": compile_s["setup"],
        "rebuilds_a": int(np.asarray(run_a.state.n_rebuilds)),
        "rebuilds_b": int(np.asarray(run_b.state.n_rebuilds)),
        "overflows_a": run_a.n_overflows,
        "overflows_b": overflows_b,
        "reach_reruns_b": run_b.n_reach_reruns,
        "pairs_room_initial": initial.list_sizes(n)[0],
        "pairs_room": caps_b.list_sizes(n)[0],
        "pairs_used": pairs_used,
        "contacts_room_initial": initial.contact_room(n),
        "contacts_room": caps_b.contact_room(n),
        "contacts_open": contacts_open,
        "row_room_initial": initial.row,
        "row_room": caps_b.row,
        "n_cells": n_cells,
        "rss_start": rss_start,
        "rss_peak": rss_bytes(),
        "estimate": float(sum(estimate.values())),
        "estimate_parts": estimate,
        "chunk_walls": [c["wall_s"] for c in run_b.chunks],
    }


def child(chute, n, args, runs: Path) -> dict:
    """`one` in a subprocess of its own under nice -n 15, the compilation cache off; its JSON."""
    out = runs / f"{chute}_{n}.json"
    env = dict(os.environ, JAXCHUTE_CACHE_DIR="", PYTHONPATH=str(ROOT))
    cmd = [
        "nice",
        "-n",
        "15",
        sys.executable,
        "-m",
        __spec__.name,
        "--one",
        chute,
        str(n),
        "--settle",
        str(args.settle),
    ]
    cmd += ["--runs", str(runs), "--particle-steps", str(args.particle_steps)]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"{chute} at {n} failed ({done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    row = json.loads(done.stdout.strip().splitlines()[-1])
    row["process_s"] = time.perf_counter() - t0
    row["load"] = os.getloadavg()[0]
    out.write_text(json.dumps(row, indent=1))
    print(
        f"{chute} {row['n']}: {row['rate'] / 1e6:.2f} M particle-steps/s, peak {row['rss_peak'] / 2**30:.2f} GiB, "
        f"compile {row['compile_a_s']:.0f} s, process {row['process_s']:.0f} s",
        flush=True,
    )
    return row


def million_fits(rows, tiles) -> tuple[int, bool, str]:
    """(spheres, whether they fit, why) of the periodic chute tiled `tiles` x `tiles`: the peak
    of the largest run measured, plus the growth of the peak per sphere between the two largest
    (the compiler's and the runtime's fixed memory left out), against this machine's available
    memory now; and memory_estimate's prediction beside it."""
    periodic_rows = sorted((r for r in rows if r["chute"] == "periodic"), key=lambda r: r["n"])
    small, big = periodic_rows[0], periodic_rows[-1]
    per_tile = small["n"]  # the untiled bed: 2286 spheres
    n = tiles**2 * per_tile
    below = periodic_rows[-2]
    slope = (big["rss_peak"] - below["rss_peak"]) / (big["n"] - below["n"])
    projected = big["rss_peak"] + slope * (n - big["n"])
    available = None
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            available = int(line.split()[1]) * 1024
    estimate = big["estimate"] * n / big["n"]
    fits = available is not None and projected < 0.6 * available
    why = (
        f"{n} spheres: {projected / 2**30:.1f} GiB projected (the {big['n']}-sphere run's peak plus "
        f"{slope / 1024:.1f} kB per sphere, the peak's growth from {below['n']} to {big['n']}), "
        f"memory_estimate {estimate / 2**30:.2f} GiB; {(available or 0) / 2**30:.1f} GiB available now "
        "(run if under 60 % of it)"
    )
    return n, fits, why


def figure(rows, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for chute, colour in (("study", "tab:blue"), ("study-wider", "tab:green"), ("periodic", "tab:orange")):
        r = sorted((x for x in rows if x["chute"] == chute), key=lambda x: x["n"])
        if not r:
            continue
        n = np.array([x["n"] for x in r])
        rate = np.array([x["rate"] for x in r]) / 1e6
        label = LABELS[chute]
        ax.plot(n, rate, "o-", color=colour, label=label)
        ax.fill_between(n, rate[0] / 1.5, rate[0] * 1.5, color=colour, alpha=0.08)
        per = np.array([(x["rss_peak"] - x["rss_start"]) / x["n"] for x in r]) / 1024
        bx.plot(n, per, "o-", color=colour, label=f"{label}: (peak RSS - start) / N")
        peak = np.array([x["rss_peak"] for x in r])
        if len(r) > 1:
            bx.plot(
                n[1:], np.diff(peak) / np.diff(n) / 1024, "^:", color=colour, label=f"{label}: marginal, d peak / d N"
            )
        bx.plot(
            n,
            np.array([x["estimate"] / x["n"] for x in r]) / 1024,
            "s--",
            color=colour,
            alpha=0.6,
            label=f"{label}: memory_estimate",
        )
    ax.set(
        xscale="log",
        xlabel="particles N",
        ylabel="M particle-steps / s",
        title="compiled speed (shaded: within 1.5x of the smallest N)",
    )
    ax.set_ylim(bottom=0)
    bx.set(
        xscale="log",
        yscale="log",
        xlabel="particles N",
        ylabel="kB per particle",
        title="memory per particle (peak resident, one process per N)",
    )
    for a in (ax, bx):
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


TABLE_START, TABLE_END = "<!-- scaling.py: table -->", "<!-- /scaling.py: table -->"


def write_between_markers(path: Path, lines):
    """Write `lines` into `path` between TABLE_START and TABLE_END, keeping what the file holds
    around them (the discussion written by hand); a new file is the table alone."""
    block = "\n".join([TABLE_START, *lines, TABLE_END])
    text = path.read_text() if path.is_file() else ""
    if TABLE_START in text and TABLE_END in text:
        head, rest = text.split(TABLE_START, 1)
        text = head + block + rest.split(TABLE_END, 1)[1]
    else:
        text = block + "\n"
    path.write_text(text)


def table(rows, note: str) -> list[str]:
    lines = [
        "| chute | N | steps | wall s (run B) | M particle-steps/s | / smallest N | M particle-steps per CPU s | "
        "peak RSS GiB | kB/particle "
        "(peak - start) | kB/particle (marginal) | memory_estimate kB/particle | compile s (run A) | "
        "rebuilds per 1000 steps (B) | overflow reruns A / B | pairs room / used per particle | "
        "contacts room / open per particle | row room (initial -> grown) | cells | load average at the end |",
        "|" + "---|" * 19,
    ]
    for chute in LABELS:
        r = sorted((x for x in rows if x["chute"] == chute), key=lambda x: x["n"])
        for k, x in enumerate(r):
            marginal = f"{(x['rss_peak'] - r[k - 1]['rss_peak']) / (x['n'] - r[k - 1]['n']) / 1024:.2f}" if k else "-"
            cpu_rate = f"{x['n'] * x['steps'] / x['cpu_b_s'] / 1e6:.2f}" if x.get("cpu_b_s") else "-"
            lines.append(
                f"| {chute} | {x['n']} | {x['steps']} | {x['wall_b_s']:.1f} | {x['rate'] / 1e6:.2f} | "
                f"{x['rate'] / r[0]['rate']:.2f} | {cpu_rate} | {x['rss_peak'] / 2**30:.2f} | "
                f"{(x['rss_peak'] - x['rss_start']) / x['n'] / 1024:.2f} | {marginal} | "
                f"{x['estimate'] / x['n'] / 1024:.2f} | "
                f"{x['compile_a_s']:.1f} | {1000 * x['rebuilds_b'] / x['steps']:.1f} | "
                f"{x['overflows_a']} / {'+'.join(map(str, np.atleast_1d(x['overflows_b'])))} | "
                f"{x['pairs_room'] / x['n']:.1f} / "
                f"{x['pairs_used'] / x['n']:.1f} | {x['contacts_room'] / x['n']:.2f} / "
                f"{x['contacts_open'] / x['n']:.2f} | {x['row_room_initial']} -> {x['row_room']} | {x['n_cells']} | "
                f"{x.get('load', math.nan):.1f} |"
            )
    return lines + ["", note] if note else lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--chutes", default="study,study-wider,periodic")
    ap.add_argument(
        "--sizes",
        default="2000,8000,32000,128000",
        help="N of the study's chute; the periodic chute's nearest tilings (2286 k^2 spheres)",
    )
    ap.add_argument("--million", default="auto", choices=("auto", "yes", "no"))
    ap.add_argument("--settle", type=float, default=0.5, help="s of flow of the periodic bed before tiling")
    ap.add_argument("--particle-steps", type=float, default=1e7, help="per run: steps = this / N (>= 1000)")
    ap.add_argument("--runs", default=str(ROOT / "runs" / "scaling"))
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "scaling.md"))
    ap.add_argument("--figure", default=str(ROOT / "experiments" / "results" / "scaling.png"))
    ap.add_argument("--table-only", action="store_true", help="the table and figure from RUNS/*.json")
    ap.add_argument("--one", nargs=2, metavar=("CHUTE", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    from jaxchute.config import load_config

    runs = Path(args.runs)
    runs.mkdir(parents=True, exist_ok=True)
    if args.one and args.one[0] == "settle":  # the periodic bed, before any run is measured
        from bench_lammps import settle

        import jaxchute

        jaxchute.configure()
        base = load_config(str(PERIODIC_CONFIG))
        settle(base, args.settle, settled_path(base, args.settle, runs))
        return
    if args.one:
        print(json.dumps(one(args.one[0], int(args.one[1]), args.settle, runs, args.particle_steps)))
        return
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    note = ""
    if not args.table_only:
        sizes = [int(s) for s in args.sizes.split(",") if s]
        if "periodic" in args.chutes:
            env = dict(os.environ, PYTHONPATH=str(ROOT))
            cmd = [
                sys.executable,
                "-m",
                __spec__.name,
                "--one",
                "settle",
                "0",
                "--settle",
                str(args.settle),
                "--runs",
                str(runs),
            ]
            subprocess.run(["nice", "-n", "15", *cmd], env=env, cwd=ROOT, check=True)
        for chute in args.chutes.split(","):
            for n in sizes:
                child(chute, n, args, runs)
        if "periodic" in args.chutes and args.million != "no":
            rows = [json.loads(p.read_text()) for p in sorted(runs.glob("*_*.json"))]
            _, fits, why = million_fits(rows, MILLION_TILES)
            n_million = MILLION_TILES**2 * load_config(str(PERIODIC_CONFIG)).periodic.n_particles  # flowing
            print(why, flush=True)
            note = f"10^6: {why}: " + ("run." if fits or args.million == "yes" else "not run.")
            (runs / "million.txt").write_text(note)
            if fits or args.million == "yes":
                child("periodic", n_million, args, runs)
    rows = [json.loads(p.read_text()) for p in sorted(runs.glob("*_*.json"))]
    if not note and (runs / "million.txt").is_file():
        note = (runs / "million.txt").read_text()
    lines = [
        f"Written by `python -m experiments.tools.scaling {' '.join(argv if argv is not None else sys.argv[1:])}` "
        f"({started}) from {os.path.relpath(runs, ROOT)}/*.json; {os.cpu_count()} cores, shared (the last column: "
        "the 1-minute load average when each N's run ended); each N ran under `nice -n 15`. Method: the script's "
        "docstring.",
        "",
        *table(rows, note),
    ]
    write_between_markers(Path(args.out), lines)
    figure(rows, Path(args.figure))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
