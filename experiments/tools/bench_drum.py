"""Speed of a turning drum of N beads in jaxchute and in LIGGGHTS, against jaxchute's chute, in
one sitting (issue 27, part 6): CPU seconds per particle-step.

    python -m experiments.tools.bench_drum [--n 10000] [--radius 0.05] [--depth 0.04] [--settle 0.25]
        [--caps fan] [--window 0.02] [--chute-t-end 0.5] [--report FILE.md] [--profile REPS]

The case: the paper's mixture (2 mm and 3 mm glass beads, 30 / 70 % by mass) in a drum of
`radius` and `depth` (STL from experiments/tools/make_vessel_stl.py's `drum`, 48 flats, its end
caps fans from the axis or, --caps rings, `ringed_cap`'s rings),
gravity -y, turning at 20 rpm about its axis z. The fill: `export-liggghts` of the case with
[fill] (a cylinder of n_particles = N inside the drum, insert/pack in LIGGGHTS) settles for
`settle` s in LIGGGHTS (fill.settle_ke below reach, so the settle runs its whole settle_max_time);
its last frame is the start of the window in both codes: `window` s of the drum turning from
t = 0, from the same positions and velocities, spins and tangential histories zero.

Timed (CPU seconds of user + system, all threads):
  * jaxchute: the window run twice in this process (driver.run of the frame as the inflow,
    every bead released at t = 0); the second run, compiled, is the one counted;
  * LIGGGHTS: the window deck (the exported deck with its atoms read from the frame,
    `read_data`) run to TMAX = window, less the same deck run to TMAX = 0 (reading the deck, the
    meshes and the atoms, the first neighbour list);
  * the chute: configs/paper.toml (2000 beads, 30 degrees) to t = `chute_t_end` s, run three
    times in this process (`engine.simulate`, the lists' room kept: bench.py's rule), the last
    counted; its particle-steps counted over the particles in the chute at each record
    (n_in_chute), as the drum's are (every bead is in the drum).
Prints and writes (markdown, `--report`) particle-steps per CPU second, CPU seconds per
particle-step and the ratios, with the load average before and after.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments.tools.make_vessel_stl import drum

SEGMENTS = 48  # flats around the drum (configs/drum.toml's)
RPM = 20.0
CLEARANCE = 0.001  # m: between the fill's cylinder and the drum's walls (the flats lie inside the circle)


def drum_config(n: int, radius: float, depth: float, settle: float, window: float, precision: str) -> str:
    """The drum's config (TOML; its meshes beside it): N beads of the paper mixture filling a
    cylinder inside the drum, settled for `settle` s, then `window` s turning from t = 0."""
    inner = radius * np.cos(np.pi / SEGMENTS) - CLEARANCE
    turning = "\n".join(  # the shell and its end caps turn as one
        f'[[mesh_motion]]\nfile = "{f}"\nrpm = {RPM}\naxis = [0.0, 0.0, 1.0]\npoint = [0.0, 0.0, 0.0]\nstart = 0.0\n'
        for f in ("drum_shell.stl", "drum_ends.stl")
    )
    return f"""\
# bench_drum.py: a drum of {n} beads of the paper mixture, radius {radius} m, depth {depth} m
[chute]
walls = "mesh"
mesh = ["drum_shell.stl", "drum_ends.stl"]
insertion_z = {depth / 2}
length = {depth + 0.01}

[gravity]
vector = [0.0, -9.81, 0.0]

{turning}

[insertion]  # unused (the fill), but checked: a face that could carry its stream
mass_rate = 0.01
face_x = [{-radius / 2}, {radius / 2}]
face_y = [{-radius / 2}, {radius / 2}]

[fill]
enabled = true
region = "cylinder"
axis = "z"
centre = [0.0, 0.0, {depth / 2}]
radius = {inner}
length = {depth - 2 * CLEARANCE}
n_particles = {n}
settle_ke = 1e-30
settle_max_time = {settle}

