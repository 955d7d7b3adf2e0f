"""Issue 31, part 4: the experiment's box as an open question. The paper gives neither the box's
size, where it stands, its lining nor how the beads were released; configs/experiment.toml is
this project's guess, and there S_expt falls with the angle where the paper's Fig. 2 finds it
rising. This study changes one assumption at a time from that guess and measures the slope of
S_expt against the angle.

    python -m experiments.studies.box_assumptions run [--only NAME,...] [--angles 15,30,45,60] [--seeds 0-9]
    python -m experiments.studies.box_assumptions report

`run` sweeps configs/experiment.toml once per assumption below (one vmapped batch of angles x
seeds each, experiment_sweep.cmd_run) into OUT/<name>/jaxchute.json; an assumption whose file is
there already is skipped, so an interrupted study goes on where it stopped. `report` writes
OUT/box_assumptions.md and .png from whatever has run.

Per assumption: the least-squares slope of S_expt on the angle over all cases with its SE
(experiment_sweep.slope), the same for S_expt minus its shuffled-label floor (the part of S_expt a
well-mixed heap in the same partitions would not give), and where the beads land: the mean
partition index of each species (0 = upstream end, or the side x < 0 when across) and the heap's
spread (the standard deviation of the partition index over the beads in the box) at each angle.
OUT defaults to experiments/results/box_assumptions.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from experiments.common import RESULTS
from experiments.studies import experiment_sweep as es

OUT = RESULTS / "box_assumptions"

# name: (what it changes, the --set overrides); "default" is configs/experiment.toml as packaged
ASSUMPTIONS = {
    "default": ("configs/experiment.toml (drop 0.10 m, 10 partitions along, e 0.3, mu 0.3, column)", []),
    "drop_0.20": ("box floor 0.20 m below the exit", ["collection.drop=0.20"]),
    "across": ("10 partitions side by side across the flow (1 cm each)", ['collection.direction="across"']),
    "stream": ("released as insert/stream's packets, not one column", ['insertion.mode="stream"']),
    "restitution_0.6": ("box restitution 0.6", ["collection.restitution=0.6"]),
    "friction_0.6": ("box friction 0.6", ["collection.friction=0.6"]),
    "drop_0.05": (
        "box floor 0.05 m below the exit (walls 0.05 m)",
        ["collection.drop=0.05", "collection.wall_height=0.05"],
    ),
    "partitions_5": ("5 partitions along (6 cm each)", ["collection.n_partitions=5"]),
    "partitions_20": ("20 partitions along (1.5 cm each)", ["collection.n_partitions=20"]),
    "restitution_0.1": ("box restitution 0.1", ["collection.restitution=0.1"]),
    "friction_0.1": ("box friction 0.1", ["collection.friction=0.1"]),
}


def cmd_run(args) -> None:
    names = args.only.split(",") if args.only else list(ASSUMPTIONS)
    unknown = [n for n in names if n not in ASSUMPTIONS]
    if unknown:
        raise SystemExit(f"--only: unknown assumption(s) {unknown}; allowed: {', '.join(ASSUMPTIONS)}")
    for name in names:
        out = Path(args.out) / name
        if (out / "jaxchute.json").is_file():
            print(f"{name}: done already ({out / 'jaxchute.json'})", flush=True)
            continue
        t0 = time.perf_counter()
        print(f"{name}: {ASSUMPTIONS[name][0]}", flush=True)
        sweep_args = argparse.Namespace(
            config=str(es.CONFIG), set=list(ASSUMPTIONS[name][1]), angles=args.angles, seeds=args.seeds, out=str(out)
        )
        es.cmd_run(sweep_args)
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)


def landing(rows, angle) -> dict:
    """Where the beads in the box rest at one angle: the mean partition index per species and the
    standard deviation of the partition index over all beads (means over seeds)."""
    small, large, spread = [], [], []
    for r in (r for r in rows if r["angle"] == angle):
        counts = np.asarray(r["counts"], float)  # (partitions, species)
        index = np.arange(counts.shape[0])
        per_species = [float(index @ counts[:, k] / max(counts[:, k].sum(), 1)) for k in range(counts.shape[1])]
        small.append(per_species[0])
        large.append(per_species[-1])
        total = counts.sum(axis=1)
        mean = index @ total / max(total.sum(), 1)
        spread.append(float(math.sqrt(((index - mean) ** 2) @ total / max(total.sum(), 1))))
    return {"small": float(np.mean(small)), "large": float(np.mean(large)), "spread": float(np.mean(spread))}


def verdict(b, se) -> str:
    """Rising / falling where the slope is 2 SE from zero, else flat."""
    if not se > 0:
        return "n/a"
    return "rising" if b / se > 2 else "falling" if b / se < -2 else "flat (|t| < 2)"


def cmd_report(args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    done = {
        n: json.loads((out / n / "jaxchute.json").read_text())
        for n in ASSUMPTIONS
        if (out / n / "jaxchute.json").is_file()
    }
    lines = [
        "# The experiment's box as an open question: S_expt against the angle per assumption",
        "",
        "`python -m experiments.studies.box_assumptions run` then `report`. Each row changes one assumption "
        "from configs/experiment.toml (49 beads, 28 x 2 mm + 21 x 3 mm) and sweeps 15-60 deg x 10 seeds in one "
        "vmapped batch. Slopes are least-squares over all cases, per 15 deg, with their SE; t = slope / SE. "
        "'excess' is S_expt minus the mean S_expt of the same beads with species labels shuffled "
        "(1000 shuffles): what a well-mixed heap in the same partitions would not give. 'moving at t_end': "
        "cases that reached run.t_end (5 s) with a bead faster than collection.rest_speed (their places "
        "at t_end are used).",
        "",
        "| assumption | what changes | cases | S_expt slope /15 deg (SE) | t | trend | excess slope /15 deg (SE) | t | "
        "S_expt at 15 / 60 deg | lost at 15 / 60 | moving at t_end | wall s |",
        "| --- | --- | ---: | ---: | ---: | --- | ---: | ---: | --- | --- | ---: | ---: |",
    ]
    land = [
        "",
        "Per angle: S_expt (mean and SE over seeds) and its shuffled floor; where the beads land (means over "
        "seeds): the mean partition index of the small and large beads and the heap's spread (SD of the "
        "partition index).",
        "",
        "| assumption | angle (deg) | S_expt (SE) | floor | small | large | large - small | spread | in the box |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (name, doc) in enumerate(done.items()):
        rows = doc["cases"]
        b, se = es.slope(rows)
        be, see = es.slope(rows, "excess")
        table = {t["angle"]: t for t in es.per_angle(rows)}
        angles = sorted(table)
        lost = {a: np.mean([r["n_lost"] for r in rows if r["angle"] == a]) for a in angles}
        lines.append(
            f"| {name} | {ASSUMPTIONS[name][0]} | {len(rows)} | {b * 15:+.4f} ({se * 15:.4f}) | {b / se:+.2f} | "
            f"{verdict(b, se)} | {be * 15:+.4f} ({see * 15:.4f}) | {be / see:+.2f} | "
            f"{table[angles[0]]['mean']:.3f} / {table[angles[-1]]['mean']:.3f} | "
            f"{lost[angles[0]]:.1f} / {lost[angles[-1]]:.1f} | {sum(not r.get('completed', True) for r in rows)} | "
            f"{doc['wall_s']:.0f} |"
        )
        for a in angles:
            w = landing(rows, a)
            land.append(
                f"| {name} | {a:g} | {table[a]['mean']:.3f} ({table[a]['se']:.3f}) | {table[a]['floor']:.3f} | "
                f"{w['small']:.2f} | {w['large']:.2f} | {w['large'] - w['small']:+.2f} | "
                f"{w['spread']:.2f} | {table[a]['collected']:.1f} |"
            )
        ax.errorbar(
            np.array(angles) + (i - len(done) / 2) * 0.4,
            [table[a]["mean"] for a in angles],
            yerr=[table[a]["se"] for a in angles],
            fmt="o-",
            capsize=2,
            label=name,
        )
    missing = [n for n in ASSUMPTIONS if n not in done]
    if missing:
        lines += ["", f"Not run yet: {', '.join(missing)}."]
    lines += land + ["", "![S_expt against the angle per assumption](box_assumptions.png)", ""]
    ax.set_xlabel("chute angle (deg)")
    ax.set_ylabel("S_expt (Eq. 1), mean +- SE over seeds")
    ax.set_xticks([15, 30, 45, 60])
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "box_assumptions.png", dpi=130)
    (out / "box_assumptions.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=("run", "report"))
    p.add_argument("--only", default="", help="comma-separated assumption names (default: all, in order)")
    p.add_argument("--angles", default="15,30,45,60")
    p.add_argument("--seeds", default="0-9")
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args()
    {"run": cmd_run, "report": cmd_report}[args.command](args)


if __name__ == "__main__":
    main()
