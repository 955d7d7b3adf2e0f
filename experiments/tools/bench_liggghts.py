#!/usr/bin/env python3
"""Time LIGGGHTS (Debian's ``liggghts`` binary) on the seed study's chute case.

The deck is the one ``jaxchute export-liggghts`` writes (``jaxchute.liggghts.write_deck``) for
the packaged paper case with ``insertion.n_particles`` and ``run.t_end`` (the deck's TMAX) set,
its half-pipe in 64 facets around the semicircle as the project's reference deck ``in.chute``
(``--pipe-segments``; export-liggghts's own default for the paper case is 192, which costs
LIGGGHTS more per step). ``liggghts`` runs once, serially, in a work directory. The deck stops
by itself once every particle has been inserted and has left the chute (about 1.4 s simulated
at 30 degrees with 2000 particles), or at TMAX.

Measured:
  * wall time (``time.perf_counter`` around the process) and CPU time (user + system of the
    child, from ``resource.getrusage(RUSAGE_CHILDREN)`` before and after);
  * from the log's thermo output (``thermo_style custom step atoms ...``, every run.record_every
    steps): the steps run and the particles in the domain (``atoms``) over time. Particle-steps
    count only the particles in the domain: the sum over thermo samples of
    ``atoms(sample) * (step(sample) - step(previous sample))``;
  * derived: particle-steps per CPU-second and CPU-seconds per simulated second; also, for
    comparison, n_particles * steps per CPU-second (every particle of the case counted for
    every step, in the domain or not).

The deck runs in chunks, the last cut to end at TMAX. CPU time includes LIGGGHTS's start-up
(reading the meshes); the log's own "Loop time" total is reported beside it.

Usage (from the repository root)::

    python -m experiments.tools.bench_liggghts --angle 30 --np 2000            # full run
    python -m experiments.tools.bench_liggghts --angle 30 --np 2000 --tmax 0.2 # first 0.2 s only

``run_liggghts_case(angle, n_particles, t_max, workdir)`` is importable (by
experiments/tools/bench.py and bench_sweep.py) and returns the same numbers as a dict.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time

from jaxchute.config import load_config
from jaxchute.liggghts import write_deck

REFERENCE_SEGMENTS = 64
"""Facets around the half-pipe's semicircle of the project's reference deck in.chute."""


def parse_timestep(deck_path: str) -> float:
    """The ``timestep`` command's value in the deck (s)."""
    with open(deck_path) as f:
        for line in f:
            m = re.match(r"\s*timestep\s+([0-9.eE+-]+)", line)
            if m:
                return float(m.group(1))
    raise ValueError(f"no timestep command in {deck_path}")


def parse_thermo(log_path: str) -> dict:
    """Thermo samples of a LIGGGHTS log as a dict of column name -> list of floats.

    The deck runs in chunks (``run 5000 pre no post no``), each printing its own header line
    (``Step Atoms ...``) and a first row that repeats the previous chunk's last step; repeated
    steps are kept once. Returns {} when the log has no thermo output.
    """
    header = None  # column names of the most recent "Step ..." header
    active = False  # inside a thermo block (between a header and its "Loop time" line)
    rows = {}
    with open(log_path) as f:
        for line in f:
            tok = line.split()
            if not tok:
                continue
            if tok[0] == "Step":
                header, active = tok, True
                continue
            if tok[0] == "Loop":
                active = False
                continue
            if not active or len(tok) != len(header):
                continue  # INFO/WARNING lines inside a block, or text outside one
            try:
                vals = [float(t) for t in tok]
            except ValueError:
                continue
            rows[int(vals[0])] = vals  # a repeated step overwrites (same values)
    if not rows:
        return {}
    cols = header
    steps = sorted(rows)
    return {c: [rows[s][i] for s in steps] for i, c in enumerate(cols)}


def parse_loop_times(log_path: str) -> float:
    """Sum of LIGGGHTS's own ``Loop time of X on N procs for M steps`` lines (s)."""
    total = 0.0
    with open(log_path) as f:
        for line in f:
            m = re.match(r"Loop time of ([0-9.eE+-]+) on", line)
            if m:
                total += float(m.group(1))
    return total


def parse_finished(log_path: str) -> dict:
    """The deck's closing ``FINISHED t=... nins=... nin=... nexit=...`` line as numbers."""
    out = {}
    with open(log_path) as f:
        for line in f:
            if line.startswith("FINISHED"):
                out = {k: float(v) for k, v in re.findall(r"(\w+)=([0-9.eE+-]+)", line)}
    return out


def particle_steps(steps, atoms) -> float:
    """Sum over samples of atoms(sample) * (steps since the previous sample).

    Right-point rule: the particle count printed at a sample is charged to the steps that led
    to it (particles are inserted at the start of an interval, so this is the closer estimate).
    """
    total = 0.0
    for k in range(1, len(steps)):
        total += atoms[k] * (steps[k] - steps[k - 1])
    return total