[run]
t_end = {window}
record_every = 1000
precision = "{precision}"
"""


def cpu_self() -> float:
    """CPU seconds (user + system) of this process so far, all its threads."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def liggghts_cpu(deck: Path, tmax: float) -> tuple[float, float, str]:
    """(CPU s user + system, wall s, screen) of LIGGGHTS running `deck` to TMAX = tmax."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(
        ["liggghts", "-in", deck.name, "-var", "TMAX", repr(tmax), "-echo", "none", "-nocite"],
        cwd=deck.parent,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0 or "ERROR" in proc.stdout:
        sys.exit(f"LIGGGHTS failed on {deck}:\n{proc.stdout[-3000:]}{proc.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return cpu, wall, proc.stdout


def settle_in_liggghts(cfg, folder: Path) -> dict:
    """LIGGGHTS's fill and settle of the drum (the deck of export-liggghts, to TMAX = 0): its
    frame at the settle's end (liggghts.read_snapshots) and the CPU seconds it took."""
    from jaxchute.liggghts import read_snapshots, write_deck

    deck = write_deck(cfg, 0.0, cfg.insertion.seed, folder)
    cpu, wall, _ = liggghts_cpu(deck, 0.0)
    frame = read_snapshots(folder, cfg.run.dt)[-1]
    print(f"LIGGGHTS fill and settle: {len(frame['id'])} beads, {cpu:.1f} CPU s ({wall:.1f} s wall)", flush=True)
    return frame


def window_deck(cfg, frame: dict, folder: Path) -> Path:
    """The exported deck of the drum with its atoms read from `frame` (read_data: the box, each
    bead's type, diameter, density, place and velocity) in place of the fill: insert/pack
    removed, the settle one step long (fill.settle_max_time = dt)."""
    from jaxchute.config import replace
    from jaxchute.liggghts import write_deck

    one_step = replace(cfg, fill={"settle_max_time": cfg.run.dt})
    deck = write_deck(one_step, 0.0, cfg.insertion.seed, folder)
    text = deck.read_text()
    box = next(line for line in text.splitlines() if line.startswith("region          domain block"))
    bounds = [float(v) for v in box.split()[3:9]]
    n_types = int(next(line for line in text.splitlines() if line.startswith("create_box")).split()[1])
    lines = [
        "drum frame (bench_drum.py)",
        "",
        f"{len(frame['id'])} atoms",
        f"{n_types} atom types",
        *(f"{bounds[2 * a]!r} {bounds[2 * a + 1]!r} {c}lo {c}hi" for a, c in enumerate("xyz")),
        "",
        "Atoms",
        "",
    ]
    density = float(cfg.material.density)
    for k, (s, d, x) in enumerate(
        zip(frame["species"].tolist(), frame["diameter"].tolist(), frame["position"].tolist())
    ):
        lines.append(f"{k + 1} {s + 1} {d!r} {density!r} {x[0]!r} {x[1]!r} {x[2]!r}")
    lines += ["", "Velocities", ""]
    lines += [f"{k + 1} {v[0]!r} {v[1]!r} {v[2]!r} 0.0 0.0 0.0" for k, v in enumerate(frame["velocity"].tolist())]
    (folder / "frame.data").write_text("\n".join(lines) + "\n")
    start, end = text.index("# the fill ([fill])"), text.index("fix integr")
    text = text.replace(f"create_box      {n_types} domain", "read_data       frame.data")
    text = text[:start] + text[end:]
    text = text.replace("variable nins   equal f_ins[1]", "variable nins   equal atoms")
    deck.write_text(text)
    return deck


def jaxchute_window(cfg, frame: dict, runs: int = 2, profile_reps: int = 0) -> tuple[list[dict], str]:
    """The window in jaxchute `runs` times from the frame (every bead released at t = 0 with its
    place and velocity): (per run its CPU and wall seconds, steps and particles; with
    `profile_reps`, what profile_step prints of the step on the last run's final state, that
    many steps per timing, else "")."""
    from jaxchute import driver, model
    from jaxchute.insertion import Inflow

    inflow = Inflow.at_once(frame["species"], frame["diameter"], frame["position"], frame["velocity"])
    n = len(inflow)
    m = model.build(cfg)
    capacities, rows = None, []
    for k in range(runs):
        cpu0, t0 = cpu_self(), time.perf_counter()
        (run,), capacities = driver.run(
            m, [driver.Case(model.case_inputs(m, 0.0), inflow, "drum")], capacities=capacities
        )
        cpu, wall = cpu_self() - cpu0, time.perf_counter() - t0
        if run.fault is not None:
            sys.exit(f"jaxchute's drum run failed: {run.fault}")
        steps = int(run.state.step)
        rows.append({"cpu_s": cpu, "wall_s": wall, "steps": steps, "particle_steps": n * steps})
        print(f"jaxchute drum run {k + 1}: {steps} steps x {n} beads, {cpu:.1f} CPU s ({wall:.1f} s wall)", flush=True)
    printed = ""
    if profile_reps:
        from experiments.tools.profile_step import profile

        with contextlib.redirect_stdout(io.StringIO()) as out:
            profile(m, model.case_inputs(m, 0.0), run, capacities, wall, profile_reps, 25, cfg.run.precision)
        printed = out.getvalue()
        print(printed, flush=True)
    return rows, printed


