"""The drum's speed against its radial segregation: a sweep over rpm as one vmapped program, and
`optimise` of the rpm with the smoothed estimator, on the same case (issue 27, part 5).

    python -m experiments.studies.drum_rpm [--runs runs/drum_rpm] [--rpm 10,25,40,60,80] [--seeds 0,1]
        [--n 300] [--turning 0.75] [--steps 2] [--pairs 2]

configs/drum.toml with --n beads poured in (0.5 s) and then turning for --turning s at each rpm:
the radial segregation index of the bed at the end (engine.collect: vessels.radial_segregation in
the drum's cross-section; > 0 where the fines gather in a core) per case. The sweep is ONE
vmapped program (sweep.run_variants: each case's rpm its traced mesh rates). Then
optimise.optimise_design moves the rpm (least |index|, fines in the core or outside: the speed
that mixes best within the time) from the middle of the bounds, `--steps` iterations of
`--pairs` antithetic pairs on seed 0, each iteration one vmapped program. Reports the sweep's
table (mean +- standard error over seeds), the sweep's slope of the mean |index| against rpm
(least squares) beside the estimator's derivative with its error at each iterate, and each
phase's simulations and CPU seconds.

Writes experiments/results/drum_rpm.md and drum_rpm.png; the runs are cached in --runs
(sweep.h5, design.h5: delete them to run again).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from experiments import common

KEY = "mesh_motion.rpm"
START = 0.5  # s: the drum turns once the beads have poured in and settled


def case(n: int, turning: float):
    from jaxchute.config import load_config

    sets = [f"insertion.n_particles={n}", f"run.t_end={START + turning}"]
    sets += [f"mesh_motion.{k}.start={START}" for k in (0, 1)]
    sets += ['optimise.objective="radial_segregation"']
    return load_config(common.ROOT / "configs" / "drum.toml", sets)


def sweep(cfg, rpms, seeds, path: Path):
    """The sweep's Results (cached in `path`), and its CPU seconds (NaN when read back)."""
    from jaxchute import parameters
    from jaxchute import sweep as sw
    from jaxchute.results import load_results, write_results

    if path.is_file():
        return load_results(path)[0], math.nan
    c0 = time.process_time()
    variants = [(parameters.config_at(cfg, {KEY: r}), s) for r in rpms for s in seeds]
    results = sw.run_variants(cfg, variants, progress=True, label="drum rpm sweep")
    cpu = time.process_time() - c0
    write_results(path, results, command="experiments.studies.drum_rpm sweep")
    return results, cpu


def design(cfg, bounds, steps, pairs, path: Path):
    """(the path's rows: rpm, J, dJ/d rpm, its error, simulations; CPU seconds), cached in `path`."""
    import dataclasses
    import json

    from jaxchute import optimise

    if path.is_file():
        rows = json.loads(path.read_text())
        return rows["rows"], rows["cpu_s"]
    cfg = dataclasses.replace(cfg, optimise=dataclasses.replace(cfg.optimise, n_perturbations=pairs))
    c0 = time.process_time()
    d = optimise.optimise_design(cfg, [KEY], {KEY: bounds}, {KEY: 0.5 * sum(bounds)}, steps, [0], progress=True)
    cpu = time.process_time() - c0
    per = d.n_simulations // max(len(d.path), 1)
    rows = [
        {
            "rpm": float(p[0]),
            "J": float(j),
            "gradient": float(g[0]),
            "error": float(d.scalars["error_objective"][k][0]),
            "simulations": per,
        }
        for k, (p, j, g) in enumerate(zip(d.path, d.objective, d.gradient))
    ]
    path.write_text(json.dumps({"rows": rows, "cpu_s": cpu, "final": d.final}, indent=1))
    return rows, cpu


def rpm_of(r) -> float:
    from jaxchute.results import run_config

    return abs(run_config(r.config_toml).mesh_motion[0].rpm)


