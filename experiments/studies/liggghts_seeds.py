"""LIGGGHTS's own seed spread on the exported deck: the quantities of
experiments/studies/mesh_vs_analytic.py (residence per species, exit speed, S, S_w), mean +-
standard error over LIGGGHTS seeds, to set beside jaxchute's analytic and mesh walls.

    python -m experiments.studies.liggghts_seeds [--angles 15] [--seeds 0,1,2,3] [--set K=V ...]
        [--jobs 1] [--runs runs/liggghts_seeds] [--out experiments/results/liggghts_seeds_15.md]

Each (angle, seed) is the packaged paper case with the overrides, exported (`liggghts.write_deck`:
its half-pipe and end as STL, LIGGGHTS's insert/stream inflow drawn by LIGGGHTS's own seed) and
run by LIGGGHTS 3.8 (experiments.common.run_liggghts; `--jobs` at a time: with more than one, the
CPU seconds each run records include those of the others that ended meanwhile), cached in --runs.
S and S_w as jaxchute computes them (observables, the 0.05 s bins), phi_bar the inflow's.
"""

from __future__ import annotations

import argparse
import math
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from experiments.common import ROOT, load_liggghts, run_liggghts, write_report
from experiments.studies.mesh_vs_analytic import QUANTITIES, mean_se
from experiments.tools.compare_liggghts import segregation


def per_run(d: dict, large: int, bin_width: float) -> dict:
    species, t = d["exit_species"], d["exit_time"]
    residence = t - d["exit_release"]
    s, s_w = segregation(t, d["exit_diameter"], species == large, bin_width, d["phi_bar"])
    return {
        "residence small (s)": float(np.mean(residence[species != large])),
        "residence large (s)": float(np.mean(residence[species == large])),
        "exit speed (m/s)": float(np.mean(np.linalg.norm(d["exit_velocity"], axis=-1))),
        "S": s,
        "S_w": s_w,
        "lost": d["n_lost"],
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--angles", default="15")
    p.add_argument("--seeds", default="0,1,2,3")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--runs", default=str(ROOT / "runs" / "liggghts_seeds"))
    p.add_argument("--out", default=str(ROOT / "experiments/results/liggghts_seeds_15.md"))
    a = p.parse_args(argv)
    from jaxchute.config import large_species_index, load_config

    cfg = load_config(None, a.set)
    angles = [float(x) for x in a.angles.split(",")]
    seeds = [int(x) for x in a.seeds.split(",")]
    runs = Path(a.runs)
    runs.mkdir(parents=True, exist_ok=True)
    cases = [(angle, s) for angle in angles for s in seeds]
    with ThreadPoolExecutor(a.jobs) as pool:
        outs = list(pool.map(lambda c: run_liggghts(cfg, c[0], c[1], runs), cases))
    large = large_species_index(cfg)
    rows = {c: per_run(load_liggghts(out, cfg), large, cfg.analysis.bin_width) for c, out in zip(cases, outs)}
    lines = [
        f"# LIGGGHTS's seed spread on the exported deck ({len(seeds)} seeds, {cfg.insertion.n_particles} particles)",
        "",
        f"`python -m experiments.studies.liggghts_seeds --angles {a.angles} --seeds {a.seeds}"
        + "".join(f" --set {s}" for s in a.set)
        + "`: LIGGGHTS 3.8, its own insert/stream inflow per seed. Mean +- standard error over the seeds.",
        "",
        "| angle | quantity | LIGGGHTS | per seed |",
        "| ---: | --- | ---: | --- |",
    ]
    for angle in angles:
        for q in (*QUANTITIES, "lost"):
            x = np.array([rows[(angle, s)][q] for s in seeds], float)
            m, se = mean_se(x)
            per = ", ".join(f"{v:.4g}" for v in x)
            lines.append(f"| {angle:g} | {q} | {m:.4g} +- {se:.2g} | {per} |")
    write_report(a.out, "\n".join(lines) + "\n")
    return 0 if all(math.isfinite(rows[c]["S"]) for c in cases) else 1


if __name__ == "__main__":
    main()
