"""Issue 16, part 1: recover known material parameters from jaxchute's own runs with
`jaxchute.calibrate`, against a gradient-free baseline (CMA-ES, the `cma` package) on the same
simulations, and say which parameters the chute's exits identify at which angle.

    python -m experiments.studies.calibration_study [--particles 60] [--steps 10] [--seeds 0,1] [--no-liggghts]

1. Identifiability: per (angle, parameter), the change of the mean exit time between the
   parameter's low and high value against its seed-to-seed standard error (3 seeds).
2. The derivative: the whole run's reverse-mode derivative of the objective (and of the mean
   exit time) against central differences of the same runs, at 60 degrees with 60 particles and
   with 10 dilute beads.
3. Recovery: for each case of FITS, the "observed" exits are one jaxchute run at the true value
   with a seed the fit never uses (OBSERVED_SEED), written to and read back from an exit CSV;
   calibrate starts from START and runs --steps iterations; CMA-ES (popsize 4 in one dimension,
   bounds [0, 1] in the same normalised coordinates, from the same start, each evaluation the same objective
   averaged over the same seeds, all of a generation one vmapped batch) runs until it has used
   as many simulations, and we count the simulations its mean needed to come as close to the
   true value as calibrate's fitted value did.
4. Against LIGGGHTS: the 60 degree case's deck exported with a wall friction the script draws
   and keeps in a file the fit does not read, run by LIGGGHTS 3.8 (as
   experiments/tools/liggghts_crosscheck.py runs decks); calibrate fits jaxchute's wall friction to
   LIGGGHTS's exits.

Writes experiments/results/calibration.md and calibration.png.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jaxchute

jaxchute.configure()

import numpy as np

from experiments.common import RESULTS, ROOT
from jaxchute import calibrate as cal
from jaxchute.config import load_config

RUNS = RESULTS / "calibration_runs"
SMALL = ROOT / "configs" / "small.toml"
BASE = ['material.rolling_model="epsd2"', "run.t_end=0.4"]
OBSERVED_SEED = 100
SE_CHECK_SEEDS = (101, 102, 103)  # more observations of the first case: the scatter of the fits against their SE
# (name, angle, key, true value, start, bounds or None for calibrate's): the sliding angle for
# the wall friction, the rolling angle for the rolling resistance (mu > 2/7 tan 30 = 0.165: the
# beads roll, and friction drops out). A bead at 30 deg rolls against mu_r only while that is
# slower than sliding at the wall friction 0.3: 5/7 (sin - mu_r cos) < sin - 0.3 cos, i.e.
# mu_r < 0.19 (estimated for a sphere, not measured); above it the exits do not depend on mu_r (a
# plateau), so the second case, started at 0.2, shows the plateau; from 0.15 within (0, 0.18) the
# fit went up as well (a first try), so the third bounds mu_r to (0, 0.1), where the scan sees it.
FITS = [
    ("wall friction, 60 deg (sliding)", 60.0, "wall.friction", 0.3, 0.7, None),
    ("wall rolling resistance, 30 deg, from the plateau", 30.0, "wall.rolling_friction", 0.05, 0.2, None),
    ("wall rolling resistance, 30 deg (rolling)", 30.0, "wall.rolling_friction", 0.05, 0.1, (0.0, 0.1)),
    ("restitution, 60 deg", 60.0, "material.restitution", 0.6, 0.9, None),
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
    # maxstd_boundrange: cma 4.5.0's cap on the step (a third of the bounds' range) raises "not yet
    # initialized (dimension needed)" in one dimension, so it is off; the start step is a quarter
    options = {"bounds": [0.0, 1.0], "popsize": 4, "seed": rng_seed, "verbose": -9, "maxstd_boundrange": math.inf}
    es = cma.CMAEvolutionStrategy(x0, 0.25, options)
    used, errors, counts = 0, [], []
    while used < budget:
        us = es.ask()
        points = [[lo + float(u[0]) * (hi - lo)] for u in us for _ in seeds]
        runs = cal.run_points(cfg, [key], points, [s for _ in us for s in seeds])
        f = np.array([cal.run_distance(r, cfg, observed) for r in runs]).reshape(len(us), len(seeds)).mean(axis=1)
        es.tell(us, list(f))
        used += len(runs)
        # xfavorite: the distribution's mean mapped into the bounds (es.mean is the unbounded one)
        errors.append(abs(lo + float(es.result.xfavorite[0]) * (hi - lo) - truth))
        counts.append(used)
    reached = next((c for c, e in zip(counts, errors) if e <= target_error), None)
    return {"cma_errors": errors, "cma_counts": counts, "cma_reached": reached}


# The LIGGGHTS case: the wall friction of the exported deck is drawn here and written to a file
# the fit never reads; the report shows it only after the fit.
LIGGGHTS_DRAW = (20261218, 0.15, 0.45)  # seed, range of the drawn wall friction
LIGGGHTS_ANGLE = 60.0


def liggghts_fit(args, seeds):
    """Calibrate wall.friction against a LIGGGHTS run of the exported deck at a drawn value."""
    from experiments.common import run_liggghts
    from jaxchute.liggghts import read_exits

    rng = np.random.default_rng(LIGGGHTS_DRAW[0])
    hidden = float(np.round(rng.uniform(*LIGGGHTS_DRAW[1:]), 3))
    runs = RUNS / "liggghts"
    runs.mkdir(parents=True, exist_ok=True)
    (runs / "hidden_wall_friction.txt").write_text(f"{hidden!r}\n")
    cfg = case_config(args.particles, LIGGGHTS_ANGLE)
    deck_cfg = cal.with_values(cfg, {"wall.friction": hidden})
    t0 = time.perf_counter()
    out = run_liggghts(deck_cfg, LIGGGHTS_ANGLE, OBSERVED_SEED, runs)
    lig_wall = json.loads((runs / f"liggghts_a{LIGGGHTS_ANGLE:g}_s{OBSERVED_SEED}.json").read_text())["wall_s"]
    exits = read_exits(out)
    csv_path = cal.write_exits(runs / "exit_liggghts.csv", exits["time"], exits["id"], exits["diameter"])
    observed = cal.read_observed(cfg, csv_path)
    start = 0.7
    t0 = time.perf_counter()
    fit = cal.calibrate(cfg, observed, ["wall.friction"], None, args.steps, seeds, init=[start], progress=True)
    truth = float((runs / "hidden_wall_friction.txt").read_text())  # read back only now
    return dict(
        name=f"wall friction, {LIGGGHTS_ANGLE:g} deg, LIGGGHTS deck",
        key="wall.friction",
        truth=truth,
        start=start,
        **fit_record(fit),
        wall=time.perf_counter() - t0,
        error=abs(float(fit.values[0]) - truth),
        liggghts_wall=lig_wall,
        n_exits=len(exits["time"]),
    )


def fit_record(fit) -> dict:
    """What the report needs of a calibrate.Fit, as JSON-able lists."""
    return {
        "values": [float(v) for v in fit.values],
        "errors": [float(e) for e in fit.errors],
        "path": fit.path[:, 0].tolist(),
        "simulations": [int(n) for n in fit.simulations],
        "objective": [float(j) for j in fit.objective],
        "n_simulations": int(fit.n_simulations),
    }


def recovery(args, seeds, name, angle, key, truth, start, bounds=None, observed_seed=OBSERVED_SEED, baseline=True):
    """calibrate against a jaxchute run at `truth` (seed `observed_seed`) within `bounds` (None:
    calibrate's), then (`baseline`) CMA-ES on as many runs; each part cached."""
    cfg = case_config(args.particles, angle, ())
    tag = f"{key}_{angle:g}_{args.particles}p_{args.steps}steps_seeds{args.seeds.replace(',', '-')}_obs{observed_seed}"
    tag += f"_bounds{bounds[0]:g}-{bounds[1]:g}" if bounds else ""
    bounds = cal.check_parameters(cfg, [key], {key: bounds} if bounds else None)

    def observed():
        obs_run = cal.run_points(cfg, [key], [[truth]], [observed_seed])[0]
        csv_path = RUNS / f"exit_{key.replace('.', '_')}_{angle:g}_s{observed_seed}.csv"
        if not csv_path.is_file():
            r = obs_run.results
            cal.write_exits(csv_path, np.asarray(r.exit_time), np.arange(r.n_exited), np.asarray(r.exit_diameter))
        return cal.read_observed(cfg, csv_path)

    def fit():
        t0 = time.perf_counter()
        found = cal.calibrate(cfg, observed(), [key], bounds, args.steps, seeds, init=[start], progress=True)
        return {**fit_record(found), "wall": time.perf_counter() - t0}

    out = dict(name=name, key=key, truth=truth, start=start, **cached(RUNS / f"calibrate_{tag}.json", fit))
    out["error"] = abs(out["values"][0] - truth)
    out["bounds"] = list(bounds[key])
    if baseline:
        out.update(
            cached(
                RUNS / f"cma_{tag}.json",
                lambda: cma_baseline(
                    cfg, observed(), key, bounds, seeds, out["n_simulations"], truth, out["error"], start
                ),
            )
        )
    return out


def cached(path: Path, compute):
    """The JSON at `path`, or compute() written there: each part of the study is kept between runs
    (delete experiments/results/calibration_runs/ to redo them)."""
    if path.is_file():
        return json.loads(path.read_text())
    value = compute()
    path.write_text(json.dumps(value))
    return value


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--particles", type=int, default=60)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--no-liggghts", action="store_true", help="leave out the fit to a LIGGGHTS run")
    args = p.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    RUNS.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    tag = f"{args.particles}p_{args.steps}steps_seeds{'-'.join(map(str, seeds))}"
    scan, check = cached(
        RUNS / f"scan_{args.particles}.json",
        lambda: [identifiability(args.particles), derivative_check(args.particles)],
    )
    mean_check = cached(RUNS / "mean_exit_check.json", mean_exit_time_check)
    fits = [recovery(args, seeds, *case) for case in FITS]
    lig = None if args.no_liggghts else cached(RUNS / f"liggghts_{tag}.json", lambda: liggghts_fit(args, seeds))
    # is the SE the scatter? the first case against observations of other seeds
    repeats = [fits[0]] + [recovery(args, seeds, *FITS[0], observed_seed=s, baseline=False) for s in SE_CHECK_SEEDS]
    write_report(scan, check, mean_check, fits, lig, repeats, args, time.perf_counter() - t_start)


