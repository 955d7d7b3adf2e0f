"""Issue 4, item 3: which estimator of d S_w / d theta stays useful over a whole (chaotic) run?

    python -m experiments.studies.estimator_comparison [--mixture paper] [--particles 100] [--angle 30] [--seeds 4]

On the study's case (the packaged paper.toml; `--particles` sets its size) at one angle it compares
  (a) the exact pathwise derivative (forward mode from t = 0, seeds as one vmapped batch), with the
      path's mean v_z derivative over time against central differences of the same seeds, to show
      where and how it fails;
  (b) the pathwise derivative with tangents damped at several rates (estimators.py), all rates
      and seeds in the same forward-mode batch;
  (c) the smoothed estimator (antithetic Gaussian angle perturbations, one vmapped sweep) at two
      widths;
against the slope of the seed-averaged S_w(theta) (and of the mean exit speed) of the fine sweep
(15 to 60 deg by 2.5, 3 seeds; shared with angle_optimisation.py), a local linear fit of +-7.5 deg
with its standard error. Writes experiments/results/estimator_comparison_<mixture>.md and a
figure; runs are cached under runs/angle_optimisation/ (gitignored).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

import jaxchute

jaxchute.configure()
from experiments.common import (
    ANGLE_RUNS,
    MIXTURES,
    RESULTS,
    SWEEP_ANGLES,
    SWEEP_SEEDS,
    base_config,
    local_slope,
    seed_band,
    swept_curve,
)
from jaxchute import estimators as est
from jaxchute.results import load_results, write_results
from jaxchute.sweep import run_cases

DAMPING = [0.0, 30.0, 100.0, 300.0, 1000.0]  # 1/s; 0: exact
SIGMAS = [2.5, 5.0]  # deg, smoothed estimator widths
FD_STEP = 0.5  # deg, central differences of the path's mean v_z


def fine_sweep(config, mixture, progress=True):
    """The fine sweep's Results (angle-major, SWEEP_SEEDS), cached in ANGLE_RUNS/<mixture>_sweep.h5."""
    path = ANGLE_RUNS / f"{mixture}_sweep.h5"
    if path.exists():
        runs = load_results(path).runs
        if len(runs) == len(SWEEP_ANGLES) * len(SWEEP_SEEDS):
            return runs
    cases = [(a, s) for a in SWEEP_ANGLES for s in SWEEP_SEEDS]
    runs = run_cases(config, cases, progress=progress, batch_size=9)
    write_results(path, runs, command=f"experiments fine sweep {mixture}")
    return runs


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--mixture", choices=sorted(MIXTURES), default="paper")
    p.add_argument("--particles", type=int, default=100)
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--seeds", type=int, default=4, help="seeds of the estimators (0..N-1)")
    args = p.parse_args(argv)
    ANGLE_RUNS.mkdir(parents=True, exist_ok=True)
    config = base_config(args.mixture, args.particles)
    theta0, seeds = args.angle, list(range(args.seeds))
    cache = ANGLE_RUNS / f"estimators_{args.mixture}_{theta0:g}.json"
    found = json.loads(cache.read_text()) if cache.exists() else {}

    t0 = time.perf_counter()
    sweep = fine_sweep(config, args.mixture)
    angles, curve = swept_curve(sweep, config)
    truth = {k: local_slope(angles, curve[k], theta0) for k in est.SCALARS}
    print(
        f"swept slopes at {theta0:g} deg: " + ", ".join(f"{k} {s:.4g} +- {e:.2g}" for k, (s, e, _) in truth.items()),
        flush=True,
    )

    # one plain run per seed at theta0 and the +-FD_STEP pairs: the plain cost, and the mean-v_z differences
    if "plain" not in found:
        t = time.perf_counter()
        runs = run_cases(config, [(theta0 + d, s) for s in seeds for d in (0.0, FD_STEP, -FD_STEP)], progress=True)
        wall = time.perf_counter() - t
        series = [{"time": r.series["time"].tolist(), "vz": r.series["velocity_mean"][:, 2].tolist()} for r in runs]
        found["plain"] = {
            "wall_s": wall,
            "n": len(runs),
            "series": series,
            "fd": {
                k: [
                    (est.scalars_of(runs[3 * i + 1], config)[k] - est.scalars_of(runs[3 * i + 2], config)[k])
                    / (2 * FD_STEP)
                    for i in range(len(seeds))
                ]
                for k in est.SCALARS
            },
        }
        cache.write_text(json.dumps(found))

    if "pathwise" not in found:
        cases = [(theta0, s) for _ in DAMPING for s in seeds]
        rates = [r for r in DAMPING for _ in seeds]
        t = time.perf_counter()
        runs = est.tangent_run(config, cases, damping=rates, progress=True)
        wall = time.perf_counter() - t
        rows = []
        for (_a, s), rate, run in zip(cases, rates, runs):
            value, derivative = est.derivatives_of(run, config)
            rows.append(
                {
                    "seed": s,
                    "damping": rate,
                    "value": value,
                    "derivative": derivative,
                    "series": {k: np.asarray(v, float).tolist() for k, v in run.series.items()},
                }
            )
        found["pathwise"] = {"wall_s": wall, "n": len(runs), "rows": rows}
        cache.write_text(json.dumps(found, allow_nan=True))

    for sigma in SIGMAS:
        key = f"smoothed_{sigma:g}"
        if key not in found:
            t = time.perf_counter()
            e = est.smoothed(config, theta0, seeds, sigma=sigma, n_pairs=2, rng=np.random.default_rng(7), progress=True)
            found[key] = {
                "wall_s": time.perf_counter() - t,
                "n": e.n_simulations,
                "gradient": e.gradient,
                "error": e.error,
                "value": e.value,
                "angles": [r.angle_deg for r in e.results],
                "values": [est.scalars_of(r, config) for r in e.results],
            }
            cache.write_text(json.dumps(found, allow_nan=True))

    report(args, config, found, angles, curve, truth, theta0, seeds)
    print(f"done in {time.perf_counter() - t0:.0f} s")


