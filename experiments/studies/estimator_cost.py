"""Issue 16, part 2: what one forward-mode run (the pathwise estimator's simulation) costs at the
study's full size, against a plain run of the same case.

    python -m experiments.studies.estimator_cost [--particles 2000] [--angle 30] [--mode fluctuation] \
        [--rate 300] [--repeat]

One plain run and one forward-mode run (tangents damped as --mode at --rate, chunk.TangentDamping)
of the paper case at --angle, seed 0; with --repeat each twice in this process: the first
compiles the chunks of its subset sizes, the second finds them compiled. Writes
experiments/results/estimator_cost_<particles>.md. Wall times on a shared machine: the ratio of the
two compiled runs is the number to read.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jaxchute

jaxchute.configure()
from experiments import common as ec
from experiments.common import RESULTS
from jaxchute import estimators as est
from jaxchute.sweep import run_cases


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--particles", type=int, default=2000)
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--mode", default="fluctuation")
    p.add_argument("--rate", type=float, default=300.0)
    p.add_argument("--repeat", action="store_true", help="run each twice: the second finds its chunks compiled")
    args = p.parse_args(argv)
    config = ec.base_config("paper", args.particles)
    local = dataclasses.replace(
        config, optimise=dataclasses.replace(config.optimise, tangent_damping_mode=args.mode, tangent_damping_bin=0.0)
    )
    rows = []
    for label, fn in (
        ("plain run", lambda: run_cases(config, [(args.angle, 0)])[0]),
        (
            f"forward mode, {args.mode} damped {args.rate:g}/s",
            lambda: est.tangent_run(local, [(args.angle, 0)], args.rate)[0],
        ),
    ):
        for attempt in ("first (compiling)", "second (compiled)")[: 2 if args.repeat else 1]:
            t = time.perf_counter()
            out = fn()
            wall = time.perf_counter() - t
            results = out if label == "plain run" else out.results
            steps = int(results.series["step"][-1]) if len(results.series["step"]) else 0
            extra = ""
            if label != "plain run":
                d = est.derivatives_of(out, config)[1]
                extra = f"dS_w/dθ {d['objective']:.3g}, d v_exit/dθ {d['mean_exit_speed']:.3g}"
            rows.append([label, attempt, str(steps), f"{wall:.1f}", extra])
            print(rows[-1], flush=True)
    ratio = float(rows[-1][3]) / float(rows[len(rows) // 2 - 1][3])
    lines = [
        f"# One forward-mode run at {args.particles} particles (paper case, {args.angle:g}°, seed 0, float32)",
        "",
        f"Command: `python -m experiments.studies.estimator_cost --particles {args.particles} --angle {args.angle:g} "
        f"--mode {args.mode} --rate {args.rate:g}` on {os.cpu_count()} CPU cores shared with other jobs.",
        "",
        "| run | attempt | steps | wall s | derivative (one seed) |",
        "|---|---|---|---|---|",
        *["| " + " | ".join(r) + " |" for r in rows],
        "",
        f"Forward mode / plain run, {'both compiled' if args.repeat else 'each with its compilation'}: {ratio:.2f}.",
    ]
    out = RESULTS / f"estimator_cost_{args.particles}.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
