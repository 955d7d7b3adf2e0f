"""Speed of jaxchute against LIGGGHTS serial on the study's case, in one sitting.

    python -m experiments.tools.bench [--angle 30] [--seed 0] [--precisions float32,float64] [--no-liggghts]

For each precision, jaxchute runs the whole packaged case (2000 particles, until every particle
has left) three times in one process, as `jaxchute run` does (its larger subset sizes compiled in
the background, the lists' room kept beside the compilation cache): the first run compiles its
chunks (one per subset size of the particles in play, jaxchute/in_play.py; the compilation cache
starts empty) and learns the room of its lists; "compiled" is the faster of the next two (the
second compiles the sizes whose fitted room changed, the third finds everything compiled); then
LIGGGHTS (Debian's `liggghts`) runs the same case, if installed (bench_liggghts.py: the deck of
export-liggghts, 64 facets). Printed per code: steps, wall seconds,
particle-steps per second counted two ways (all N particles for every step; only the particles in
the chute / domain, as LIGGGHTS's figure in the reference data's README, tests/data/README.md), and the ratio of times
to finish the case (LIGGGHTS time / jaxchute time: above 1 means jaxchute is faster), and a
first run's compile overhead: its extra time over the compiled run, in % of the compiled run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def bench_jaxchute(angle, seed, precision, overrides=()):
    """Three runs of the case in this process: the first compiles its chunks (one per subset size
    of particles in play; the compilation cache is an empty folder, see main) and learns the room
    of its lists; the second starts from the room fitted to that need (room.py), which compiles
    the sizes whose room changed; the third finds everything compiled. Rows: the first run and
    the faster of the other two ("compiled", both walls kept in "walls_s"). `overrides`: config
    `--set` values on top of the paper case."""
    import jaxchute

    cfg = jaxchute.load_config(None, [f'run.precision="{precision}"', *overrides])
    rows = []
    for label, runs in (("first run, compiling", 1), ("compiled", 2)):
        walls = []
        for _ in range(runs):
            t0 = time.perf_counter()
            r = jaxchute.simulate(cfg, angle_deg=angle, seed=seed, remember=True, compile_ahead=True)
            walls.append(time.perf_counter() - t0)
        wall = min(walls)
        steps = r.extra_attrs["n_steps"]
        n_in = np.asarray(r.series["n_in_chute"], float)
        in_chute_steps = float(np.sum(n_in) * cfg.run.record_every)
        rows.append(
            {
                "code": f"jaxchute {precision} ({label})",
                "steps": steps,
                "wall_s": wall,
                "walls_s": walls,
                "all_particle_steps_per_s": cfg.insertion.n_particles * steps / wall,
                "in_domain_particle_steps_per_s": in_chute_steps / wall,
                "n_exited": r.n_exited,
                "n_lost": r.n_lost,
                "n_rebuilds": r.extra_attrs["n_rebuilds"],
                "capacities": [
                    r.extra_attrs["neighbor_capacity"],
                    r.extra_attrs["cell_capacity"],
                    r.extra_attrs["contact_capacity"],
                ],
            }
        )
    return rows


def bench_liggghts(angle, n_particles):
    from experiments.tools.bench_liggghts import run_liggghts_case

    work = Path(tempfile.mkdtemp(prefix="bench_liggghts_"))
    try:
        r = run_liggghts_case(angle, n_particles, 4.0, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {
        "code": "LIGGGHTS serial",
        "steps": r["steps"],
        "wall_s": r["wall_s"],
        "cpu_s": r["cpu_s"],
        "all_particle_steps_per_s": n_particles * r["steps"] / r["wall_s"],
        "in_domain_particle_steps_per_s": r["particle_steps"] / r["wall_s"],
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precisions", default="float32,float64")
    p.add_argument("--no-liggghts", action="store_true")
    p.add_argument("--json", help="also write the rows here")
    p.add_argument("--set", action="append", default=[], metavar="K=V", help="config override (with --no-liggghts)")
    a = p.parse_args(argv)
    if a.set and not a.no_liggghts:
        p.error("--set changes the case, but LIGGGHTS runs the paper case: add --no-liggghts")
    os.environ["JAXCHUTE_CACHE_DIR"] = tempfile.mkdtemp(prefix="bench_xla_")  # nothing compiled yet
    import jaxchute

    jaxchute.configure()  # float64 available; JAXCHUTE_REPRODUCIBLE=1 for reproducible mode
    rows = [row for prec in a.precisions.split(",") for row in bench_jaxchute(a.angle, a.seed, prec, a.set)]
    for row in rows:
        print(json.dumps(row), file=sys.stderr)
    if not a.no_liggghts and shutil.which("liggghts"):
        rows.append(bench_liggghts(a.angle, 2000))
    reference = next((r for r in rows if r["code"].startswith("LIGGGHTS")), None)
    print(
        "| code | steps | wall s | particle-steps/s (all N) | particle-steps/s (in chute/domain) | "
        "LIGGGHTS time / this time |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows:
        ratio = f"{reference['wall_s'] / r['wall_s']:.2f}" if reference else "n/a"
        print(
            f"| {r['code']} | {r['steps']} | {r['wall_s']:.1f} | {r['all_particle_steps_per_s']:.3g} | "
            f"{r['in_domain_particle_steps_per_s']:.3g} | {ratio} |"
        )
    for first, compiled in zip(rows[::2], rows[1::2]):
        if "first run" in first["code"]:
            extra = first["wall_s"] - compiled["wall_s"]
            share = 100 * extra / compiled["wall_s"]
            print(f"{first['code']}: compile overhead {extra:.1f} s, {share:.0f} % of the compiled run")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
