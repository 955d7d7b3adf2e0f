"""Does the dense case's residence gap to LIGGGHTS come from the facets? jaxchute on the mesh
LIGGGHTS runs against jaxchute on the analytic half-pipe, the same particles.

    python -m experiments.studies.dense_gap_mesh [--seeds 0,1,2] [--out experiments/results/dense_gap_mesh.md]

The dense case of docs/measurements.md ("The stream inflow"): the paper case at 30 degrees
with e = mu = 0.5 for particles and walls, 2000 particles, each seed replaying the inflow
LIGGGHTS's run of it inserted (tests/data/liggghts/insert_dense30_sS.csv). jaxchute runs it
on the analytic half-pipe and on the meshes `export-liggghts` writes for it (the half-pipe of
`pipe_segments` facets around and its end, what LIGGGHTS's run had), with LIGGGHTS 3.8's mesh
contact rules (mesh.py). Per seed and wall: the mean residence time (exit - release) per
species; the paired difference mesh - analytic per seed, and its mean +- SE over the seeds.
The LIGGGHTS runs of these inflows were 7.6 / 8.1 ms slower than jaxchute's analytic replays.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments.common import ROOT, write_report

DENSE = {"material": {"restitution": 0.5, "friction": 0.5}, "wall": {"restitution": 0.5, "friction": 0.5}}
ANGLE = 30.0


def residence(r, large: int) -> tuple[float, float]:
    """Mean residence time (s) of the small and the large beads that exited."""
    t = np.asarray(r.exit_time) - np.asarray(r.exit_release_time)
    species = np.asarray(r.exit_species)
    return float(np.mean(t[species != large])), float(np.mean(t[species == large]))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--out", default=str(ROOT / "experiments/results/dense_gap_mesh.md"))
    a = p.parse_args(argv)
    import jaxchute
    from jaxchute.config import large_species_index, load_config, replace
    from jaxchute.liggghts import pipe_segments, write_deck

    jaxchute.configure()
    seeds = [int(s) for s in a.seeds.split(",")]
    base = replace(load_config(None), **DENSE)
    deck = Path(tempfile.mkdtemp(prefix="jaxchute_dense_")) / "deck"
    write_deck(base, ANGLE, 0, deck)
    meshes = [str(deck / "chute_pipe.stl"), str(deck / "chute_end.stl")]
    large = large_species_index(base)
    rows, walls_s = [], {"analytic": 0.0, "mesh": 0.0}
    for seed in seeds:
        replay = str(ROOT / f"tests/data/liggghts/insert_dense30_s{seed}.csv")
        case = replace(base, insertion={"replay": replay})
        row = {"seed": seed}
        for wall, config in (("mesh", replace(case, chute={"walls": "mesh", "mesh": meshes})), ("analytic", case)):
            t0 = time.perf_counter()
            r = jaxchute.simulate(config, angle_deg=ANGLE, seed=seed, remember=True)
            walls_s[wall] += time.perf_counter() - t0
            row[wall] = residence(r, large)
            row[f"{wall}_exited"] = int(r.n_exited)
            print(seed, wall, row[wall], f"{time.perf_counter() - t0:.0f} s", flush=True)
        rows.append(row)
    diff = np.array([[m - n for m, n in zip(r["mesh"], r["analytic"])] for r in rows])  # (seeds, 2)
    mean = diff.mean(axis=0)
    se = diff.std(axis=0, ddof=1) / math.sqrt(len(rows)) if len(rows) > 1 else np.full(2, math.nan)
    lines = [
        "# The dense case on LIGGGHTS's mesh against the analytic half-pipe, the same particles",
        "",
        f"`python -m experiments.studies.dense_gap_mesh --seeds {a.seeds}`: 30 degrees, e = mu = 0.5, each seed "
        f"replaying LIGGGHTS's inflow; the mesh export-liggghts writes ({pipe_segments(base)} facets around).",
        "",
        "| seed | residence small, analytic (s) | mesh (s) | residence large, analytic (s) | mesh (s) | "
        "mesh - analytic small / large (ms) | exited analytic / mesh |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r, d in zip(rows, diff):
        lines.append(
            f"| {r['seed']} | {r['analytic'][0]:.4f} | {r['mesh'][0]:.4f} | {r['analytic'][1]:.4f} | "
            f"{r['mesh'][1]:.4f} | {1e3 * d[0]:+.1f} / {1e3 * d[1]:+.1f} | "
            f"{r['analytic_exited']} / {r['mesh_exited']} |"
        )
    lines += [
        "",
        f"Mesh - analytic, mean +- SE over the seeds: {1e3 * mean[0]:+.1f} +- {1e3 * se[0]:.1f} ms (small), "
        f"{1e3 * mean[1]:+.1f} +- {1e3 * se[1]:.1f} ms (large); LIGGGHTS - jaxchute analytic on these "
        "inflows (docs/measurements.md): +7.6 / +8.1 ms.",
        f"Run times: analytic {walls_s['analytic']:.0f} s, mesh {walls_s['mesh']:.0f} s.",
    ]
    write_report(a.out, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
