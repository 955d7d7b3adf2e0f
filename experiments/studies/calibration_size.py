"""Issue 31, part 5: calibration at the study's size. `calibrate` of the study case itself (the
packaged paper.toml, 2000 beads, 45 degrees, LIGGGHTS's inflow replayed) against a LIGGGHTS run
whose wall friction this script draws and keeps in a file the fit never reads.

    python -m experiments.studies.calibration_size liggghts    # draw, export, run LIGGGHTS
    python -m experiments.studies.calibration_size fit [--steps 10] [--pairs 1] [--out NAME]
    python -m experiments.studies.calibration_size report

`liggghts`: the wall friction drawn uniformly in DRAW (below the rolling threshold 2/7 tan 45 =
0.286, so the beads slide on the wall and their exits depend on it), written to
RUNS/hidden_wall_friction.txt; the case's deck exported at it (`liggghts.write_deck`), run by
LIGGGHTS 3.8 (experiments.common.run_liggghts), its exits written as exit_liggghts.csv and its
inflow as insert.csv. `fit`: `jaxchute calibrate` of wall.friction within BOUNDS from --start,
replaying that inflow, with a checkpoint per iteration, its stderr (the per-iteration lines and
timings) kept in RUNS/NAME.log, wall and CPU seconds in RUNS/NAME.json. `report`: the fits against
the hidden value, into experiments/results/calibration_size.md.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np

from experiments.common import RESULTS, ROOT, git_state, log, run_liggghts, timed, write_report
from jaxchute import calibrate

RUNS = RESULTS / "calibration_size_runs"
CONFIG = ROOT / "configs" / "paper.toml"
ANGLE = 45.0
SEED = 100  # LIGGGHTS's seed; the replayed inflow makes jaxchute's own seed irrelevant
DRAW = (20261224, 0.10, 0.25)  # generator seed, range of the hidden wall friction
BOUNDS = (0.05, 0.28)  # the fit's: the sliding range at 45 degrees


def draw_hidden() -> float:
    rng = np.random.default_rng(DRAW[0])
    return float(np.round(rng.uniform(*DRAW[1:]), 3))


def cmd_liggghts(_args) -> None:
    from jaxchute import calibrate as cal
    from jaxchute.config import load_config
    from jaxchute.liggghts import read_exits

    RUNS.mkdir(parents=True, exist_ok=True)
    hidden = draw_hidden()
    (RUNS / "hidden_wall_friction.txt").write_text(f"{hidden!r}\n")
    cfg = cal.with_values(load_config(CONFIG), {"wall.friction": hidden})
    out = run_liggghts(cfg, ANGLE, SEED, RUNS)
    exits = read_exits(out)
    cal.write_exits(RUNS / "exit_liggghts.csv", exits["time"], exits["id"], exits["diameter"])
    shutil.copyfile(out / "insert.csv", RUNS / "insert_liggghts.csv")
    log(f"LIGGGHTS: {len(exits['time'])} exits -> {RUNS / 'exit_liggghts.csv'}, inflow -> insert_liggghts.csv")


def cmd_fit(args) -> None:
    name = args.out
    log_path, h5 = RUNS / f"{name}.log", RUNS / f"{name}.h5"
    cmd = [
        sys.executable,
        "-m",
        "jaxchute",
        "calibrate",
        str(CONFIG),
        "--exits",
        str(RUNS / "exit_liggghts.csv"),
        "--inflow",
        str(RUNS / "insert_liggghts.csv"),
        "--angle",
        f"{ANGLE:g}",
        "--params",
        "wall.friction",
        "--bounds",
        f"wall.friction={BOUNDS[0]},{BOUNDS[1]}",
        "--set",
        f"wall.friction={args.start}",
        "--steps",
        str(args.steps),
        "--pairs",
        str(args.pairs),
        "--out",
        str(h5),
        "--overwrite",
        *[x for s in args.set for x in ("--set", s)],
    ]
    head, dirty = git_state()
    code = head + ("+" if dirty else "")  # the code the fit runs ("+": jaxchute's files uncommitted)
    log(" ".join(cmd[2:]))
    rc, wall, cpu = timed(cmd, ROOT, RUNS / f"{name}.stdout", log_path)
    shown = [str(Path(x).relative_to(ROOT)) if x.startswith(str(ROOT)) else x for x in cmd[4:]]
    record = {"command": " ".join(["jaxchute", cmd[3], *shown]), "rc": rc, "wall_s": wall, "cpu_s": cpu}
    record.update(fit_record(name), adam_b1=calibrate.MOMENTUM, code=code)
    (RUNS / f"{name}.json").write_text(json.dumps(record, indent=1))
    log(f"fit {name}: rc {rc}, {wall:.0f} s wall, {cpu:.0f} s CPU")


def fit_record(name: str) -> dict:
    """What the report needs of a fit, from its results file and log: the fitted value, its SE,
    the simulations and per iteration (wall friction, objective, simulations so far, seconds)."""
    from jaxchute.results import load_group

    g = load_group(RUNS / f"{name}.h5", "calibration")
    return {
        "fitted": g["wall.friction"],
        "se": g["wall.friction.se"],
        "n_simulations": g["n_simulations"],
        "iterations": fit_rows(name),
    }


ITERATION = re.compile(
    r"calibrate: iteration (\d+)/(\d+): wall.friction ([\d.e+-]+): objective ([\d.e+-]+) "
    r"\((\d+) simulations, ([\d.]+) s\)"
)


def fit_rows(name: str) -> list[tuple]:
    """(iteration, wall friction, objective, simulations so far, seconds) per iteration of a fit's log."""
    text = (RUNS / f"{name}.log").read_text(errors="replace").replace("\r", "\n")
    rows = {int(m[1]): (int(m[1]), float(m[3]), float(m[4]), int(m[5]), float(m[6])) for m in ITERATION.finditer(text)}
    return [rows[k] for k in sorted(rows)]  # a line may be repeated after a progress bar