def _mean_se(x):
    x = np.asarray(x, float)
    finite = x[np.isfinite(x)]
    if len(finite) == 0:
        return math.nan, math.nan, 0
    se = finite.std(ddof=1) / math.sqrt(len(finite)) if len(finite) > 1 else math.nan
    return float(finite.mean()), float(se), len(finite)


def _growth(t, grow):
    """The e-folding rate (1/s) of the largest tangent, a log-linear fit from its first positive
    value to its last finite one, and when it stops being finite."""
    finite = np.isfinite(grow)
    ok = finite & (grow > 0)
    first = np.flatnonzero(ok)[0]
    end = np.flatnonzero(~finite)[0] if not finite.all() else len(grow)
    span = np.arange(first, end)[ok[first:end]]
    rate = np.polyfit(t[span], np.log(grow[span]), 1)[0] if len(span) > 2 else math.nan
    text = (
        f"it grows from {grow[first]:.2g} m/deg at t = {t[first]:.2f} s at an e-folding rate of {rate:.0f}/s "
        f"(a log-linear fit up to t = {t[span[-1]]:.2f} s)"
    )
    return text + (f" and is not finite from t = {t[end]:.2f} s on (float32)" if end < len(grow) else "")


def report(args, config, found, angles, curve, truth, theta0, seeds):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plain = found["plain"]
    plain_per_run = plain["wall_s"] / plain["n"]
    rows, points = [], []

    def add(name, grads, n_sims, wall, errors=None):
        cells = []
        for k in est.SCALARS:
            if errors is None:
                m, se, n = _mean_se(grads[k])
            else:
                m, se = grads[k], errors[k]
            s, e, _ = truth[k]
            z = (m - s) / math.hypot(se, e) if np.isfinite(m) and np.isfinite(se) else math.nan
            cells += [f"{m:.3g} ± {se:.2g}" if np.isfinite(m) else "not finite", f"{z:+.1f}" if np.isfinite(z) else "-"]
            points.append((name, k, m, se))
        rows.append([name, *cells, str(n_sims), f"{wall / plain_per_run:.1f}"])

    fd = plain["fd"]
    add(f"central difference ±{FD_STEP:g}° (same seed)", fd, 2 * len(seeds), 2 * len(seeds) * plain_per_run)
    pw = found["pathwise"]
    per_case = pw["wall_s"] / pw["n"]
    for rate in DAMPING:
        sel = [r for r in pw["rows"] if r["damping"] == rate]
        grads = {k: [r["derivative"][k] for r in sel] for k in est.SCALARS}
        name = "(a) exact pathwise" if rate == 0 else f"(b) pathwise, damped {rate:g}/s"
        add(name, grads, len(sel), len(sel) * per_case)
    for sigma in SIGMAS:
        f = found[f"smoothed_{sigma:g}"]
        add(
            f"(c) smoothed σ = {sigma:g}°, least-squares secant (the default)",
            f["gradient"],
            f["n"],
            f["wall_s"],
            f["error"],
        )
        # the same runs read as the plain Gaussian-smoothing estimator, mean of (f+ - f-) eps / (2 sigma)
        h = (np.array(f["angles"][0::2]) - np.array(f["angles"][1::2])) / 2
        plain_form = {
            k: [(p[k] - m[k]) * (x / sigma) / (2 * sigma) for p, m, x in zip(f["values"][0::2], f["values"][1::2], h)]
            for k in est.SCALARS
        }
        add(f"(c) smoothed σ = {sigma:g}°, plain mean of (f+ − f−) ε / 2σ", plain_form, f["n"], 0.0)

    header = ["estimator", "dS_w/dθ (per deg)", "z", "d v_exit/dθ (m/s/deg)", "z", "simulations", "cost (plain runs)"]
    lines = [
        f"# Estimators of dS_w/dθ on the study's case ({args.mixture}, {args.particles} particles, {theta0:g}°)",
        "",
        f"Command: `python -m experiments.studies.estimator_comparison --mixture {args.mixture} "
        f"--particles {args.particles} "
        f"--angle {theta0:g} --seeds {len(seeds)}` (float32, seeds {seeds[0]}..{seeds[-1]}).",
        "",
        f"Reference: the slope of the fine sweep ({SWEEP_ANGLES[0]:g} to {SWEEP_ANGLES[-1]:g}° by 2.5°, seeds "
        f"{SWEEP_SEEDS}) by a least-squares line over ±7.5° of {theta0:g}°: "
        + "; ".join(f"{k}: {s:.3g} ± {e:.2g} per deg" for k, (s, e, _) in truth.items())
        + ".",
        "z = (estimate − swept slope) / combined standard error. Cost in units of one plain run's wall time "
        f"({plain_per_run:.1f} s per case in a batch of {plain['n']}).",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    lines += ["| " + " | ".join(r) + " |" for r in rows]

    # (a) where it fails: the path's mean v_z derivative against central differences over time
    exact = [r for r in pw["rows"] if r["damping"] == 0]
    t = np.asarray(exact[0]["series"]["time"])
    d_path = np.array([r["series"]["d_velocity_z"] for r in exact])
    tangent = np.array([r["series"]["tangent_max"] for r in exact])
    fd_series = []
    for i in range(len(seeds)):
        sp, sm = plain["series"][3 * i + 1], plain["series"][3 * i + 2]
        n = min(len(sp["vz"]), len(sm["vz"]), len(t))
        fd_series.append((np.asarray(sp["vz"][:n]) - np.asarray(sm["vz"][:n])) / (2 * FD_STEP))
    n = min(len(x) for x in fd_series)
    fd_mean = np.mean([x[:n] for x in fd_series], axis=0)
    path_mean = np.mean(d_path[:, :n], axis=0)
    rel = np.abs(path_mean - fd_mean) / np.maximum(np.abs(fd_mean), 1e-12)
    compared = np.isfinite(fd_mean) & (np.abs(fd_mean) > 0)
    bad = np.flatnonzero(compared & ~(rel < 0.1))
    fail_t = t[bad[0]] if len(bad) else math.nan
    grow = np.nanmax(tangent, axis=0)
    lines += [
        "",
        "## (a) Where the exact pathwise derivative fails",
        "",
        f"Seed-averaged d<v_z>/dθ of the particles in the chute along the path (forward mode) against the "
        f"central difference (±{FD_STEP:g}°, same seeds): they first differ by more than 10 % at "
        f"t = {fail_t:.3f} s. The largest |dx/dθ| of a particle in the chute: {_growth(t, grow)}.",
        "",
    ]
    lines += ["| t (s) | pathwise d<v_z>/dθ | central difference | max abs dx/dθ (m/deg) |", "|---|---|---|---|"]
    for k in range(0, n, max(1, n // 12)):
        lines.append(f"| {t[k]:.2f} | {path_mean[k]:.3g} | {fd_mean[k]:.3g} | {grow[k]:.3g} |")

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    m, se = seed_band(curve["objective"])
    ax.fill_between(angles, m - 2 * se, m + 2 * se, alpha=0.25, label="sweep mean ± 2 SE")
    ax.plot(angles, m, "o-", ms=3)
    s, e, c = truth["objective"]
    xs = np.array([theta0 - 7.5, theta0 + 7.5])
    ax.plot(xs, c + s * (xs - theta0), "k--", label=f"swept slope {s:.2g}/deg")
    ax.set(xlabel="angle (deg)", ylabel="smooth S_w", title="fine sweep")
    ax.legend(fontsize=8)
    for ax, k, label in (
        (axes[1], "objective", "dS_w/dθ (per deg)"),
        (axes[2], "mean_exit_speed", "d v_exit/dθ (m/s/deg)"),
    ):
        s, e, _ = truth[k]
        lo, hi = (-20 * (abs(s) + 2 * e), 20 * (abs(s) + 2 * e)) if k == "objective" else (-0.5 * abs(s), 2 * abs(s))
        pts = [(name, mm, ss) for name, kk, mm, ss in points if kk == k]
        y = np.arange(len(pts))
        shown = [lo <= q[1] <= hi for q in pts]
        ax.errorbar(
            [q[1] if ok else np.nan for q, ok in zip(pts, shown)],
            y,
            xerr=[2 * q[2] if ok and np.isfinite(q[2]) else 0 for q, ok in zip(pts, shown)],
            fmt="o",
        )
        ax.axvspan(s - 2 * e, s + 2 * e, alpha=0.25, color="k", label="swept slope ± 2 SE")
        ax.set_yticks(y, [q[0] + ("" if ok else " (off scale)") for q, ok in zip(pts, shown)], fontsize=7)
        ax.set(xlabel=label, xlim=(lo, hi))
        ax.legend(fontsize=8)
    fig.tight_layout()
    figure = RESULTS / f"estimator_comparison_{args.mixture}.png"
    fig.savefig(figure, dpi=120)
    fig2, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(t[:n], np.abs(path_mean), label="pathwise |d<v_z>/dθ|")
    ax.semilogy(t[:n], np.abs(fd_mean), label="central difference")
    ax.semilogy(t, grow, label="max |dx/dθ| (m/deg)")
    ax.set(xlabel="t (s)", title=f"(a) exact pathwise, {theta0:g}°, {len(seeds)} seeds")
    ax.legend(fontsize=8)
    fig2.tight_layout()
    figure2 = RESULTS / f"estimator_comparison_{args.mixture}_pathwise.png"
    fig2.savefig(figure2, dpi=120)
    lines += [
        "",
        f"![estimates against the swept slope]({figure.name})",
        "",
        f"![exact pathwise over time]({figure2.name})",
    ]
    out = RESULTS / f"estimator_comparison_{args.mixture}.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
