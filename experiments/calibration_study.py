"""Issue 16, part 1: recover known material parameters from jaxchute's own runs with
`jaxchute.calibrate`, against a gradient-free baseline (CMA-ES, the `cma` package) on the same
simulations, and say which parameters the chute's exits identify at which angle.

    python experiments/calibration_study.py [--particles 60] [--steps 10] [--seeds 0,1]

1. Identifiability: per (angle, parameter), the change of the mean exit time between the
   parameter's low and high value against its seed-to-seed standard error (3 seeds).
2. The derivative: the whole run's reverse-mode derivative of the objective (and of the mean
   exit time) against central differences of the same runs, on the dilute 60 degree case.
3. Recovery: for each case of FITS, the "observed" exits are one jaxchute run at the true value
   with a seed the fit never uses (OBSERVED_SEED), written to and read back from an exit CSV;
   calibrate starts from START and runs --steps iterations; CMA-ES (popsize 4 in one dimension,
   bounds [0, 1] in the same normalised coordinates, from the same start, each evaluation the same objective
   averaged over the same seeds, all of a generation one vmapped batch) runs until it has used
   as many simulations, and we count the simulations its mean needed to come as close to the
   true value as calibrate's fitted value did.

Writes experiments/results/calibration.md and calibration.png.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jaxchute

jaxchute.configure()

import numpy as np

from jaxchute import calibrate as cal
from jaxchute.config import load_config

RESULTS = ROOT / "experiments" / "results"
SMALL = ROOT / "configs" / "small.toml"
BASE = ['material.rolling_model="epsd2"', "run.t_end=0.4"]
OBSERVED_SEED = 100
# (name, angle, key, true value, start): the sliding angle for the wall friction, the rolling
# angle for the rolling resistance (mu > 2/7 tan 30 = 0.165: the beads roll, and friction drops out)
FITS = [
    ("wall friction, 60 deg (sliding)", 60.0, "wall.friction", 0.3, 0.7),
    ("wall rolling resistance, 30 deg (rolling)", 30.0, "wall.rolling_friction", 0.05, 0.2),
    ("restitution, 60 deg", 60.0, "material.restitution", 0.6, 0.9),
]
SCAN = {  # the low and high values of the identifiability scan
    "material.friction": (0.1, 0.6),
    "material.restitution": (0.5, 0.95),
    "wall.friction": (0.1, 0.6),
    "wall.rolling_friction": (0.0, 0.1),
}


def case_config(n_particles, angle, extra=()):
    return load_config(SMALL, [*BASE, f"insertion.n_particles={n_particles}", f"chute.angle_deg={angle}", *extra])


def identifiability(n_particles, seeds=(0, 1, 2)):
    """Rows (angle, key, d mean exit time (ms), its SE (ms), ratio)."""
    rows = []
    for angle in (30.0, 60.0):
        cfg = case_config(n_particles, angle)
        base = {k: cal.config_values(cfg, [k])[0] for k in SCAN}
        points, case_seeds, labels = [], [], []
        for k, (lo, hi) in SCAN.items():
            for v in (lo, hi):
                for s in seeds:
                    points.append([v if kk == k else base[kk] for kk in SCAN])
                    case_seeds.append(s)
                    labels.append((k, v, s))
        runs = cal.run_points(cfg, list(SCAN), points, case_seeds)
        means = {lab: float(np.mean(r.exit_time)) for lab, r in zip(labels, runs)}
        for k, (lo, hi) in SCAN.items():
            diff = np.array([means[(k, hi, s)] - means[(k, lo, s)] for s in seeds])
            d, se = diff.mean() * 1e3, diff.std(ddof=1) / math.sqrt(len(seeds)) * 1e3
            rows.append((angle, k, lo, hi, d, se, abs(d) / se if se > 0 else math.inf))
    return rows


def derivative_check(n_particles):
    """AD against central differences of the objective on the 60 deg case (float64)."""
    rows = []
    for n, extra in ((n_particles, ()), (10, ("insertion.mass_rate=0.002", "run.t_end=0.6"))):
        cfg = case_config(n, 60.0, ('run.precision="float64"', *extra))
        truth = cal.run_points(cfg, ["wall.friction"], [[0.3]], [OBSERVED_SEED])[0]
        observed = cal.Observed(truth.exit_time, truth.species)
        ((value, grad),) = cal.exact_gradients(cfg, observed, ["wall.friction"], [0.4], [0])
        cds = []
        for h in (1e-3, 1e-4, 1e-5):
            runs = cal.run_points(cfg, ["wall.friction"], [[0.4 + h], [0.4 - h]], [0, 0])
            f = [cal.run_distance(r, cfg, observed) for r in runs]
            cds.append((f[0] - f[1]) / (2 * h))
        rows.append((n, float(grad[0]), *cds))
    return rows


def cma_baseline(cfg, observed, key, bounds, seeds, budget, truth, target_error, start, rng_seed=1):
    """CMA-ES on the normalised value from calibrate's start, step size a quarter of the range;
    returns (the mean's error after each generation, sims after each generation, the sims at
    which the error first reached target)."""
    import cma

    lo, hi = bounds[key]
    x0 = [(start - lo) / (hi - lo)]
    es = cma.CMAEvolutionStrategy(x0, 0.25, {"bounds": [0.0, 1.0], "popsize": 4, "seed": rng_seed, "verbose": -9})
    used, errors, counts = 0, [], []
    while used < budget:
        us = es.ask()
        points = [[lo + float(u[0]) * (hi - lo)] for u in us for _ in seeds]
        runs = cal.run_points(cfg, [key], points, [s for _ in us for s in seeds])
        f = np.array([cal.run_distance(r, cfg, observed) for r in runs]).reshape(len(us), len(seeds)).mean(axis=1)
        es.tell(us, list(f))
        used += len(runs)
        errors.append(abs(lo + float(es.mean[0]) * (hi - lo) - truth))
        counts.append(used)
    reached = next((c for c, e in zip(counts, errors) if e <= target_error), None)
    return errors, counts, reached


# The LIGGGHTS case: the wall friction of the exported deck is drawn here and written to a file
# the fit never reads; the report shows it only after the fit.
LIGGGHTS_DRAW = (20261218, 0.15, 0.45)  # seed, range of the drawn wall friction
LIGGGHTS_ANGLE = 60.0


def liggghts_fit(args, seeds):
    """Calibrate wall.friction against a LIGGGHTS run of the exported deck at a drawn value."""
    sys.path.insert(0, str(ROOT / "experiments"))
    from liggghts_crosscheck import run_liggghts

    from jaxchute.liggghts import read_exits

    rng = np.random.default_rng(LIGGGHTS_DRAW[0])
    hidden = float(np.round(rng.uniform(*LIGGGHTS_DRAW[1:]), 3))
    runs = RESULTS / "calibration_runs" / "liggghts"
    runs.mkdir(parents=True, exist_ok=True)
    (runs / "hidden_wall_friction.txt").write_text(f"{hidden!r}\n")
    cfg = case_config(args.particles, LIGGGHTS_ANGLE)
    deck_cfg = cal.with_values(cfg, {"wall.friction": hidden})
    t0 = time.perf_counter()
    out = run_liggghts(deck_cfg, LIGGGHTS_ANGLE, OBSERVED_SEED, runs)
    lig_wall = time.perf_counter() - t0
    exits = read_exits(out)
    csv_path = cal.write_exits(runs / "exit_liggghts.csv", exits["time"], exits["id"], exits["diameter"])
    observed = cal.read_observed(cfg, csv_path)
    start = 0.7
    fit = cal.calibrate(cfg, observed, ["wall.friction"], None, args.steps, seeds, init=[start], progress=True)
    truth = float((runs / "hidden_wall_friction.txt").read_text())  # read back only now
    return dict(
        name=f"wall friction, {LIGGGHTS_ANGLE:g} deg, LIGGGHTS deck",
        key="wall.friction",
        truth=truth,
        start=start,
        fit=fit,
        error=abs(fit.values[0] - truth),
        liggghts_wall=lig_wall,
        n_exits=len(exits["time"]),
    )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--particles", type=int, default=60)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--skip-scan", action="store_true")
    p.add_argument("--liggghts-only", action="store_true", help="only the LIGGGHTS case; appended to the report")
    args = p.parse_args(argv)
    if args.liggghts_only:
        seeds = [int(s) for s in args.seeds.split(",")]
        f = liggghts_fit(args, seeds)
        fit = f["fit"]
        L = [
            "",
            "## Against LIGGGHTS",
            "",
            f"`python experiments/calibration_study.py --liggghts-only --particles {args.particles} --steps "
            f"{args.steps} --seeds {args.seeds}`: the deck of the {LIGGGHTS_ANGLE:g} deg case exported "
            "(`liggghts.write_deck`, as experiments/liggghts_crosscheck.py) with a wall friction drawn by the "
            f"script (uniform in [{LIGGGHTS_DRAW[1]}, {LIGGGHTS_DRAW[2]}], written to a file the fit does not "
            f"read), run by LIGGGHTS 3.8 ({f['liggghts_wall']:.0f} s, {f['n_exits']} exits, seed "
            f"{OBSERVED_SEED}); calibrate fits jaxchute's wall.friction to its exits (own inflow, seeds "
            f"{args.seeds}).",
            "",
            "| case | parameter | drawn (hidden) | start | fitted +- SE | error | simulations |",
            "| --- | --- | --- | --- | --- | --- | --- |",
            f"| {f['name']} | `{f['key']}` | {f['truth']:g} | {f['start']:g} | {fit.values[0]:.4f} +- "
            f"{fit.errors[0]:.4f} | {f['error']:.4f} | {fit.n_simulations} |",
            "",
        ]
        with open(RESULTS / "calibration.md", "a", encoding="utf-8") as fh:
            fh.write("\n".join(L))
        return
    seeds = [int(s) for s in args.seeds.split(",")]
    t_start = time.perf_counter()
    cache = RESULTS / "calibration_runs" / f"scan_{args.particles}.json"  # the slow part, kept between runs
    if args.skip_scan:
        scan, check = [], []
    elif cache.is_file():
        scan, check = json.loads(cache.read_text())
    else:
        scan = identifiability(args.particles)
        print("scan done", time.perf_counter() - t_start, file=sys.stderr, flush=True)
        check = derivative_check(args.particles)
        print("derivative check done", time.perf_counter() - t_start, file=sys.stderr, flush=True)
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps([scan, check]))
    fits = []
    for name, angle, key, truth, start in FITS:
        cfg = case_config(args.particles, angle, ())
        obs_run = cal.run_points(cfg, [key], [[truth]], [OBSERVED_SEED])[0]
        csv_path = RESULTS / "calibration_runs" / f"exit_{key.replace('.', '_')}_{angle:g}.csv"
        csv_path.parent.mkdir(parents=True, exist_ok=True)
        r = obs_run.results
        cal.write_exits(csv_path, np.asarray(r.exit_time), np.arange(r.n_exited), np.asarray(r.exit_diameter))
        observed = cal.read_observed(cfg, csv_path)
        t0 = time.perf_counter()
        fit = cal.calibrate(cfg, observed, [key], None, args.steps, seeds, init=[start], progress=True)
        wall = time.perf_counter() - t0
        error = abs(fit.values[0] - truth)
        errors, counts, reached = cma_baseline(
            cfg, observed, key, fit.bounds, seeds, fit.n_simulations, truth, error, start
        )
        fits.append(
            dict(
                name=name,
                key=key,
                truth=truth,
                start=start,
                fit=fit,
                wall=wall,
                error=error,
                cma_errors=errors,
                cma_counts=counts,
                cma_reached=reached,
                csv=csv_path,
            )
        )
        print(
            f"{name}: {fit.values[0]:.4f} +- {fit.errors[0]:.4f} (true {truth}), {fit.n_simulations} sims; "
            f"CMA-ES reached {reached}",
            file=sys.stderr,
            flush=True,
        )
    write_report(scan, check, fits, args, time.perf_counter() - t_start)


def write_report(scan, check, fits, args, wall):
    L = [
        "# Calibration: recovering known material parameters from jaxchute's own runs",
        "",
        "Generated by `python experiments/calibration_study.py "
        f"--particles {args.particles} --steps {args.steps} --seeds {args.seeds}` "
        f"({wall / 60:.0f} min on 2 shared CPU cores). The case: configs/small.toml (0.2 m of chute), "
        f"{args.particles} particles, `{'`, `'.join(BASE)}`.",
        "",
    ]
    if scan:
        L += [
            "## Which parameters the exits identify",
            "",
            "Change of the mean exit time from the low to the high value (others at small.toml's), "
            "3 seeds (common seeds), against its standard error:",
            "",
            "| angle | parameter | low -> high | d mean exit time (ms) | SE (ms) | |d| / SE |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        L += [
            f"| {a:g} | `{k}` | {lo:g} -> {hi:g} | {d:+.2f} | {se:.2f} | {r:.1f} |" for a, k, lo, hi, d, se, r in scan
        ]
        L += [""]
    if check:
        L += [
            "## Exact derivatives against central differences (60 deg, float64)",
            "",
            "d objective / d wall.friction at 0.4 against exits observed at 0.3: the whole run's "
            "reverse-mode derivative (`calibrate.exact_gradients`) and central differences of the same runs:",
            "",
            "| particles | AD | CD h = 1e-3 | CD h = 1e-4 | CD h = 1e-5 |",
            "| --- | --- | --- | --- | --- |",
        ]
        L += [f"| {n} | {g:.4g} | {a:.4g} | {b:.4g} | {c:.4g} |" for n, g, a, b, c in check]
        L += [""]
    L += [
        "## Recovery",
        "",
        "Observed: one run at the true value with seed "
        f"{OBSERVED_SEED} (not among the fit's seeds {args.seeds}), via an exit CSV. calibrate: projected Adam, "
        f"{args.steps} iterations, smoothed estimator (per seed 1 + 2 x 2 runs). CMA-ES: `cma` 4.5.0, "
        "popsize 4, same objective and seeds, as many simulations; 'CMA-ES to the same error' counts the "
        "simulations after which the CMA-ES mean first lay as close to the true value as calibrate's fit.",
        "",
        "| case | parameter | true | start | fitted +- SE | error | simulations "
        "| CMA-ES simulations to the same error | CMA-ES error at the same budget |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for f in fits:
        fit = f["fit"]
        reached = f["cma_reached"] if f["cma_reached"] is not None else f"not within {f['cma_counts'][-1]}"
        L.append(
            f"| {f['name']} | `{f['key']}` | {f['truth']:g} | {f['start']:g} | {fit.values[0]:.4f} +- "
            f"{fit.errors[0]:.4f} | {f['error']:.4f} | {fit.n_simulations} | {reached} | {f['cma_errors'][-1]:.4f} |"
        )
    L += [""]
    (RESULTS / "calibration.md").write_text("\n".join(L) + "\n", encoding="utf-8")
    figure(fits)


def figure(fits):
    from jaxchute.plots import _new_figure, _save

    fig, axes = _new_figure(1, len(fits), size=(4.2 * len(fits), 3.8))
    for ax, f in zip(axes[0], fits):
        fit = f["fit"]
        ax.plot(fit.simulations, np.abs(fit.path[:, 0] - f["truth"]), "o-", label="calibrate (Adam, smoothed)")
        ax.plot(f["cma_counts"], f["cma_errors"], "s-", label="CMA-ES mean")
        ax.set(yscale="log", xlabel="simulations", ylabel=f"|{f['key']} - true|", title=f["name"])
    axes[0, 0].legend(fontsize=8)
    _save(fig, RESULTS, "calibration.png", [])


if __name__ == "__main__":
    main()