def cmd_report(args) -> None:
    hidden = float((RUNS / "hidden_wall_friction.txt").read_text())  # read back only now
    lig = json.loads((RUNS / f"liggghts_a{ANGLE:g}_s{SEED}.json").read_text())
    lines = [
        "# Calibration at the study's size: the wall friction of a LIGGGHTS run, recovered",
        "",
        f"The case: configs/paper.toml (2000 beads, the 2 mm / 3 mm glass mixture) at {ANGLE:g} degrees, "
        f"LIGGGHTS 3.8 on the exported deck with a wall friction drawn uniformly in [{DRAW[1]}, {DRAW[2]}] "
        f"(below the rolling threshold 2/7 tan 45 = 0.286: the beads slide on the wall) and kept in "
        f"`calibration_size_runs/hidden_wall_friction.txt`, read only by this report "
        f"({lig['wall_s']:.0f} s wall). jaxchute replays LIGGGHTS's inflow and fits `wall.friction` within "
        f"[{BOUNDS[0]}, {BOUNDS[1]}]: `python -m experiments.studies.calibration_size liggghts`, "
        "then `... fit [--start X --out NAME]`, then `... report --fits NAME...`.",
        "",
        "| fit | code | Adam b1 | start | iterations | simulations | wall / CPU (min) | fitted | SE | hidden | error |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name in args.fits:
        rec = json.loads((RUNS / f"{name}.json").read_text())
        value, se, rows = rec["fitted"], rec["se"], rec["iterations"]
        lines.append(
            f"| {name} | {rec['code']} | {rec['adam_b1']} | {rows[0][1]:.3g} | {len(rows)} | {rec['n_simulations']} | "
            f"{rec['wall_s'] / 60:.1f} / {rec['cpu_s'] / 60:.1f} | {value:.4f} | {se:.4f} | {hidden:.3f} | "
            f"{value - hidden:+.4f} |"
        )
    for name in args.fits:
        rec = json.loads((RUNS / f"{name}.json").read_text())
        lines += ["", f"`{name}`: `{rec['command']}`; its iterations (its log):", ""]
        lines.append("| iteration | wall friction | objective | simulations | s |")
        lines.append("| ---: | ---: | ---: | ---: | ---: |")
        lines += [f"| {k} | {x:.4f} | {f:.4g} | {n} | {t:.0f} |" for k, x, f, n, t in rec["iterations"]]
    write_report(Path(args.md), "\n".join(lines) + "\n")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    sub.add_parser("liggghts")
    f = sub.add_parser("fit")
    f.add_argument("--steps", type=int, default=10)
    f.add_argument("--pairs", type=int, default=1)
    f.add_argument("--start", type=float, default=0.2, help="the wall friction the fit starts from")
    f.add_argument("--out", default="fit")
    f.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    r = sub.add_parser("report")
    r.add_argument("--fits", nargs="+", default=["fit_p1"], help="the fits' names (fit --out)")
    r.add_argument("--md", default=str(RESULTS / "calibration_size.md"))
    a = p.parse_args(argv)
    {"liggghts": cmd_liggghts, "fit": cmd_fit, "report": cmd_report}[a.what](a)


if __name__ == "__main__":
    main()