def run_liggghts_case(
    angle, n_particles, t_max, workdir, seed=0, segments=REFERENCE_SEGMENTS, config=None, liggghts="liggghts"
) -> dict:
    """Run LIGGGHTS once on the exported deck of the case and measure it.

    angle: chute angle (deg); n_particles: particles inserted (insertion.n_particles); t_max:
    hard stop (s, run.t_end: the deck's TMAX; the run ends earlier once every particle has
    left); workdir: a writable directory (created if absent) that receives the deck, its meshes
    and the run's output; seed: jaxchute's insertion seed (the deck derives LIGGGHTS's seeds
    from it); segments: facets around the half-pipe; config: a TOML case (default the packaged
    paper case).

    Returns a dict with keys: angle_deg, n_particles, t_max_s, seed, segments, steps, dt_s,
    sim_time_s, wall_s, cpu_s, user_s, sys_s, loop_time_s (LIGGGHTS's own), particle_steps,
    particle_steps_per_cpu_s, cpu_s_per_sim_s, atoms_max, final (the deck's FINISHED line),
    n_thermo_samples, workdir, log. Raises RuntimeError when liggghts fails.
    """
    cfg = load_config(config, [f"insertion.n_particles={int(n_particles)}", f"run.t_end={float(t_max)!r}"])
    workdir = os.path.abspath(workdir)
    rundir = os.path.join(workdir, "run")
    if os.path.exists(rundir):
        shutil.rmtree(rundir)
    deck = str(write_deck(cfg, angle, seed, rundir, segments=segments))
    cmd = [liggghts, "-in", deck, "-log", "log.liggghts", "-echo", "none", "-nocite"]

    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with open(os.path.join(rundir, "screen.txt"), "w") as screen:
        proc = subprocess.run(cmd, cwd=rundir, stdout=screen, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    log = os.path.join(rundir, "log.liggghts")
    if proc.returncode != 0:
        raise RuntimeError(f"liggghts exited with {proc.returncode}; see {rundir}/screen.txt")

    user = r1.ru_utime - r0.ru_utime
    sys_ = r1.ru_stime - r0.ru_stime
    cpu = user + sys_
    dt = parse_timestep(deck)
    th = parse_thermo(log)
    if not th:
        raise RuntimeError(f"no thermo output in {log}")
    steps = [int(s) for s in th["Step"]]
    atoms = th["Atoms"]
    n_steps = steps[-1] - steps[0]
    sim_time = n_steps * dt
    ps = particle_steps(steps, atoms)
    return {
        "angle_deg": float(angle),
        "n_particles": int(n_particles),
        "t_max_s": float(t_max),
        "seed": int(seed),
        "segments": int(segments),
        "steps": n_steps,
        "dt_s": dt,
        "sim_time_s": sim_time,
        "wall_s": wall,
        "cpu_s": cpu,
        "user_s": user,
        "sys_s": sys_,
        "loop_time_s": parse_loop_times(log),
        "particle_steps": ps,
        "particle_steps_per_cpu_s": ps / cpu if cpu > 0 else float("nan"),
        "nominal_particle_steps": n_particles * n_steps,
        "nominal_particle_steps_per_cpu_s": (n_particles * n_steps / cpu if cpu > 0 else float("nan")),
        "cpu_s_per_sim_s": cpu / sim_time if sim_time > 0 else float("nan"),
        "atoms_max": max(atoms),
        "final": parse_finished(log),
        "n_thermo_samples": len(steps),
        "workdir": workdir,
        "log": log,
    }


def format_result(r: dict) -> str:
    """Human-readable summary of run_liggghts_case's dict."""
    fin = r.get("final", {})
    lines = [
        f"LIGGGHTS chute, angle {r['angle_deg']:g} deg, {r['n_particles']} particles, "
        f"seed {r['seed']}, {r['segments']} facets around the half-pipe, TMAX {r['t_max_s']:g} s",
        f"  steps                          {r['steps']}",
        f"  simulated time                 {r['sim_time_s']:.4f} s (dt {r['dt_s']:g} s)",
        f"  wall                           {r['wall_s']:.2f} s",
        f"  CPU (user+sys)                 {r['cpu_s']:.2f} s (user {r['user_s']:.2f}, "
        f"sys {r['sys_s']:.2f}; LIGGGHTS loop time {r['loop_time_s']:.2f} s)",
        f"  particle-steps (in domain)     {r['particle_steps']:.4g} "
        f"(max {r['atoms_max']:.0f} particles in the domain)",
        f"  particle-steps per CPU-second  {r['particle_steps_per_cpu_s']:.3g}",
        f"  CPU-seconds per simulated s    {r['cpu_s_per_sim_s']:.1f}",
        f"  (for comparison: n_particles x steps per CPU-second "
        f"{r['nominal_particle_steps_per_cpu_s']:.3g}, counting every particle of the case "
        f"for every step)",
    ]
    if fin:
        lines.append(
            f"  end: t={fin.get('t', float('nan')):g} s, inserted {fin.get('nins', 0):.0f}, "
            f"in chute {fin.get('nchute', 0):.0f}, exited {fin.get('nexit', 0):.0f}"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--angle", type=float, default=30.0, help="chute angle, deg (default 30)")
    ap.add_argument("--np", type=int, default=2000, dest="n_particles", help="particles inserted (default 2000)")
    ap.add_argument(
        "--tmax",
        type=float,
        default=4.0,
        help="hard stop, simulated s (default 4.0; the deck ends earlier once every particle has left)",
    )
    ap.add_argument("--seed", type=int, default=0, help="insertion seed (default 0)")
    ap.add_argument(
        "--pipe-segments",
        type=int,
        default=REFERENCE_SEGMENTS,
        help=f"facets around the half-pipe (default {REFERENCE_SEGMENTS}, as the reference deck)",
    )
    ap.add_argument("--config", default=None, help="a TOML case (default: the packaged paper case)")
    ap.add_argument("--workdir", default=None, help="work directory (default: a new temporary directory, kept)")
    ap.add_argument("--json", default=None, help="also write the result dict to this file")
    args = ap.parse_args(argv)
    if shutil.which("liggghts") is None:
        print("bench_liggghts: no liggghts binary on PATH", file=sys.stderr)
        return 2
    workdir = args.workdir or tempfile.mkdtemp(prefix="bench_liggghts_")
    r = run_liggghts_case(args.angle, args.n_particles, args.tmax, workdir, args.seed, args.pipe_segments, args.config)
    print(format_result(r))
    print(f"  work directory: {workdir}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(r, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
