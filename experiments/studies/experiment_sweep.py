#!/usr/bin/env python3
"""The study's experiment (paper Fig. 2, Eq. 1): S_expt of the beads at rest in the collection
box against the chute angle, over seeds, in jaxchute and in LIGGGHTS.

    python -m experiments.studies.experiment_sweep run --angles 15,30,45,60 --seeds 0-9
    python -m experiments.studies.experiment_sweep liggghts --angles 15,30,45,60 --seeds 0,1
    python -m experiments.studies.experiment_sweep report

`run` sweeps configs/experiment.toml (one vmapped batch) and writes OUT/jaxchute.json (one row
per case); `liggghts` exports each case's deck (jaxchute export-liggghts), runs it with
`liggghts` (one after another) and reads where its beads rest (final_dump.txt) into
OUT/liggghts.json; `report` writes OUT/experiment_sweep.md and OUT/experiment_sweep.png from
both. OUT defaults to experiments/results/experiment.

Per case: S_expt (Eq. 1, the large species'; collection.segregation_intensity_expt), its noise
floor (the mean S_expt of the same resting places with the species labels shuffled among the
beads in the box, 1000 permutations: what a well-mixed heap of these beads in these
partitions gives), the beads in the box and lost. Per angle: the mean and standard error
(std / sqrt(n)) over seeds. The trend: the least-squares slope of S_expt on the angle over all
cases, with its standard error sqrt(s^2 / sum (theta - mean theta)^2) and t = slope / SE.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from experiments.common import RESULTS, ROOT
from jaxchute import collection
from jaxchute.config import load_config

CONFIG = ROOT / "configs" / "experiment.toml"
OUT = RESULTS / "experiment"
PERMUTATIONS = 1000


def seeds_of(text: str) -> list[int]:
    """'0-9' or '0,1,2' -> the seeds."""
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def case_row(cfg, angle, seed, partition, species, diameter, n_lost, extra) -> dict:
    """S_expt, its permutation floor and the counts of one case (host arrays per bead)."""
    n_species, n_partitions = len(cfg.species), cfg.collection.n_partitions
    volume = np.asarray(diameter, float) ** 3
    s, counts, _, phi0 = collection.segregation_intensity_expt(partition, species, volume, n_partitions, n_species)
    rng = np.random.default_rng(seed)
    inside = np.flatnonzero(np.asarray(partition) >= 0)
    floor = []
    for _ in range(PERMUTATIONS):
        shuffled = np.array(species)
        shuffled[inside] = rng.permutation(shuffled[inside])  # a bead's volume goes with its label
        floor.append(
            collection.segregation_intensity_expt(
                partition, shuffled, _volume_of(cfg, shuffled), n_partitions, n_species
            )[0][-1]
        )
    return {
        "angle": float(angle),
        "seed": int(seed),
        "s_expt": float(s[-1]),
        "s_floor": float(np.mean(floor)),
        "n_collected": int(len(inside)),
        "n_lost": int(n_lost),
        "phi_0": [float(x) for x in phi0],
        "counts": np.asarray(counts).tolist(),
        **extra,
    }


def _centre(row) -> float:
    """The mean partition index of the beads in the box."""
    per_partition = np.asarray(row["counts"]).sum(axis=1)
    return float(np.sum(np.arange(len(per_partition)) * per_partition) / max(per_partition.sum(), 1))


def _volume_of(cfg, species):
    """Volume (d^3, m^3 up to pi/6) of beads of the given species."""
    return np.array([s.diameter for s in cfg.species])[np.asarray(species)] ** 3


def cmd_run(args) -> None:
    import jaxchute
    from jaxchute.sweep import sweep

    jaxchute.configure()
    cfg = load_config(args.config, args.set)
    angles, seeds = [float(a) for a in args.angles.split(",")], seeds_of(args.seeds)
    t0 = time.perf_counter()
    results = sweep(cfg, angles, seeds, progress=True)
    wall = time.perf_counter() - t0
    rows = []
    for r in results:
        box = r.collection
        diameter = np.array([s.diameter for s in cfg.species])[box["species"]]
        rows.append(
            case_row(
                cfg,
                r.angle_deg,
                r.seed,
                box["partition"],
                box["species"],
                diameter,
                r.n_lost,
                {
                    "completed": bool(r.completed),
                    "t_end_s": float(r.extra_attrs["simulated_time_s"]),
                    "s_exits": float(r.segregation_intensity),
                    "attr_s_expt": float(r.extra_attrs["segregation_intensity_expt"]),
                },
            )
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "command": " ".join(sys.argv),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "wall_s": wall,
        "overrides": args.set,
        "cases": rows,
    }
    (out / "jaxchute.json").write_text(json.dumps(doc, indent=1))
    print(f"{len(rows)} cases in {wall:.0f} s -> {out / 'jaxchute.json'}")


def cmd_liggghts(args) -> None:
    from jaxchute.liggghts import read_final, read_inflow, write_deck

    cfg = load_config(args.config, args.set)
    out = Path(args.out)
    previous = out / "liggghts.json"  # earlier cases are kept (a case run again replaces its row)
    rows = json.loads(previous.read_text())["cases"] if previous.is_file() else []
    for angle in (float(a) for a in args.angles.split(",")):
        for seed in seeds_of(args.seeds):
            deck_dir = Path(args.decks) / f"a{angle:g}_s{seed}"
            write_deck(cfg, angle, seed, deck_dir)
            t0 = time.perf_counter()
            with open(deck_dir / "liggghts.out", "w") as log:
                subprocess.run(
                    ["liggghts", "-in", "in.chute"], cwd=deck_dir, stdout=log, stderr=subprocess.STDOUT, check=True
                )
            wall = time.perf_counter() - t0
            inflow, final = read_inflow(deck_dir), read_final(deck_dir)
            case_cfg = load_config(deck_dir / "jaxchute.toml")
            # every inserted bead, with its partition where it rests (-1: in none, or left the domain)
            where = dict(zip(final["id"], collection.partition_of(final["position"], case_cfg, angle)))
            partition = np.array([where.get(int(i), -1) for i in inflow["id"]])
            finished = (deck_dir / "liggghts.out").read_text().split("FINISHED t=")[-1].split()[0]
            rows = [r for r in rows if (r["angle"], r["seed"]) != (angle, seed)]
            rows.append(
                case_row(
                    cfg,
                    angle,
                    seed,
                    partition,
                    inflow["species"],
                    inflow["diameter"],
                    len(inflow["id"]) - len(final["id"]),
                    {"t_end_s": float(finished), "wall_s": wall},
                )
            )
            print(f"LIGGGHTS {angle:g} deg seed {seed}: S_expt {rows[-1]['s_expt']:.4f} in {wall:.0f} s", flush=True)
            out.mkdir(parents=True, exist_ok=True)
            doc = {
                "command": " ".join(sys.argv),
                "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                "cases": rows,
            }
            (out / "liggghts.json").write_text(json.dumps(doc, indent=1))


def per_angle(rows) -> list[dict]:
    """Mean and standard error of S_expt and of its floor per angle."""
    out = []
    for angle in sorted({r["angle"] for r in rows}):
        s = np.array([r["s_expt"] for r in rows if r["angle"] == angle])
        floor = np.array([r["s_floor"] for r in rows if r["angle"] == angle])
        collected = np.array([r["n_collected"] for r in rows if r["angle"] == angle])
        out.append(
            {
                "angle": angle,
                "n": len(s),
                "mean": float(s.mean()),
                "se": float(s.std(ddof=1) / math.sqrt(len(s))) if len(s) > 1 else math.nan,
                "floor": float(floor.mean()),
                "excess": float((s - floor).mean()),
                "excess_se": float((s - floor).std(ddof=1) / math.sqrt(len(s))) if len(s) > 1 else math.nan,
                "collected": float(collected.mean()),
            }
        )
    return out


def slope(rows, key="s_expt") -> tuple[float, float]:
    """Least-squares slope (per degree) of `key` on the angle over all cases, and its SE."""
    x = np.array([r["angle"] for r in rows])
    y = np.array([r[key] if key != "excess" else r["s_expt"] - r["s_floor"] for r in rows])
    if len(set(x)) < 2 or len(x) < 3:
        return math.nan, math.nan
    b, a = np.polyfit(x, y, 1)
    residual = y - (a + b * x)
    s2 = np.sum(residual**2) / (len(x) - 2)
    return float(b), float(math.sqrt(s2 / np.sum((x - x.mean()) ** 2)))


def cmd_report(args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    sides = {}
    for name in ("jaxchute", "liggghts"):
        path = out / f"{name}.json"
        if path.is_file():
            sides[name] = json.loads(path.read_text())
    lines = ["# The study's experiment: S_expt against the chute angle (paper Fig. 2, Eq. 1)", ""]
    lines += [
        'configs/experiment.toml (docs/physics.md, "The experiment": 49 beads, 28 x 2 mm + 21 x 3 mm, '
        "into a level box 0.10 m below the exit, 10 partitions along the flow with 2 cm dividers, "
        "box restitution 0.3). S_expt is the large species' (the small one's is the same); its floor is "
        f"the mean S_expt over {PERMUTATIONS} shuffles of the species labels among the beads in the box "
        "(what a well-mixed heap with the same occupancy of the partitions gives).",
        "",
    ]
    summaries = {}
    fig, ax = plt.subplots(figsize=(6, 4.2))
    colours = {"jaxchute": "C0", "liggghts": "C3"}
    for name, doc in sides.items():
        rows = doc["cases"]
        table = per_angle(rows)
        b, se = slope(rows)
        be, see = slope(rows, "excess")
        commands = doc["command"] if isinstance(doc["command"], list) else [doc["command"]]
        lines += [f"## {name}", "", ", ".join(f"`{c}`" for c in commands) + f" ({doc['date']}"]
        if "wall_s" in doc:
            lines[-1] += f", {doc['wall_s']:.0f} s wall on this 2-core machine, shared"
        lines[-1] += ")"
        lines += ["", "| angle (deg) | seeds | S_expt mean | SE | floor | S_expt - floor (SE) | beads in the box |"]
        lines += ["| ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for t in table:
            lines.append(
                f"| {t['angle']:g} | {t['n']} | {t['mean']:.4f} | {t['se']:.4f} | {t['floor']:.4f} | "
                f"{t['excess']:+.4f} ({t['excess_se']:.4f}) | {t['collected']:.1f} |"
            )
        lines += [
            "",
            f"Slope of S_expt on the angle over all {len(rows)} cases: {b * 15:+.4f} per 15 deg "
            f"(SE {se * 15:.4f}, t = {b / se:+.2f}); of S_expt - floor: {be * 15:+.4f} per 15 deg "
            f"(SE {see * 15:.4f}, t = {be / see:+.2f}).",
            "",
        ]
        incomplete = [r for r in rows if not r.get("completed", True)]
        if incomplete:
            lines += [
                f"{len(incomplete)} case(s) stopped at t_end with a bead still moving: "
                + ", ".join(f"{r['angle']:g} deg seed {r['seed']}" for r in incomplete)
                + " (their beads' places at t_end are used).",
                "",
            ]
        lost = {t["angle"]: np.mean([r["n_lost"] for r in rows if r["angle"] == t["angle"]]) for t in table}
        centre = {t["angle"]: np.mean([_centre(r) for r in rows if r["angle"] == t["angle"]]) for t in table}
        summaries[name] = {t["angle"]: (t, lost[t["angle"]], centre[t["angle"]], rows) for t in table}
        x = np.array([t["angle"] for t in table])
        offset = 0.6 if name == "liggghts" else -0.6
        ax.plot([r["angle"] + offset for r in rows], [r["s_expt"] for r in rows], ".", color=colours[name], alpha=0.35)
        ax.errorbar(
            x + offset,
            [t["mean"] for t in table],
            yerr=[t["se"] for t in table],
            fmt="o-",
            color=colours[name],
            capsize=3,
            label=f"{name}: mean +- SE",
        )
        ax.plot(x + offset, [t["floor"] for t in table], ":", color=colours[name], label=f"{name}: shuffled floor")
    ax.set_xlabel("chute angle (deg)")
    ax.set_ylabel("S_expt (Eq. 1)")
    ax.set_xticks([15, 30, 45, 60])
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    fig.tight_layout()
    fig.savefig(out / "experiment_sweep.png", dpi=130)
    if len(summaries) == 2:
        lines += [
            "## jaxchute against LIGGGHTS",
            "",
            "Per angle: S_expt (jaxchute: mean and seed std over its seeds; LIGGGHTS: each seed), the beads "
            "lost (out of the box or over the rim) and the mean partition of the beads in the box (0 = upstream). "
            "Different seeds on both sides: the means are compared, the difference LIGGGHTS - jaxchute in "
            "units of its combined standard error sqrt(SE_j^2 + SE_L^2) (|z| < 2: consistent).",
            "",
            "| angle (deg) | jaxchute S_expt mean (SE) | LIGGGHTS S_expt per seed | LIGGGHTS mean (SE) | z | "
            "lost jaxchute / LIGGGHTS | mean partition jaxchute / LIGGGHTS |",
            "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for angle, (t, lost_j, centre_j, _) in summaries["jaxchute"].items():
            if angle not in summaries["liggghts"]:
                continue
            _, lost_l, centre_l, rows_l = summaries["liggghts"][angle]
            values = [r["s_expt"] for r in rows_l if r["angle"] == angle]
            t_l = summaries["liggghts"][angle][0]
            z = (t_l["mean"] - t["mean"]) / math.hypot(t["se"], t_l["se"])
            lines.append(
                f"| {angle:g} | {t['mean']:.4f} ({t['se']:.4f}) | {', '.join(f'{v:.4f}' for v in values)} | "
                f"{t_l['mean']:.4f} ({t_l['se']:.4f}) | {z:+.2f} | {lost_j:.1f} / {lost_l:.1f} | "
                f"{centre_j:.2f} / {centre_l:.2f} |"
            )
        lines.append("")
    lines += ["![S_expt against the angle](experiment_sweep.png)", ""]
    (out / "experiment_sweep.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=("run", "liggghts", "report"))
    p.add_argument("--config", default=str(CONFIG))
    p.add_argument("--angles", default="15,30,45,60")
    p.add_argument("--seeds", default="0-9")
    p.add_argument("--set", action="append", default=[], metavar="K=V")
    p.add_argument("--out", default=str(OUT))
    p.add_argument("--decks", default=os.environ.get("TMPDIR", "/tmp") + "/experiment_decks")
    args = p.parse_args()
    {"run": cmd_run, "liggghts": cmd_liggghts, "report": cmd_report}[args.command](args)


if __name__ == "__main__":
    main()
