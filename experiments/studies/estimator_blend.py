"""Issue 16, part 2: estimators of the angle derivative that use the derivatives over a whole run,
against the smoothed estimator and the slope of a fine sweep.

    python -m experiments.studies.estimator_blend [--mixture paper] [--particles 100] [--angle 30] [--seeds 4] \\
        [--modes fluctuation species_fluctuation] [--rates 300]

At one angle of the study's case (`--particles`, default 100; `--mixture dissipative`: restitution
and friction 0.5 everywhere, estimator_comparison.MIXTURES) it measures
  (1) the pathwise derivative with mean-preserving tangent damping ([optimise]
      tangent_damping_mode, chunk.TangentDamping): only each flowing particle's deviation from
      the chute's mean tangent ("fluctuation") or from its species' mean ("species_fluctuation")
      decays at each of `--rates`; the mean (the mean-flow response, and with species the
      species' drift) is kept. One forward-mode run per seed, mode and rate; where the tangents
      of any seed overflow, the estimate is reported as not finite.
  (2) the smoothed estimator (sigma = 5 deg, 2 antithetic pairs per seed: the default), and the
      same with only the first pair of each seed (half the simulations);
  (3) Suh et al. (ICML 2022)'s alpha-order blend of a first-order (pathwise) estimate g1 and a
      zero-order (smoothed) one g0: g = alpha g1 + (1 - alpha) g0 with the inverse-variance weight
      alpha = s0^2 / (s0^2 + s1^2) (s: their measured standard errors), kept only when the two
      agree, |g1 - g0| <= 2 sqrt(s0^2 + s1^2) (their bias check); else alpha = 0, the smoothed one.
Each against the slope of the fine sweep (estimator_comparison's: 2.5 deg steps, seeds 0-2, a
least-squares line over +-7.5 deg; only the angles of that window are run, each cached alone under
runs/estimators/, estimator_comparison.cached_sweep), as z = (estimate - slope) / combined SE.
Writes experiments/results/estimator_<mixture>.md (with the size in the name unless it is 100,
and the angle unless it is 30).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import time

import numpy as np

import jaxchute

jaxchute.configure()
from experiments import common as ec
from experiments.common import RESULTS
from experiments.common import SWEEP_RUNS as RUNS
from jaxchute import estimators as est
from jaxchute.config import TANGENT_DAMPING_MODES

PARTICLES = 100  # the default --particles
SIGMA = 5.0  # deg, the smoothed estimator's default width
N_PAIRS = 2  # antithetic pairs per seed (the default)
MODES = ("fluctuation", "species_fluctuation")  # the default --modes
AGREEMENT = 2.0  # the blend's bias check: |g1 - g0| within this many combined SE
LABELS = {"objective": "dS_w/dθ (per deg)", "mean_exit_speed": "d v_exit/dθ (m/s/deg)"}


def window_sweep(config, mixture, theta0, seeds):
    """The fine sweep's Results at the angles within +-7.5 deg of theta0 (`seeds`, each angle
    cached by estimator_comparison.cached_sweep), with the wall time of the runs made now (0 when
    all were cached)."""
    angles = [a for a in ec.SWEEP_ANGLES if abs(a - theta0) <= 7.5 + 1e-9]
    return ec.cached_sweep(config, mixture, angles, seeds)


def swept_slopes(runs, config, theta0, seeds):
    """{scalar: (slope, SE)} of the window's per-seed values (estimator_comparison.local_slope)."""
    angles = sorted({float(r.angle_deg) for r in runs})
    values = {k: np.full((len(angles), len(seeds)), np.nan) for k in est.SCALARS}
    for r in runs:
        i, j = angles.index(float(r.angle_deg)), seeds.index(int(r.seed))
        for k, v in est.scalars_of(r, config).items():
            values[k][i, j] = v
    return {k: ec.local_slope(np.array(angles), values[k], theta0)[:2] for k in est.SCALARS}