def mean_exit_time_check():
    """The whole run's reverse-mode derivative of the mean exit time (censored at t_end) of 10
    dilute beads at 60 deg in wall.friction at 0.4, against central differences of the rollout."""
    import jax.numpy as jnp

    from jaxchute import gradients
    from jaxchute.insertion import make_inflow
    from jaxchute.model import build
    from jaxchute.state import EXITED

    cfg = case_config(10, 60.0, ('run.precision="float64"', "insertion.mass_rate=0.002", "run.t_end=0.6"))
    cfg = cal.with_values(cfg, {"wall.friction": 0.4})
    model, params = build(cfg), gradients.params_of(cfg, 60.0)
    n_total = math.ceil(cfg.run.t_end / cfg.run.dt - 1e-9)
    begin = gradients.start(model, make_inflow(cfg, seed=0), params, cal.EXACT_START_STEPS)
    mean_time = lambda final, particles: jnp.mean(jnp.where(final.status == EXITED, final.exit_time, cfg.run.t_end))  # noqa: E731
    f = gradients.scalar_of_run(
        model, begin, n_total - cal.EXACT_START_STEPS, mean_time, checkpoint_every=cal.EXACT_CHECKPOINT
    )
    _, grads = gradients.reverse(f)(params, begin.state, begin.nbrs)
    value = gradients.value(f)
    rows = []
    for h in (1e-3, 1e-4, 1e-5, 1e-6):
        plus = float(value(params._replace(wall_friction=params.wall_friction + h), begin.state, begin.nbrs))
        minus = float(value(params._replace(wall_friction=params.wall_friction - h), begin.state, begin.nbrs))
        rows.append((h, (plus - minus) / (2 * h)))
    return {"ad": float(grads.wall_friction), "cd": rows}