def chute(t_end: float, precision: str, runs: int = 3) -> list[dict]:
    """configs/paper.toml at 30 degrees to t_end, `runs` times (engine.simulate, the room kept):
    per run its CPU and wall seconds, steps and particle-steps in the chute."""
    from jaxchute import load_config, simulate

    cfg = load_config(None, [f"run.t_end={t_end}", f'run.precision="{precision}"'])
    rows = []
    for k in range(runs):
        cpu0, t0 = cpu_self(), time.perf_counter()
        r = simulate(cfg, angle_deg=30.0, remember=True)
        cpu, wall = cpu_self() - cpu0, time.perf_counter() - t0
        steps = int(r.extra_attrs["n_steps"])
        in_chute = float(np.sum(np.asarray(r.series["n_in_chute"], float)) * cfg.run.record_every)
        rows.append({"cpu_s": cpu, "wall_s": wall, "steps": steps, "particle_steps": in_chute})
        print(
            f"jaxchute chute run {k + 1}: {steps} steps, {in_chute:.3g} particle-steps in the chute, "
            f"{cpu:.1f} CPU s ({wall:.1f} s wall)",
            flush=True,
        )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=10000, help="beads in the drum")
    p.add_argument("--radius", type=float, default=0.05, help="m")
    p.add_argument("--depth", type=float, default=0.04, help="m, along the axis")
    p.add_argument("--settle", type=float, default=0.25, help="s of LIGGGHTS's settle")
    p.add_argument("--window", type=float, default=0.02, help="s of the turning drum timed")
    p.add_argument("--chute-t-end", type=float, default=0.5, help="s of the chute timed (0: no chute)")
    p.add_argument("--precision", default="float32")
    p.add_argument("--caps", choices=("fan", "rings"), default="fan", help="the end caps (make_vessel_stl.drum)")
    p.add_argument(
        "--profile", type=int, default=0, metavar="REPS", help="then profile the drum's step (REPS steps a timing)"
    )
    p.add_argument("--keep", help="folder for the decks and configs (default: a temporary one, removed)")
    p.add_argument("--report", help="markdown report (default experiments/results/bench_drum_N.md)")
    args = p.parse_args(argv)
    if shutil.which("liggghts") is None:
        sys.exit("bench_drum: liggghts is not on PATH")

    from jaxchute import __version__  # noqa: F401  (jaxchute importable before the long runs)
    from jaxchute.config import load_config
    from jaxchute.mesh import write_stl

    load_before = os.getloadavg()
    folder = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_drum_"))
    folder.mkdir(parents=True, exist_ok=True)
    shell, ends = drum(args.radius, args.depth, SEGMENTS, args.caps)
    write_stl(folder / "drum_shell.stl", shell, name="drum_shell")
    write_stl(folder / "drum_ends.stl", ends, name="drum_ends")
    (folder / "drum.toml").write_text(
        drum_config(args.n, args.radius, args.depth, args.settle, args.window, args.precision)
    )
    cfg = load_config(folder / "drum.toml")

    frame = settle_in_liggghts(cfg, folder / "settle")
    n = len(frame["id"])
    mass = cfg.material.density * np.pi / 6 * frame["diameter"] ** 3
    settled_ke = float(0.5 * np.sum(mass * np.sum(frame["velocity"] ** 2, axis=1)) / n)
    if n != args.n:
        print(f"LIGGGHTS's insert/pack placed {n} of {args.n} beads: both codes run those {n}")
        cfg = load_config(folder / "drum.toml", [f"fill.n_particles={n}"])
    deck = window_deck(cfg, frame, folder / "window")
    cpu_w, wall_w, screen = liggghts_cpu(deck, args.window)
    cpu_0, wall_0, _ = liggghts_cpu(deck, 0.0)
    steps_l = round(args.window / cfg.run.dt)
    lig = {"cpu_s": cpu_w - cpu_0, "wall_s": wall_w - wall_0, "steps": steps_l, "particle_steps": n * steps_l}
    print(f"LIGGGHTS drum window: {cpu_w:.1f} - {cpu_0:.1f} (TMAX = 0) = {lig['cpu_s']:.1f} CPU s", flush=True)

    jax_runs, profiled = jaxchute_window(cfg, frame, profile_reps=args.profile)
    chute_runs = chute(args.chute_t_end, args.precision) if args.chute_t_end > 0 else []
    load_after = os.getloadavg()

    rows = [("jaxchute drum (compiled run)", jax_runs[-1]), ("LIGGGHTS drum (serial)", lig)]
    chute_row = chute_runs[-1] if chute_runs else None
    if chute_runs:
        rows.append(("jaxchute chute, configs/paper.toml (last run)", chute_row))
    rate = {name: r["particle_steps"] / r["cpu_s"] for name, r in rows}
    table = [
        "| code, case | particles | steps | CPU s | wall s | particle-steps per CPU s | CPU s per particle-step |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, r in rows:
        particles = f"{r['particle_steps'] / r['steps']:.0f}" + (" (mean in the chute)" if r is chute_row else "")
        table.append(
            f"| {name} | {particles} | {r['steps']} | {r['cpu_s']:.1f} | {r['wall_s']:.1f} | "
            f"{rate[name] / 1e6:.3f} M | {1e6 / rate[name]:.3f} us |"
        )
    jd, ld = rate[rows[0][0]], rate[rows[1][0]]
    ratios = [f"- LIGGGHTS drum / jaxchute drum, particle-steps per CPU s: **{ld / jd:.1f}x**"]
    if chute_runs:
        ratios.append(f"- jaxchute chute / jaxchute drum, particle-steps per CPU s: **{rate[rows[2][0]] / jd:.1f}x**")
        ratios.append(f"- jaxchute chute / LIGGGHTS drum: {rate[rows[2][0]] / ld:.2f}x")
    first = jax_runs[0]
    lines = [
        f"# A turning drum of {n} beads: jaxchute against LIGGGHTS and the chute (issue 27, part 6)",
        "",
        f"    python -m experiments.tools.bench_drum {' '.join(sys.argv[1:] if argv is None else argv)}",
        "",
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load average (1, 5, 15 min) "
        f"{', '.join(f'{x:.2f}' for x in load_before)} before, {', '.join(f'{x:.2f}' for x in load_after)} after, "
        f"on {os.cpu_count()} cores. Drum radius {args.radius} m, depth {args.depth} m, {SEGMENTS} flats, "
        f"end caps {args.caps} ({len(ends)} facets), "
        f"{RPM:g} rpm from t = 0; settled {args.settle} s in LIGGGHTS (insert/pack of export-liggghts; its end's "
        f"mean kinetic energy {settled_ke:.2e} J per bead); "
        f"window {args.window} s ({steps_l} steps of {cfg.run.dt} s) from that frame in both codes; "
        f"jaxchute {args.precision}.",
        "",
        *table,
        "",
        *ratios,
        "",
        f"jaxchute's first drum run (compiling): {first['cpu_s']:.1f} CPU s, {first['wall_s']:.1f} s wall. "
        + ("Chute runs (CPU s): " + ", ".join(f"{r['cpu_s']:.1f}" for r in chute_runs) + "." if chute_runs else ""),
        "",
    ]
    if profiled:
        lines += [
            f"## jaxchute's step on the window's last state (profile_step.profile, {args.profile} steps a timing)",
            "",
            *("    " + line for line in profiled.splitlines()),
            "",
        ]
    report = Path(args.report or f"experiments/results/bench_drum_{n}.md")
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text("\n".join(lines))
    print("\n".join(lines))
    print(f"wrote {report}")
    if not args.keep:
        shutil.rmtree(folder)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
