"""The study's half-pipe as a mesh against the analytic wall, jaxchute's own inflow, over seeds.

    python -m experiments.studies.mesh_vs_analytic [--angles 15,30,45,60] [--seeds 0,1,2,3]
        [--set K=V ...] [--out experiments/results/mesh_vs_analytic.md]

Three walls, each one sweep (angles x seeds) of the packaged paper case: the analytic
half-pipe; the meshes LIGGGHTS's reference runs used (tests/data/meshes: 64 segments, from
the shared reference's make_stl.py); and the meshes `export-liggghts` writes for the case
(its default `pipe_segments`). Per angle and wall: the mean residence (exit) time per species,
the mean exit speed, S and S_w, each as mean +- standard error over the seeds, and whether
each mesh's mean lies within the two walls' combined 2 SE (the seed spread) of the analytic
one. Prints the table and writes it as markdown to --out.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments.common import ROOT, write_report

REFERENCE = (ROOT / "tests/data/meshes/chute_pipe.stl", ROOT / "tests/data/meshes/chute_end.stl")
QUANTITIES = ("residence small (s)", "residence large (s)", "exit speed (m/s)", "S", "S_w")


def per_case(r, large: int) -> dict:
    t, species = np.asarray(r.exit_time), np.asarray(r.exit_species)
    speed = np.linalg.norm(np.asarray(r.exit_velocity), axis=-1)
    release = np.asarray(r.exit_release_time)
    residence = t - release
    return {
        "residence small (s)": float(np.mean(residence[species != large])),
        "residence large (s)": float(np.mean(residence[species == large])),
        "exit speed (m/s)": float(np.mean(speed)),
        "S": float(r.segregation_intensity),
        "S_w": float(r.segregation_intensity_weighted),
    }


def run_wall(config, angles, seeds):
    from jaxchute.config import large_species_index
    from jaxchute.sweep import sweep

    t0 = time.perf_counter()
    results = sweep(config, angles, seeds)
    wall_s = time.perf_counter() - t0
    large = large_species_index(config)
    table = {}
    for k, a in enumerate(angles):
        rows = [per_case(r, large) for r in results[k * len(seeds) : (k + 1) * len(seeds)]]
        table[a] = {q: np.array([row[q] for row in rows]) for q in QUANTITIES}
    return table, wall_s


def mean_se(x):
    return float(np.mean(x)), float(np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else math.nan


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--angles", default="15,30,45,60")
    p.add_argument("--seeds", default="0,1,2,3")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default=str(ROOT / "experiments/results/mesh_vs_analytic.md"))
    a = p.parse_args(argv)
    import jaxchute
    from jaxchute.config import load_config, replace
    from jaxchute.liggghts import write_deck

    jaxchute.configure()
    angles = [float(x) for x in a.angles.split(",")]
    seeds = [int(x) for x in a.seeds.split(",")]
    base = load_config(None, a.set)
    exported = Path(tempfile.mkdtemp(prefix="jaxchute_export_")) / "deck"
    write_deck(base, angles[0], 0, exported)  # its chute_pipe.stl, chute_end.stl: the case's, at any angle
    walls = {
        "analytic": base,
        "reference mesh": replace(base, chute={"walls": "mesh", "mesh": [str(p) for p in REFERENCE]}),
        "export-liggghts mesh": replace(
            base, chute={"walls": "mesh", "mesh": [str(exported / "chute_pipe.stl"), str(exported / "chute_end.stl")]}
        ),
    }
    tables, times = {}, {}
    for name, config in walls.items():
        tables[name], times[name] = run_wall(config, angles, seeds)
        print(f"{name}: {times[name]:.1f} s", flush=True)

    lines = [
        f"# The half-pipe as a mesh against the analytic wall ({len(seeds)} seeds, "
        f"{base.insertion.n_particles} particles)",
        "",
        f"`python -m experiments.studies.mesh_vs_analytic --angles {a.angles} --seeds {a.seeds}"
        + "".join(f" --set {s}" for s in a.set)
        + "`. Mean +- standard error over the seeds; `within` is |mesh - analytic| <= "
        "2 sqrt(SE_mesh^2 + SE_analytic^2).",
        "",
        "| angle | quantity | analytic | reference mesh | within | export-liggghts mesh | within |",
        "| ---: | --- | ---: | ---: | --- | ---: | --- |",
    ]
    n_out = 0
    for angle in angles:
        for q in QUANTITIES:
            m0, s0 = mean_se(tables["analytic"][angle][q])
            cells = [f"{m0:.4g} +- {s0:.2g}"]
            for name in ("reference mesh", "export-liggghts mesh"):
                m, s = mean_se(tables[name][angle][q])
                ok = abs(m - m0) <= 2 * math.hypot(s, s0)
                n_out += not ok
                cells += [f"{m:.4g} +- {s:.2g}", "yes" if ok else "**no**"]
            lines.append(f"| {angle:g} | {q} | " + " | ".join(cells) + " |")
    lines += ["", "Sweep wall times: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()) + "."]
    lines += [f"Rows outside 2 SE: {n_out} of {2 * len(angles) * len(QUANTITIES)}."]
    write_report(a.out, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