NOTES_BEGIN = "<!-- findings: kept on regeneration -->"
NOTES_END = "<!-- end of findings -->"


def write_report(scan, check, mean_check, fits, lig, repeats, args, wall):
    L = [
        "# Calibration: recovering known material parameters",
        "",
        "Generated by `python -m experiments.studies.calibration_study "
        f"--particles {args.particles} --steps {args.steps} --seeds {args.seeds}` "
        f"(each part kept in experiments/results/calibration_runs/; this pass {wall / 60:.0f} min on 2 shared "
        f"CPU cores). The case: configs/small.toml (0.2 m of chute), {args.particles} particles, "
        f"`{'`, `'.join(BASE)}` (rolling resistance 0 unless fitted).",
        "",
        "## Which parameters the exits identify",
        "",
        "Change of the mean exit time from the low to the high value (the other parameters at small.toml's: "
        "friction and restitution 0.3 and 0.9), 3 seeds, each seed at both values, against its standard error:",
        "",
        "| angle | parameter | low -> high | d mean exit time (ms) | SE (ms) | abs(d) / SE |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    L += [f"| {a:g} | `{k}` | {lo:g} -> {hi:g} | {d:+.2f} | {se:.2f} | {r:.1f} |" for a, k, lo, hi, d, se, r in scan]
    L += [
        "",
        "## Exact derivatives against central differences (60 deg, float64)",
        "",
        "d objective / d wall.friction at 0.4 against exits observed at 0.3 (seed 100): the whole run's "
        "reverse-mode derivative (`calibrate.exact_gradients`) and central differences of the same runs "
        "(seed 0); 10 particles: `insertion.mass_rate=0.002`, `run.t_end=0.6`, a few beads per packet:",
        "",
        "| particles | AD | CD h = 1e-3 | CD h = 1e-4 | CD h = 1e-5 |",
        "| --- | --- | --- | --- | --- |",
    ]
    L += [f"| {n} | {g:.4g} | {a:.4g} | {b:.4g} | {c:.4g} |" for n, g, a, b, c in check]
    cds = ", ".join(f"{cd:.5g} (h = {h:g})" for h, cd in mean_check["cd"])
    L += [
        "",
        f"The mean exit time of the 10 beads alone: AD {mean_check['ad']:.5g} s per unit friction, central "
        f"differences {cds}.",
        "",
        "## Recovery from jaxchute's own runs",
        "",
        "Observed: one run at the true value with seed "
        f"{OBSERVED_SEED} (not among the fit's seeds {args.seeds}), through an exit CSV. calibrate: projected Adam, "
        f"{args.steps} iterations, smoothed estimator (per seed 1 + 2 x 2 runs a iteration). CMA-ES: `cma` 4.5.0, "
        "popsize 4, the same objective (mean over the same seeds), start and bounds, as many simulations; "
        "'CMA-ES to the same error' counts the simulations after which the CMA-ES mean first lay as close to "
        "the true value as calibrate's fit.",
        "",
        "| case | parameter | bounds | true | start | fitted +- SE | error | simulations "
        "| CMA-ES simulations to the same error | CMA-ES error at the same budget |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for f in fits:
        reached = f["cma_reached"] if f["cma_reached"] is not None else f"not within {f['cma_counts'][-1]}"
        L.append(
            f"| {f['name']} | `{f['key']}` | {f['bounds'][0]:g}, {f['bounds'][1]:g} | {f['truth']:g} | "
            f"{f['start']:g} | {f['values'][0]:.4f} +- "
            f"{f['errors'][0]:.4f} | {f['error']:.4f} | {f['n_simulations']} | {reached} | {f['cma_errors'][-1]:.4f} |"
        )
    L += [
        "",
        "Where calibrate's error lies well inside its SE it is partly luck; the simulations each method "
        "needed to first come within calibrate's SE of the true value:",
        "",
        "| case | SE | calibrate | CMA-ES |",
        "| --- | --- | --- | --- |",
    ]
    for f in fits:
        se = f["errors"][0]
        a = first_within(f["simulations"], np.abs(np.array(f["path"]) - f["truth"]), se)
        b = first_within(f["cma_counts"], f["cma_errors"], se)
        L.append(f"| {f['name']} | {se:.4f} | {a or 'not reached'} | {b or 'not reached'} |")
    fitted = np.array([r["values"][0] for r in repeats])
    L += [
        "",
        f"The standard error against the scatter: {fits[0]['name']} fitted to observations of seeds "
        f"{OBSERVED_SEED}, {', '.join(map(str, SE_CHECK_SEEDS))} (the same fit seeds {args.seeds}):",
        "",
        "| observed seed | fitted +- SE |",
        "| --- | --- |",
    ]
    L += [
        f"| {s} | {r['values'][0]:.4f} +- {r['errors'][0]:.4f} |"
        for s, r in zip((OBSERVED_SEED, *SE_CHECK_SEEDS), repeats)
    ]
    L += [
        "",
        f"Standard deviation of the {len(fitted)} fitted values {np.std(fitted, ddof=1):.4f}, mean of their "
        f"distances from the true {fits[0]['truth']:g}: {np.mean(np.abs(fitted - fits[0]['truth'])):.4f}; "
        f"mean SE {np.nanmean([r['errors'][0] for r in repeats]):.4f}.",
    ]
    if lig is not None:
        L += [
            "",
            "## Against LIGGGHTS",
            "",
            f"The deck of the {LIGGGHTS_ANGLE:g} deg case exported (`liggghts.write_deck`, run as "
            "experiments/tools/liggghts_crosscheck.py runs it) with a wall friction drawn by the script (uniform in "
            f"[{LIGGGHTS_DRAW[1]}, {LIGGGHTS_DRAW[2]}], written to a file the fit does not read), run by LIGGGHTS "
            f"3.8 ({lig['liggghts_wall']:.0f} s, {lig['n_exits']} exits, its seed {OBSERVED_SEED}); calibrate fits "
            f"jaxchute's wall.friction to its exits (jaxchute's own inflow, seeds {args.seeds}).",
            "",
            "| case | parameter | drawn (hidden while fitting) | start | fitted +- SE | error | simulations |",
            "| --- | --- | --- | --- | --- | --- | --- |",
            f"| {lig['name']} | `{lig['key']}` | {lig['truth']:g} | {lig['start']:g} | {lig['values'][0]:.4f} +- "
            f"{lig['errors'][0]:.4f} | {lig['error']:.4f} | {lig['n_simulations']} |",
        ]
    L += ["", "![calibration](calibration.png)", ""]
    report = RESULTS / "calibration.md"
    notes = [NOTES_BEGIN, "(findings: written by hand, kept when the report is regenerated)", NOTES_END]
    if report.is_file() and NOTES_BEGIN in (old := report.read_text(encoding="utf-8")):
        notes = [old[old.index(NOTES_BEGIN) : old.index(NOTES_END) + len(NOTES_END)]]
    report.write_text("\n".join(L[:2] + notes + [""] + L[2:]) + "\n", encoding="utf-8")
    figure(fits + ([lig] if lig else []))


def first_within(counts, errors, tolerance):
    """The simulations after which the error first lay within `tolerance` (None: never)."""
    if not math.isfinite(tolerance):
        return None
    return next((int(c) for c, e in zip(counts, errors) if e <= tolerance), None)


def figure(fits):
    from jaxchute.plots import _new_figure, _save

    fig, axes = _new_figure(1, len(fits), size=(4.2 * len(fits), 3.8))
    for ax, f in zip(axes[0], fits):
        ax.plot(f["simulations"], np.abs(np.array(f["path"]) - f["truth"]), "o-", label="calibrate (Adam, smoothed)")
        if "cma_counts" in f:
            ax.plot(f["cma_counts"], f["cma_errors"], "s-", label="CMA-ES mean")
        ax.axhline(f["errors"][0], ls="--", lw=1, color="k", label="calibrate's SE")
        ax.set(yscale="log", xlabel="simulations", ylabel=f"|{f['key']} - true|", title=f["name"])
        ax.title.set_fontsize(9)
    axes[0, 0].legend(fontsize=8)
    _save(fig, RESULTS, "calibration.png", [])


if __name__ == "__main__":
    main()