def bed(res, key: str) -> float:
    """A run's bed scalar (engine.collect), in memory or read back."""
    return float({**res.extra_attrs, **res.attrs}.get(key, math.nan))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", default="runs/drum_rpm")
    p.add_argument("--rpm", default="10,25,40,60,80")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--n", type=int, default=300)
    p.add_argument("--turning", type=float, default=0.75)
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--pairs", type=int, default=2)
    a = p.parse_args(argv)
    from jaxchute import configure

    configure()
    runs = Path(a.runs)
    runs.mkdir(parents=True, exist_ok=True)
    rpms = [float(x) for x in a.rpm.split(",")]
    seeds = [int(x) for x in a.seeds.split(",")]
    cfg = case(a.n, a.turning)
    common.log(f"sweep: {len(rpms)} rpm x {len(seeds)} seeds")
    results, sweep_cpu = sweep(cfg, rpms, seeds, runs / "sweep.h5")
    by_rpm = {r: [] for r in rpms}
    repose = {r: [] for r in rpms}
    for res in results:
        by_rpm[rpm_of(res)].append(bed(res, "radial_segregation"))
        repose[rpm_of(res)].append(bed(res, "repose_angle_deg"))

    def mean_se(table):
        m = np.array([np.mean(table[r]) for r in rpms])
        e = np.array(
            [np.std(table[r], ddof=1) / math.sqrt(len(table[r])) if len(table[r]) > 1 else math.nan for r in rpms]
        )
        return m, e

    mean, se = mean_se(by_rpm)
    size, size_se = mean_se({r: np.abs(v) for r, v in by_rpm.items()})  # the objective: |index|
    slope = np.polyfit(rpms, size, 1)[0]
    wall = max(bed(res, "wall_time_s") for res in results)
    repose_slope = np.polyfit(rpms, [np.nanmean(repose[r]) for r in rpms], 1)[0]
    common.log("optimise")
    bounds = (min(rpms), max(rpms))
    rows, design_cpu = design(cfg, bounds, a.steps, a.pairs, runs / "design.json")

    head, dirty = common.git_state()
    lines = [
        "# The drum's speed against its radial segregation (issue 27, part 5)",
        "",
        f"`python -m experiments.studies.drum_rpm --rpm {a.rpm} --seeds {a.seeds} --n {a.n} --turning {a.turning} "
        f"--steps {a.steps} --pairs {a.pairs}` (commit {head}{' with changes' if dirty else ''}, "
        f"{time.strftime('%Y-%m-%d')}).",
        "",
        f"configs/drum.toml with {a.n} beads poured in, the drum turning from {START} s for {a.turning} s; the "
        "radial segregation index of the bed at the end (0: mixed, > 0: a core of fines). The sweep is one "
        "vmapped program over rpm x seeds; optimise moves the rpm with the smoothed estimator (seed 0).",
        "",
        "## The sweep",
        "",
        "| rpm | turns | radial index (mean +- SE) | per seed | its size (mean +- SE) | repose angle (deg) |",
        "| ---: | ---: | --- | --- | --- | --- |",
    ]
    for r, m, e, z, ze in zip(rpms, mean, se, size, size_se):
        seeds_txt = ", ".join(f"{x:.3f}" for x in by_rpm[r])
        lines.append(
            f"| {r:g} | {r / 60 * a.turning:.2f} | {m:.3f} +- {e:.3f} | {seeds_txt} | {z:.3f} +- {ze:.3f} | "
            f"{np.nanmean(repose[r]):.1f} |"
        )
    lines += [
        "",
        f"Least-squares slope against rpm of the mean size |index| (the objective): {slope:.5f} per rpm; of the "
        f"repose angle: {repose_slope:.3f} deg per rpm. Sweep: {len(results)} simulations, one vmapped batch, "
        + (f"{sweep_cpu:.0f} CPU s." if math.isfinite(sweep_cpu) else f"{wall:.0f} s wall (read back: no CPU s kept)."),
        "",
        "## optimise --params mesh_motion.rpm (smoothed estimator)",
        "",
        "| iteration | rpm | J = mean size | dJ/d rpm +- SE | the sweep's slope | simulations |",
        "| ---: | ---: | ---: | --- | ---: | ---: |",
    ]
    for k, row in enumerate(rows):
        lines.append(
            f"| {k + 1} | {row['rpm']:.2f} | {row['J']:.3f} | {row['gradient']:.5f} +- {row['error']:.5f} | "
            f"{slope:.5f} | {row['simulations']} |"
        )
    lines += ["", f"optimise: {sum(r['simulations'] for r in rows)} simulations, {design_cpu:.0f} CPU s.", ""]
    common.write_report(common.RESULTS / "drum_rpm.md", "\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, ax) = plt.subplots(1, 2, figsize=(11, 4))
    for r in rpms:
        left.plot([r] * len(by_rpm[r]), by_rpm[r], ".", color="0.6")
        ax.plot([r] * len(by_rpm[r]), np.abs(by_rpm[r]), ".", color="0.6")
    left.errorbar(rpms, mean, yerr=se, fmt="o-", capsize=3, label="sweep (mean +- SE over seeds)")
    left.axhline(0.0, color="k", lw=0.5)
    left.set(xlabel="drum speed (rpm)", ylabel="radial segregation index", title="the index (> 0: fines in the core)")
    left.legend(fontsize=8)
    ax.errorbar(rpms, size, yerr=size_se, fmt="o-", capsize=3, label="sweep (mean +- SE over seeds)")
    for row in rows:
        dx = 0.08 * (bounds[1] - bounds[0])
        ax.plot(
            [row["rpm"] - dx, row["rpm"] + dx], [row["J"] - row["gradient"] * dx, row["J"] + row["gradient"] * dx], "r-"
        )
        ax.plot(row["rpm"], row["J"], "rs")
    ax.plot([], [], "rs-", label="optimise iterates, estimated slope")
    ax.set_xlabel("drum speed (rpm)")
    ax.set_ylabel("|index| (the objective)")
    ax.set_title(f"{a.n} beads, {a.turning} s of turning: optimise's objective")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(common.RESULTS / "drum_rpm.png", dpi=120)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