def smoothed_pairs(config, theta0, seeds, found, cache):
    """The smoothed estimator's runs at theta0: per pair its seed, offset sigma eps (deg) and the
    scalars at theta0 +- offset (cached in `found`)."""
    if "smoothed" not in found:
        t = time.perf_counter()
        e = est.smoothed(
            config, theta0, seeds, sigma=SIGMA, n_pairs=N_PAIRS, rng=np.random.default_rng(7), progress=True
        )
        runs = e.results
        found["smoothed"] = {
            "wall_s": time.perf_counter() - t,
            "pairs": [
                {
                    "seed": int(runs[2 * m].seed),
                    "offset": (runs[2 * m].angle_deg - runs[2 * m + 1].angle_deg) / 2,
                    "plus": est.scalars_of(runs[2 * m], config),
                    "minus": est.scalars_of(runs[2 * m + 1], config),
                }
                for m in range(len(runs) // 2)
            ],
        }
        cache.write_text(json.dumps(found, allow_nan=True))
    return found["smoothed"]


def smoothed_estimate(pairs):
    """{scalar: (slope, SE)} of antithetic pairs (estimators.secant_slope)."""
    h = np.array([p["offset"] for p in pairs])
    return {k: est.secant_slope(np.array([p["plus"][k] - p["minus"][k] for p in pairs]), h) for k in est.SCALARS}


def pathwise_runs(config, theta0, seeds, mode, rates, found, cache):
    """{rate: entry} of forward-mode runs with `mode` damping at each of `rates` (1/s), one per
    seed, the rates not cached in `found` as one batch (one alone each when a batch of several faults).
    An entry: per seed the SCALARS' derivatives, the wall time of its cases (its share of the
    batch) and per seed the largest |dx/dθ| over the run (m/deg), or the fault."""
    local = dataclasses.replace(
        config, optimise=dataclasses.replace(config.optimise, tangent_damping_mode=mode, tangent_damping_bin=0.0)
    )
    key = lambda rate: f"pathwise_{mode}_{rate:g}"  # noqa: E731

    def run(todo):
        cases = [(theta0, s) for _ in todo for s in seeds]
        t = time.perf_counter()
        runs = est.tangent_run(local, cases, damping=[r for r in todo for _ in seeds], progress=True)
        wall = (time.perf_counter() - t) / len(todo)
        for i, rate in enumerate(todo):
            block = runs[i * len(seeds) : (i + 1) * len(seeds)]
            found[key(rate)] = {
                "wall_s": wall,
                "rows": [est.derivatives_of(r, config)[1] for r in block],
                "tangent_max": [float(np.nanmax(np.asarray(r.series["tangent_max"], float))) for r in block],
                "fault": None,
            }

    def faulted(rate, fault):
        found[key(rate)] = {"wall_s": math.nan, "rows": [], "tangent_max": [], "fault": str(fault)}

    todo = [r for r in rates if key(r) not in found]
    if todo:
        try:
            run(todo)
        except est.SimulationFault as e:
            if len(todo) == 1:  # run alone already: its fault is the answer
                faulted(todo[0], e)
            else:
                for rate in todo:
                    try:
                        run([rate])
                    except est.SimulationFault as e:
                        faulted(rate, e)
        cache.write_text(json.dumps(found, allow_nan=True))
    return {r: found[key(r)] for r in rates}


def made_runs(found):
    """The (mode, rate) of every pathwise entry cached in `found`, in the order of the modes and
    rates: the table holds them all, whichever command made them."""
    made = []
    for key in found:
        for m in TANGENT_DAMPING_MODES:
            rate = key.removeprefix(f"pathwise_{m}_")
            if rate != key and re.fullmatch(r"[0-9.e+-]+", rate):
                made.append((m, float(rate)))
    return sorted(made, key=lambda mr: (TANGENT_DAMPING_MODES.index(mr[0]), mr[1]))


def free_acceleration(runs, theta0):
    """d v_exit/dθ (m/s/deg) if only gravity's pull along the chute answered the angle: g cos θ
    (π/180) times the mean time from release to exit of the runs' particles."""
    transit = np.concatenate([np.asarray(r.exit_time) - np.asarray(r.exit_release_time) for r in runs])
    return 9.81 * math.cos(math.radians(theta0)) * math.pi / 180 * float(np.mean(transit))


def mean_se(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) < 2:
        return (float(x.mean()) if len(x) else math.nan), math.nan
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--mixture", choices=sorted(ec.MIXTURES), default="paper")
    p.add_argument("--particles", type=int, default=PARTICLES)
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--seeds", type=int, default=4, help="seeds of the estimators (0..N-1)")
    p.add_argument("--sweep-seeds", default=",".join(map(str, ec.SWEEP_SEEDS)), help="seeds of the fine sweep")
    p.add_argument("--rates", type=float, nargs="+", default=[300.0], help="tangent damping rates (1/s)")
    p.add_argument(
        "--modes", nargs="+", default=list(MODES), choices=TANGENT_DAMPING_MODES, help="tangent damping modes"
    )
    args = p.parse_args(argv)
    RUNS.mkdir(parents=True, exist_ok=True)
    config = ec.base_config(args.mixture, args.particles)
    theta0, seeds = args.angle, list(range(args.seeds))
    size = "" if args.particles == PARTICLES else f"_{args.particles}"  # the 100-particle files keep their names
    cache = RUNS / f"blend_{args.mixture}{size}_{theta0:g}.json"
    found = json.loads(cache.read_text()) if cache.exists() else {}
    t0 = time.perf_counter()

    smooth = smoothed_pairs(config, theta0, seeds, found, cache)
    for m in args.modes:
        pathwise_runs(config, theta0, seeds, m, args.rates, found, cache)
    sweep_seeds = [int(s) for s in args.sweep_seeds.split(",")]
    sweep, sweep_wall = window_sweep(config, args.mixture, theta0, sweep_seeds)
    truth = swept_slopes(sweep, config, theta0, sweep_seeds)
    print("swept slopes: " + ", ".join(f"{k} {s:.4g} ± {e:.2g}" for k, (s, e) in truth.items()), flush=True)
    plain_s = smooth["wall_s"] / (2 * len(smooth["pairs"]))  # one plain run's wall time in its batch

    pairs = smooth["pairs"]
    first_pairs = [q for i, q in enumerate(pairs) if i % N_PAIRS == 0]  # one pair per seed
    zero_full, zero_half = smoothed_estimate(pairs), smoothed_estimate(first_pairs)
    rows = []

    def add(name, estimate, n_sims, cost, note=""):
        cells = []
        for k in est.SCALARS:
            g, s = estimate[k][:2]
            z = (g - truth[k][0]) / math.hypot(s, truth[k][1]) if np.isfinite(g) and np.isfinite(s) else math.nan
            cells += [f"{g:.3g} ± {s:.2g}" if np.isfinite(g) else "not finite", f"{z:+.1f}" if np.isfinite(z) else "-"]
        rows.append([name, *cells, str(n_sims), f"{cost:.1f}", note])

    add(f"smoothed σ = {SIGMA:g}°, {N_PAIRS} pairs per seed (the default)", zero_full, 2 * len(pairs), 2 * len(pairs))
    add(f"smoothed σ = {SIGMA:g}°, 1 pair per seed", zero_half, 2 * len(first_pairs), 2 * len(first_pairs))
    for m, rate in made_runs(found):
        pw = found[f"pathwise_{m}_{rate:g}"]
        name = f"pathwise, {m} damped {rate:g}/s"
        if pw["fault"]:
            rows.append([f"(1) {name}", "fault", "-", "fault", "-", str(len(seeds)), "-", pw["fault"]])
            continue
        first = {k: mean_se([r[k] for r in pw["rows"]]) for k in est.SCALARS}
        overflowed = sum(not math.isfinite(t) for t in pw["tangent_max"])
        note = f"largest abs dx/dθ {max(pw['tangent_max']):.2g} m/deg"
        if overflowed:  # a mean over the seeds that did not overflow would pick the tamer paths
            first = {k: (math.nan, math.nan) for k in est.SCALARS}
            note += f" (tangents overflowed in {overflowed} of {len(seeds)} seeds)"
        cost = pw["wall_s"] / plain_s
        add(f"(1) {name}", first, len(seeds), cost, note)
        for label, zero, n_zero in (
            ("1 pair", zero_half, 2 * len(first_pairs)),
            (f"{N_PAIRS} pairs", zero_full, 2 * len(pairs)),
        ):
            mixed = {k: est.alpha_blend(first[k], zero[k], AGREEMENT) for k in est.SCALARS}
            alphas = ", ".join(f"{k}: α = {mixed[k][2]:.2f}" for k in est.SCALARS)
            add(
                f"(2) blend of (1) and smoothed ({label} per seed)",
                mixed,
                len(seeds) + n_zero,
                cost + n_zero,
                alphas,
            )

    header = [
        "estimator",
        LABELS["objective"],
        "z",
        LABELS["mean_exit_speed"],
        "z",
        "simulations",
        "cost (plain runs)",
        "note",
    ]
    suffix = size + ("" if theta0 == 30 else f"_{theta0:g}")
    lines = [
        f"# Whole-run estimators of the angle derivative ({args.mixture} mixture, {args.particles} particles, "
        f"{theta0:g}°)",
        "",
        f"Command: `python -m experiments.studies.estimator_blend --mixture {args.mixture} "
        f"--particles {args.particles} --angle {theta0:g} "
        f"--seeds {len(seeds)} --sweep-seeds {args.sweep_seeds} --modes MODE... --rates RATE...` for the "
        "pathwise rows' modes and rates "
        f"(float32, seeds {seeds[0]}..{seeds[-1]}; runs cached under runs/estimators/, the table holds every "
        "mode and rate run so far).",
        "",
        f"Reference: the slope of the fine sweep (2.5° steps, seeds {sweep_seeds}, least-squares line over ±7.5° "
        f"of {theta0:g}°): " + "; ".join(f"{k}: {s:.3g} ± {e:.2g} per deg" for k, (s, e) in truth.items()) + ".",
        f"z = (estimate − swept slope) / combined standard error. Cost in plain runs of {plain_s:.1f} s each "
        f"(the smoothed batch's wall time per run, machine shared); a blend costs its two parts.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    at = [r for r in sweep if abs(float(r.angle_deg) - theta0) < 1e-9]
    lines += [
        "",
        f"Free acceleration: were gravity's pull along the chute the only thing to answer the angle, "
        f"d v_exit/dθ would be g cos θ (π/180) × the mean time from release to exit "
        f"({theta0:g}° sweep runs) = {free_acceleration(at, theta0):.3g} m/s/deg.",
    ]
    out = RESULTS / f"estimator_{args.mixture}{suffix}.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out}; sweep {sweep_wall:.0f} s; done in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
