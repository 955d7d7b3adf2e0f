"""A short dense run's fixed cost (issue 28, part 3): whole processes as a user starts them.

    python -m experiments.tools.bench_start [--config configs/periodic.toml] [--tile 2]
        [--time 0.02] [--runs 3] [--cache DIR] [--work runs/bench_start] [--no-lammps]
        [--out experiments/results/bench_start.md]

The case: the config's periodic bed `--tile` times as wide and as long, with `--tile`^2 times
its flowing spheres (tile 2 of configs/periodic.toml: 8000 on 1146 base spheres), run for
`--time` s from its own lattice at rest, as `jaxchute run CONFIG --set ...` starts it. jaxchute:
warm-up processes (they fill the compilation cache, `--cache` or the user's own, and Python's
bytecode caches, until one changes nothing in the compilation cache: a case's first run refits
the lists' room it remembers, and the next compiles the programs of that room; at most `--warm-
ups`; the children run without PYTHONDONTWRITEBYTECODE, as a user's shell does, or each would
compile jaxchute's sources again), then `--runs` processes of `python -m jaxchute run`, each
timed whole (wall, and CPU of the child: user + system); the steps' time is the run's own, from
its results file (/periodic/steps_time_s: its chunks' wall less the first calls of their
programs, compile_time_s), and the fixed cost is the whole process less the steps. LAMMPS (where
`lmp` is on PATH): the same bed and steps as `jaxchute export-lammps` writes them
(`lammps.write_deck`), `--runs` processes of `lmp` (bench_lammps.run_deck), its steps its own
'Loop time'. The table has each process and the medians.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import math
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

import h5py

from experiments.common import ROOT, git_state, timed, write_report
from experiments.tools import start_items
from jaxchute import periodic_bed, runtime
from jaxchute.config import load_config


def case_overrides(config, tile: int, seconds: float) -> list[str]:
    """The --set overrides of the tiled case: `tile` x `tile` periods, `tile`^2 as many spheres, `seconds` s."""
    p = config.periodic
    return [
        f"periodic.width={p.width * tile!r}",
        f"periodic.length={p.length * tile!r}",
        f"periodic.n_particles={p.n_particles * tile * tile}",
        f"run.t_end={seconds!r}",
    ]


def run_jaxchute(config_path, overrides, out: Path, env, cwd=ROOT, marked=False) -> dict:
    """One whole `python -m jaxchute run` process (of the jaxchute in `cwd`): its wall and CPU s,
    and its run's own times; `marked`: the same command under start_items, and its items."""
    command = ["run", str(config_path), "--out", str(out), "--overwrite"]
    for o in overrides:
        command += ["--set", o]
    marks = out.with_suffix(".marks.json")
    cmd = [sys.executable, "-m", *(("experiments.tools.start_items", str(marks)) if marked else ("jaxchute",))]
    log = out.with_suffix(".log")
    started = time.time()
    code, wall, cpu = timed([*cmd, *command], cwd, log, env=env)
    ended = time.time()
    if code:
        sys.exit(f"jaxchute run failed ({code}) after {wall:.1f} s: {log.read_text()[-3000:]}")
    with h5py.File(out, "r") as f:
        g = f["periodic"]
        times = {k: float(g.attrs[f"{k}_time_s"]) for k in ("wall", "compile", "steps")}
    out = {"wall": wall, "cpu": cpu, "steps": times["steps"], "compile": times["compile"], "run": times["wall"]}
    if marked:
        out["items"] = start_items.items(json.loads(marks.read_text()), started, ended)
    return out


def cache_state(env):
    """What a run can change in the compilation cache of `env` (runtime.py: programs, and the
    lists' room each case remembers, room.py): the programs' names and the room files' texts;
    None without a cache."""
    folder = env.get("JAXCHUTE_CACHE_DIR", runtime.default_cache_dir())  # default: ~/.cache/jaxchute/xla
    if not folder:
        return None
    here = Path(folder).expanduser() / runtime.machine_key()
    if not here.is_dir():
        return frozenset()
    return frozenset(
        (str(f.relative_to(here)), f.read_text() if f.suffix == ".json" else "") for f in here.rglob("*") if f.is_file()
    )


def warm_up(config_path, overrides, work: Path, env, most: int) -> tuple[int, bool]:
    """Warm-up processes until one leaves the compilation cache as it found it (a run of a case
    whose room changed compiles the programs of the new room), at most `most`: (how many ran,
    whether the last changed nothing)."""
    for k in range(1, most + 1):
        before = cache_state(env)
        run_jaxchute(config_path, overrides, work / f"warm_up_{k}.h5", env)
        if before is None or cache_state(env) == before:
            return k, True
    return most, False


def run_lammps(config, work: Path, runs: int) -> list[dict]:
    """`runs` whole `lmp` processes of the case's bed and steps."""
    from experiments.tools.bench_lammps import run_deck  # configures jax in this process (not the runs')
    from jaxchute import lammps

    steps = math.ceil(config.run.t_end / config.run.dt - 1e-9)
    where = work / "lammps"
    where.mkdir(parents=True, exist_ok=True)
    lammps.write_deck(config, periodic_bed.inflow(config, config.insertion.seed), where, steps)
    out = []
    for _ in range(runs):
        loop, _, wall, cpu = run_deck(where, steps, 1)
        out.append({"wall": wall, "cpu": cpu, "steps": loop})
    return out


def rows(code: str, runs: list[dict]) -> list[str]:
    """Markdown rows: each process, then the medians."""

    def row(name, r):
        fixed = r["wall"] - r["steps"]
        extra = f"{r['compile']:.2f}" if "compile" in r else ""
        return (
            f"| {code} | {name} | {r['wall']:.2f} | {r['cpu']:.2f} | {r['steps']:.2f} | {extra} | {fixed:.2f} "
            f"| {fixed / r['wall']:.0%} |"
        )

    median = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k != "items"}
    return [row(str(i + 1), r) for i, r in enumerate(runs)] + [row("**median**", median)]


