"""Issue 4, item 5: find the angle of least segregation with `jaxchute.optimise` and check it
against a fine sweep.

    python -m experiments.studies.angle_optimisation [--mixture paper dissipative] [--particles 100]
        [--steps 6] [--seeds 0,1] [--starts 25,50] [--tracks uncapped capped]
        [--sweep-step 2.5] [--sweep-seeds 0,1,2]

For each mixture (the study's case, and a denser one with restitution and friction 0.5 for
particles and walls) it sweeps the smooth S_w(theta) from 15 to 60 deg by `--sweep-step` over
`--sweep-seeds` (each angle cached by estimator_comparison.cached_sweep, shared with
estimator_blend.py), then runs the optimiser (projected Adam, the smoothed estimator) from each
starting angle, without and with a cap on the mean exit speed (the swept speed at CAP_ANGLE, so
the capped problem has an interior optimum; `--tracks` picks either), every track of an iteration
in one vmapped sweep. It reports the found angles against the sweep's argmin and the simulations
used, and draws the swept curve with its band and each optimiser's path on one figure:
experiments/results/angle_optimisation.md and .png (with the size in the name unless it is 100,
and the track unless both ran).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from experiments.common import (
    ANGLE_RUNS,
    MIXTURES,
    RESULTS,
    base_config,
    cached_sweep,
    seed_band,
    swept_curve,
)
from jaxchute.optimise import optimise

CAP_ANGLE = 40.0  # deg: the cap is the swept mean exit speed here
LEARNING_RATE = 5.0  # deg: Adam's first step (cosine-decayed to a tenth): 35 deg of travel in 6 steps
SIGMA = 2.5  # deg, smoothed estimator
PENALTY = 10.0  # per (m/s)^2, as the packaged default
BOUNDS = (15.0, 60.0)  # deg, the optimiser's and the sweep's range


def swept_optimum(angles, curve, cap):
    """The sweep's argmin of the seed-mean J (S_w, plus the cap's penalty where cap > 0), and
    the angles whose mean lies within the 2-SE band of the minimum's (the set the sweep cannot
    tell apart from it)."""
    f, v = curve["objective"], curve["mean_exit_speed"]
    J = f + (PENALTY * np.maximum(0.0, v - cap) ** 2 if cap > 0 else 0.0)
    mean, se = seed_band(J)
    best = int(np.nanargmin(mean))
    tied = angles[mean - 2 * se <= mean[best] + 2 * se[best]]
    return float(angles[best]), tied, mean, se


def kept(args) -> str:
    """The tracks run, as the names of their files take them: "" for both, else "_<track>"."""
    return "" if args.tracks == ["uncapped", "capped"] else "_" + "_".join(args.tracks)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--mixture", nargs="+", choices=sorted(MIXTURES), default=["paper", "dissipative"])
    p.add_argument("--particles", type=int, default=100)
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--starts", default="25,50")
    tracks = ["uncapped", "capped"]
    p.add_argument("--tracks", nargs="+", choices=tracks, default=tracks, help="J without, with the speed cap")
    p.add_argument("--sweep-step", type=float, default=2.5, help="deg between the sweep's angles")
    p.add_argument("--sweep-seeds", default="0,1,2")
    args = p.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    starts = [float(s) for s in args.starts.split(",")]
    n_angles = round((BOUNDS[1] - BOUNDS[0]) / args.sweep_step) + 1
    sweep_angles = [BOUNDS[0] + args.sweep_step * i for i in range(n_angles)]
    if sweep_angles[-1] != BOUNDS[1]:
        p.error(f"--sweep-step {args.sweep_step:g}: must divide {BOUNDS[0]:g}-{BOUNDS[1]:g} deg into whole steps")
    sweep_seeds = [int(s) for s in args.sweep_seeds.split(",")]
    ANGLE_RUNS.mkdir(parents=True, exist_ok=True)
    out = {}
    for mixture in args.mixture:
        config = base_config(mixture, args.particles)
        config = dataclasses.replace(
            config,
            optimise=dataclasses.replace(
                config.optimise,
                estimator="smoothed",
                learning_rate=LEARNING_RATE,
                perturbation_deg=SIGMA,
                n_perturbations=1,
                penalty=PENALTY,
            ),
        )
        runs, sweep_wall = cached_sweep(config, mixture, sweep_angles, sweep_seeds)
        angles, curve = swept_curve(runs, config, sweep_angles, sweep_seeds)
        speed = np.nanmean(curve["mean_exit_speed"], axis=1)
        cap = round(float(np.interp(CAP_ANGLE, angles, speed)), 2)
        name = f"optimisation_{mixture}_{args.particles}_{args.steps}_{args.seeds}_{args.starts}{kept(args)}.json"
        cache = ANGLE_RUNS / name
        if cache.exists():
            tracks = json.loads(cache.read_text())
        else:
            t0 = time.perf_counter()
            caps = [c for track, c in (("uncapped", 0.0), ("capped", cap)) if track in args.tracks for _ in starts]
            histories = optimise(
                config,
                starts * len(args.tracks),
                BOUNDS,
                args.steps,
                seeds,
                caps=caps,
                rng=np.random.default_rng(11),
                progress=True,
            )
            wall = time.perf_counter() - t0
            tracks = [
                {
                    "start": s,
                    "cap": c,
                    "angle": h.angle_deg,
                    "J": h.objective,
                    "dJ": h.gradient,
                    "objective": h.scalars["value_objective"],
                    "speed": h.scalars["value_mean_exit_speed"],
                    "final": h.final_angle_deg,
                    "best": h.best_angle_deg,
                    "n_simulations": h.n_simulations,
                    "wall_s": wall,
                }
                for s, c, h in zip(starts * len(args.tracks), caps, histories)
            ]
            cache.write_text(json.dumps(tracks))
        out[mixture] = {"angles": angles, "curve": curve, "cap": cap, "tracks": tracks, "sweep_wall_s": sweep_wall}
    report(args, out, seeds, sweep_seeds)


def report(args, out, seeds, sweep_seeds):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = [
        "# The angle of least segregation: optimiser against a fine sweep",
        "",
        f"Command: `python -m experiments.studies.angle_optimisation --mixture {' '.join(out)} "
        f"--particles {args.particles} "
        f"--steps {args.steps} --seeds {args.seeds} --starts {args.starts} --tracks {' '.join(args.tracks)} "
        f"--sweep-step {args.sweep_step:g} --sweep-seeds {args.sweep_seeds}` (float32).",
        "",
        f"Optimiser: projected Adam, first step {LEARNING_RATE:g}° cosine-decayed to a tenth, bounds 15–60°; "
        f"smoothed estimator, one antithetic pair (σ = {SIGMA:g}°) per seed ({len(seeds)} seeds) and iteration, "
        f"every track of an iteration in one vmapped sweep. With a cap: J = S_w + {PENALTY:g} max(0, v − cap)², "
        f"the cap being the swept mean exit speed at {CAP_ANGLE:g}°.",
        f"Sweep: {BOUNDS[0]:g}–{BOUNDS[1]:g}° by {args.sweep_step:g}°, seeds {args.sweep_seeds} "
        f"({len(sweep_seeds)} runs an angle); its argmin of the seed-mean J, and the angles it cannot tell from it "
        "(mean within 2 SE of the minimum's).",
        "",
        "| mixture | start (deg) | cap (m/s) | final angle | least-J angle | sweep argmin "
        "| sweep's tied range | simulations |",
        "|---|---|---|---|---|---|---|---|",
    ]
    fig, axes = plt.subplots(1, len(out), figsize=(6.5 * len(out), 4.5), squeeze=False)
    for ax, (mixture, d) in zip(axes[0], out.items()):
        angles, curve = d["angles"], d["curve"]
        m, se = seed_band(curve["objective"])
        ax.fill_between(angles, m - 2 * se, m + 2 * se, alpha=0.2, color="C0", label="swept S_w ± 2 SE")
        ax.plot(angles, m, "o-", ms=3, color="C0")
        _, _, Jc, _ = swept_optimum(angles, curve, d["cap"])
        ax.plot(angles, Jc, ":", color="k", label=f"swept J with cap {d['cap']:g} m/s")
        for i, tr in enumerate(d["tracks"]):
            best, tied, _, _ = swept_optimum(angles, curve, tr["cap"])
            lines.append(
                f"| {mixture} | {tr['start']:g} | {tr['cap'] or 'none'} | {tr['final']:.1f} | {tr['best']:.1f} | "
                f"{best:g} | {tied.min():g}–{tied.max():g} | {tr['n_simulations']} |"
            )
            style = "-" if tr["cap"] == 0 else "--"
            ax.plot(
                tr["angle"] + [tr["final"]],
                tr["objective"] + [np.nan],
                style,
                marker=".",
                color=f"C{i + 1}",
                label=f"from {tr['start']:g}°" + (" capped" if tr["cap"] else ""),
            )
            ax.plot([tr["final"]], [np.interp(tr["final"], angles, m)], "*", ms=12, color=f"C{i + 1}")
        ax.set(xlabel="angle (deg)", ylabel="smooth S_w (J dotted)", title=f"{mixture}, {args.particles} particles")
        ax.set_ylim(0, 2.5 * np.nanmax(m + 2 * se))
        ax.legend(fontsize=7)
    fig.tight_layout()
    suffix = ("" if args.particles == 100 else f"_{args.particles}") + kept(args)
    figure = RESULTS / f"angle_optimisation{suffix}.png"
    fig.savefig(figure, dpi=120)
    for mixture, d in out.items():
        m, se = seed_band(d["curve"]["objective"])
        vm, vse = seed_band(d["curve"]["mean_exit_speed"])
        lines += ["", f"The sweep ({mixture}):", "", "| angle (deg) | S_w | mean exit speed (m/s) |", "|---|---|---|"]
        rows = zip(d["angles"], m, se, vm, vse)
        lines += [f"| {a:g} | {f:.4f} ± {e:.4f} | {v:.3f} ± {ve:.3f} |" for a, f, e, v, ve in rows]
    wall = {mixture: d["tracks"][0]["wall_s"] for mixture, d in out.items()}
    lines += [
        "",
        "Wall time of each mixture's optimisation (all its tracks together): "
        + ", ".join(f"{k} {v:.0f} s" for k, v in wall.items())
        + "; of the sweep's runs made by this command (0: all cached): "
        + ", ".join(f"{k} {d['sweep_wall_s']:.0f} s" for k, d in out.items())
        + ".",
        "",
        f"![swept curve and optimiser paths]({figure.name})",
    ]
    path = RESULTS / f"angle_optimisation{suffix}.md"
    path.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
