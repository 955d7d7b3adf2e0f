#!/usr/bin/env python3
"""The seed study at the reference size: S, S_w and the noise floor per chute angle.

    python -m experiments.studies.paper_study [--angles 15,30,45,60] [--seeds 0,1] [--jobs 2]
                                      [--runs runs/paper_study] [--out experiments/results/paper_study.md]

Runs `jaxchute run` on the packaged default case (configs/paper.toml: 2000 particles, 2 mm /
3 mm glass beads, 0.1 kg/s) for every (angle, seed), `--jobs` of them at a time, one HDF5 file
per case in `--runs` (a case whose file exists with the same resolved config is not run again,
so an interrupted study resumes). Then writes a markdown report with

  * per angle: S (Eq. 5), S_w and the noise floors (mean S and S_w over shuffled species labels)
    as mean +- spread (standard deviation over seeds), particles exited and lost;
  * the paper's trend (its simulations: S falls as the angle rises) against jaxchute's: the
    change of each measure from the lowest to the highest angle, set against its spread;
  * LIGGGHTS's values at the angles of its reference runs (--reference, default tests/data: 30
    and 60 degrees, seed sets A and B), recomputed from its exit records with the same bins
    (experiments/tools/compare_liggghts.py);
  * the figures of `jaxchute plot` for all the runs (S vs angle with error bars, series, phi).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import h5py
import numpy as np

from experiments.common import RESULTS
from experiments.tools.compare_liggghts import REFERENCE, load_liggghts
from jaxchute.config import config_to_toml, load_config
from jaxchute.observables import by_angle
from jaxchute.results import load_results
from jaxchute.sweep import case_config

MEASURES = (
    ("S", "S (Eq. 5)"),
    ("S_w", "S_w"),
    ("noise_floor", "noise floor of S"),
    ("noise_floor_w", "noise floor of S_w"),
)


def _numbers(text, kind):
    return [kind(x) for x in text.split(",") if x.strip()]


def case_file(runs_dir, angle, seed):
    return Path(runs_dir) / f"paper_{angle:g}_s{seed}.h5"


def is_done(path, config, angle, seed):
    """True if `path` holds this case, run with the same resolved config, to its end."""
    if not path.exists():
        return False
    with h5py.File(path, "r") as f:
        g = f["runs/0000"].attrs
        same = g["config_toml"] == config_to_toml(case_config(config, angle, seed))
        return bool(same and g.get("completed", False))


def run_case(path, angle, seed, overrides):
    """`jaxchute run` of one case into `path`; returns (angle, seed, wall s, return code)."""
    cmd = [
        sys.executable,
        "-m",
        "jaxchute",
        "run",
        "--angle",
        f"{angle:g}",
        "--seed",
        str(seed),
        "--out",
        str(path),
    ] + [a for o in overrides for a in ("--set", o)]
    t0 = time.perf_counter()
    with open(path.with_suffix(".log"), "w") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    return angle, seed, time.perf_counter() - t0, rc


def _pm(mean, spread):
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.4f}" + ("" if math.isnan(spread) else f" +- {spread:.4f}")


def trend_rows(rows):
    """Per measure: value at the lowest and highest angle and whether it falls beyond the noise
    (the drop exceeds the two spreads added)."""
    lo, hi = rows[0], rows[-1]
    out = []
    for key, label in MEASURES[:2]:
        drop = lo[key] - hi[key]
        noise = np.nansum([lo[key + "_spread"], hi[key + "_spread"]])
        verdict = ("falls" if drop > noise else "rises" if -drop > noise else "no clear change") + (
            " (one seed: no spread)" if lo["n_seeds"] < 2 else ""
        )
        out.append(
            f"| {label} | {_pm(lo[key], lo[key + '_spread'])} | {_pm(hi[key], hi[key + '_spread'])} "
            f"| {drop:+.4f} | {noise:.4f} | {verdict} |"
        )
    return lo["angle_deg"], hi["angle_deg"], out


def report(results, config, args):
    rows = by_angle(results)
    lines = [
        "# The seed study: segregation vs chute angle",
        "",
        f"`python -m experiments.studies.paper_study --angles {args.angles} --seeds {args.seeds}"
        + "".join(f" --set {o}" for o in args.overrides)
        + "`",
        "",
        f"jaxchute {config.run.precision}, {config.insertion.n_particles} particles per case, "
        f"dt {config.run.dt:g} s, bins {config.analysis.bin_width:g} s; spread = standard deviation "
        f"over seeds; noise floor = mean over 200 random permutations of the species labels "
        f"among the same exits.",
        "",
        "| angle (deg) | seeds | exited | lost | S | S_w | noise floor S | noise floor S_w |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        runs = [r for r in results if float(r.angle_deg) == row["angle_deg"]]
        exited = np.mean([r.n_exited for r in runs])
        lost = np.mean([r.n_lost for r in runs])
        lines.append(
            f"| {row['angle_deg']:g} | {row['n_seeds']} | {exited:.1f} | {lost:.1f} | "
            + " | ".join(_pm(row[k], row[k + "_spread"]) for k, _ in MEASURES)
            + " |"
        )
    lo, hi, trend = trend_rows(rows)
    lines += [
        "",
        f"## Trend: from {lo:g} to {hi:g} degrees",
        "",
        "The paper's simulations: S falls as the angle rises. Here a measure 'falls' when its drop "
        "exceeds the sum of the two angles' spreads over seeds.",
        "",
        f"| measure | {lo:g} deg | {hi:g} deg | drop | spreads added | verdict |",
        "|---|---|---|---|---|---|",
        *trend,
    ]
    lines += [
        "",
        f"## Beside LIGGGHTS ({args.reference}, recomputed from its exit records)",
        "",
        "| angle (deg) | code | runs | S | S_w | noise floor S |",
        "|---|---|---|---|---|---|",
    ]
    phi_bar = results[0].extra_attrs.get("phi_bar", 0.7)
    for row in rows:
        try:
            lig = load_liggghts(args.reference, row["angle_deg"], config.analysis.bin_width, phi_bar)
        except FileNotFoundError:
            continue
        s = [r["q"]["S"][0] for r in lig]
        sw = [r["q"]["S_w"][0] for r in lig]
        nf = [r["noise_floor"] for r in lig]
        spread = lambda v: float(np.std(v, ddof=1)) if len(v) > 1 else math.nan
        lines.append(
            f"| {row['angle_deg']:g} | LIGGGHTS (sets {', '.join(r['set'] for r in lig)}) | {len(lig)} | "
            f"{_pm(np.mean(s), spread(s))} | {_pm(np.mean(sw), spread(sw))} | {_pm(np.mean(nf), spread(nf))} |"
        )
        lines.append(
            f"| {row['angle_deg']:g} | jaxchute | {row['n_seeds']} | {_pm(row['S'], row['S_spread'])} | "
            f"{_pm(row['S_w'], row['S_w_spread'])} | {_pm(row['noise_floor'], row['noise_floor_spread'])} |"
        )
    lines += [
        "",
        "## Runs",
        "",
        "Wall time: the run's own (`wall_time_s` in its file), taken with other jobs beside it "
        f"(this script runs {args.jobs} at a time): not a benchmark, see experiments/bench*.py.",
        "",
        "| angle | seed | exited | lost | S | S_w | wall s | message |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(results, key=lambda r: (r.angle_deg, r.seed)):
        wall = float(r.extra_attrs.get("wall_time_s", math.nan))
        lines.append(
            f"| {r.angle_deg:g} | {r.seed} | {r.n_exited} | {r.n_lost} | {r.segregation_intensity:.4f} | "
            f"{r.segregation_intensity_weighted:.4f} | {wall:.0f} | {r.message} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--angles", default="15,30,45,60")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--jobs", type=int, default=2, help="cases run at the same time (default 2)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V")
    p.add_argument("--runs", default="runs/paper_study", help="directory of the per-case HDF5 files")
    p.add_argument("--out", default=str(RESULTS / "paper_study.md"))
    p.add_argument("--figures", default=None, help="figure directory (default: beside --out)")
    p.add_argument("--reference", default=REFERENCE)
    args = p.parse_args(argv)
    angles, seeds = _numbers(args.angles, float), _numbers(args.seeds, int)
    config = load_config(None, args.overrides)
    os.makedirs(args.runs, exist_ok=True)

    todo = [(a, s) for a in angles for s in seeds if not is_done(case_file(args.runs, a, s), config, a, s)]
    print(
        f"{len(angles) * len(seeds) - len(todo)} cases already done, {len(todo)} to run, {args.jobs} at a time",
        file=sys.stderr,
        flush=True,
    )
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for a, s, wall, rc in pool.map(lambda c: run_case(case_file(args.runs, *c), *c, args.overrides), todo):
            print(
                f"angle {a:g} seed {s}: {'ok' if rc == 0 else f'FAILED (exit {rc})'} in {wall:.0f} s",
                file=sys.stderr,
                flush=True,
            )
            if rc != 0:
                print(f"see {case_file(args.runs, a, s).with_suffix('.log')}", file=sys.stderr)
                return 1

    files = [case_file(args.runs, a, s) for a in angles for s in seeds]
    results = [load_results(f).runs[0] for f in files]
    text = report(results, config, args)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    figures = args.figures or str(Path(args.out).with_suffix("")) + "_figures"
    subprocess.run(
        [sys.executable, "-m", "jaxchute", "plot", *map(str, files), "--out", figures],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    print(text)
    print(f"wrote {args.out} and the figures in {figures}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
