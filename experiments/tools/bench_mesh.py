"""The study's chute as a mesh against the analytic half-pipe, side by side in one sitting.

    python -m experiments.tools.bench_mesh [--angles 30] [--seeds 0] [--set K=V ...] [--out FILE.md]

For each angle and seed, the packaged paper case runs with `chute.walls = "half-pipe"` and with
`chute.walls = "mesh"` on the meshes LIGGGHTS's reference runs used (tests/data/meshes: the
64-segment pipe and its end fan), alternately, each twice in this process (the first compiles;
"compiled" is the second). Printed per run: wall seconds, steps, particle-steps per second
(all N particles every step), the ratio mesh / analytic of the compiled times, and per case the
mean residence (exit) time per species, the mean exit speed, S and S_w, the particles exited
and lost, so that the two walls' results can be set side by side. Also the process's CPU
seconds of each run (all its threads), less disturbed than wall seconds by other jobs on a
shared machine, and their ratio.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from experiments.common import ROOT

MESHES = (ROOT / "tests/data/meshes/chute_pipe.stl", ROOT / "tests/data/meshes/chute_end.stl")


def one_run(config, angle, seed):
    import jaxchute

    t0, c0 = time.perf_counter(), time.process_time()
    r = jaxchute.simulate(config, angle_deg=angle, seed=seed, remember=True, compile_ahead=True)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    steps = int(r.extra_attrs["n_steps"])
    t = np.asarray(r.exit_time)
    species = np.asarray(r.exit_species)
    row = {
        "wall_s": wall,
        "cpu_s": cpu,
        "steps": steps,
        "particle_steps_per_s": steps * config.insertion.n_particles / wall,
        "n_exited": int(r.n_exited),
        "n_lost": int(r.n_lost),
        "S": float(r.segregation_intensity),
        "S_w": float(r.segregation_intensity_weighted),
        "v_exit": float(np.mean(np.linalg.norm(np.asarray(r.exit_velocity), axis=1))),
    }
    for k, s in enumerate(config.species):
        row[f"t_exit_{s.name}"] = float(np.mean(t[species == k]))
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--angles", default="30")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    parser.add_argument("--out", default="")
    args = parser.parse_args(argv)
    import jaxchute

    jaxchute.configure()
    mesh_sets = ['chute.walls="mesh"', f'chute.mesh=["{MESHES[0]}", "{MESHES[1]}"]']
    configs = {
        "analytic": jaxchute.load_config(None, args.overrides),
        "mesh": jaxchute.load_config(None, [*args.overrides, *mesh_sets]),
    }
    lines = [f"# The study's chute as a mesh against the analytic half-pipe ({time.strftime('%Y-%m-%d')})", ""]
    lines += [f"`python -m experiments.tools.bench_mesh {' '.join(argv if argv is not None else sys.argv[1:])}`", ""]
    head = "| angle | seed | walls | run | wall s | CPU s | steps | M particle-steps/s | exited | lost | "
    names = [s.name for s in configs["analytic"].species]
    head += " | ".join(f"t_exit {n} (s)" for n in names) + " | v_exit (m/s) | S | S_w |"
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    ratios = []
    for angle in [float(a) for a in args.angles.split(",")]:
        for seed in [int(s) for s in args.seeds.split(",")]:
            compiled = {}
            for label in ("first", "compiled"):
                for walls in ("analytic", "mesh"):
                    row = one_run(configs[walls], angle, seed)
                    if label == "compiled":
                        compiled[walls] = row["wall_s"], row["cpu_s"]
                    times = " | ".join(f"{row[f't_exit_{n}']:.4f}" for n in names)
                    line = (
                        f"| {angle:g} | {seed} | {walls} | {label} | {row['wall_s']:.1f} | {row['cpu_s']:.1f} | "
                        f"{row['steps']} | "
                        f"{row['particle_steps_per_s'] / 1e6:.2f} | {row['n_exited']} | {row['n_lost']} | {times} | "
                        f"{row['v_exit']:.3f} | {row['S']:.3f} | {row['S_w']:.3f} |"
                    )
                    print(line, flush=True)
                    lines.append(line)
            ratios.append((angle, seed, *(m / a for m, a in zip(compiled["mesh"], compiled["analytic"]))))
    lines += ["", "| angle | seed | compiled time mesh / analytic: wall | CPU |", "|---|---|---|---|"]
    lines += [f"| {a:g} | {s} | {r:.2f} | {c:.2f} |" for a, s, r, c in ratios]
    print("\n".join(lines[-len(ratios) - 3 :]))
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