def item_rows(runs: list[dict]) -> list[str]:
    """Markdown: jaxchute's processes item by item (start_items), the medians over the runs."""
    names = list(runs[0]["items"])
    lines = [
        f"Where jaxchute's whole process goes (`--items`: the runs under `experiments.tools.start_items`), "
        f"medians of {len(runs)} processes:",
        "",
        "| item | wall (s) | CPU (s) |",
        "|---|---:|---:|",
    ]
    for name in names:
        wall = statistics.median(r["items"][name][0] for r in runs)
        cpus = [r["items"][name][1] for r in runs]
        cpu = "" if cpus[0] is None else f"{statistics.median(cpus):.3f}"
        lines.append(f"| {name} | {wall:.3f} | {cpu} |")
    total = statistics.median(sum(w for w, _ in r["items"].values()) for r in runs)
    lines.append(
        f"| sum of the items (the whole process: {statistics.median(r['wall'] for r in runs):.3f}) | {total:.3f} | |"
    )
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "periodic.toml"))
    ap.add_argument("--tile", type=int, default=2, help="periods across and along (default %(default)s)")
    ap.add_argument("--time", type=float, default=0.02, help="simulated s (default %(default)s)")
    ap.add_argument("--runs", type=int, default=3, help="timed processes of each code (default %(default)s)")
    ap.add_argument("--cache", help="JAXCHUTE_CACHE_DIR of the processes (default: the user's own)")
    ap.add_argument(
        "--warm-ups",
        type=int,
        default=3,
        help="at most this many warm-up processes, until one changes nothing in the cache (default %(default)s)",
    )
    ap.add_argument("--work", default=str(ROOT / "runs" / "bench_start"), help="results files, logs, decks")
    ap.add_argument("--no-lammps", action="store_true", help="skip LAMMPS even where lmp is on PATH")
    ap.add_argument(
        "--items", action="store_true", help="run jaxchute under start_items and add where its time goes, item by item"
    )
    ap.add_argument("--out", help="also write the table here (markdown)")
    a = ap.parse_args(argv)
    if a.tile < 1 or a.runs < 1 or a.warm_ups < 1 or not a.time > 0:
        ap.error(
            f"--tile {a.tile}, --runs {a.runs}, --warm-ups {a.warm_ups}, --time {a.time}: "
            "allowed: whole numbers >= 1 and a time > 0"
        )
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}  # as a user's shell
    if a.cache is not None:
        env["JAXCHUTE_CACHE_DIR"] = a.cache
    overrides = case_overrides(load_config(a.config), a.tile, a.time)
    config = load_config(a.config, overrides)
    load_start, started = os.getloadavg()[0], time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    warm_ups, settled = warm_up(a.config, overrides, work, env, a.warm_ups)
    mine = [run_jaxchute(a.config, overrides, work / f"run_{i}.h5", env, marked=a.items) for i in range(a.runs)]
    lmp = shutil.which("lmp")
    theirs = run_lammps(config, work, a.runs) if lmp and not a.no_lammps else []
    head, dirty = git_state()
    n = config.periodic.n_particles
    lines = [
        "# A short dense run, whole processes: jaxchute against LAMMPS",
        "",
        f"Written by `python -m experiments.tools.bench_start {' '.join(argv if argv is not None else sys.argv[1:])}` "
        f"on {started} at {head}{' (uncommitted changes)' if dirty else ''}; {os.cpu_count()} cores, load average "
        f"{load_start:.2f} at the start, {os.getloadavg()[0]:.2f} at the end; "
        f"compilation cache `{env.get('JAXCHUTE_CACHE_DIR', '~/.cache/jaxchute/xla')}`, warmed by {warm_ups} "
        f"process{'es' if warm_ups > 1 else ''} first ({'the last' if settled else 'even the last'} "
        f"{'changed nothing in it' if settled else 'changed it'}); "
        + ", ".join(f"{d} {importlib.metadata.version(d)}" for d in ("jax", "jaxlib", "ml_dtypes", "numpy"))
        + ".",
        "",
        f"The case: `{os.path.relpath(a.config, ROOT)}` tiled {a.tile} x {a.tile} ({n} spheres on "
        f"{periodic_bed.n_base(config)} base spheres), {a.time:g} s "
        f"({math.ceil(a.time / config.run.dt - 1e-9)} steps of {config.run.dt:g} s) from its lattice at rest: "
        f"`jaxchute run {os.path.relpath(a.config, ROOT)} {' '.join('--set ' + o for o in overrides)}`"
        + (f"; LAMMPS `{lmp}` on the same bed (`jaxchute export-lammps`'s deck), 1 process." if theirs else "."),
        "",
        "Whole: the process's wall and CPU (user + system) seconds. Steps: jaxchute's run's own chunks' wall "
        "less their programs' first calls (tracing, lowering, loading: the compile column), LAMMPS's 'Loop time'. "
        "Fixed: whole wall less steps.",
        "",
        "| code | process | whole wall (s) | whole CPU (s) | steps (s) | compile or load (s) | fixed (s) "
        "| fixed / whole |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
        *rows("jaxchute", mine),
        *(rows("LAMMPS", theirs) if theirs else []),
    ]
    if a.items:
        lines += ["", *item_rows(mine)]
    text = "\n".join(lines) + "\n"
    if a.out:
        write_report(a.out, text)
    else:
        print(text)


if __name__ == "__main__":
    main()
