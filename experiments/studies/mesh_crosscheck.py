"""The study's chute as LIGGGHTS's own meshes and as the analytic half-pipe, both against
LIGGGHTS's reference runs, replaying LIGGGHTS's inflow.

    python -m experiments.studies.mesh_crosscheck [--angles 30,60] [--sets A,B] [--runs runs/mesh_crosscheck]
        [--reference tests/data] [--out experiments/results/mesh_crosscheck.md]

For each angle and LIGGGHTS seed set, jaxchute runs the packaged paper case with
`insertion.replay` = that run's `insert_<angle>_<set>.csv` (LIGGGHTS's own release times and
places), once with `chute.walls = "half-pipe"` and once with `chute.walls = "mesh"` on the
meshes the reference runs used (tests/data/meshes). Each walls' runs are then compared with
LIGGGHTS's by experiments/tools/compare_liggghts.py (exits, losses, exit and residence times per
species, exit speeds, S, S_w, each with its allowed difference). Runs are cached in --runs.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from experiments.common import ROOT

MESHES = (ROOT / "tests/data/meshes/chute_pipe.stl", ROOT / "tests/data/meshes/chute_end.stl")
WALLS = {
    "half-pipe": [],
    "mesh": ['chute.walls="mesh"', f'chute.mesh=["{MESHES[0]}", "{MESHES[1]}"]'],
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--angles", default="30,60")
    ap.add_argument("--sets", default="A,B")
    ap.add_argument("--runs", default="runs/mesh_crosscheck")
    ap.add_argument("--reference", default=str(ROOT / "tests" / "data"))  # tests/data/README.md
    ap.add_argument("--out", default="experiments/results/mesh_crosscheck.md")
    a = ap.parse_args(argv)
    runs = Path(a.runs)
    runs.mkdir(parents=True, exist_ok=True)
    title = "The study's chute: LIGGGHTS's meshes and the analytic half-pipe against LIGGGHTS"
    report = [f"# {title} ({time.strftime('%Y-%m-%d')})"]
    report += ["", f"`python -m experiments.studies.mesh_crosscheck --angles {a.angles} --sets {a.sets}`", ""]
    for angle in a.angles.split(","):
        for walls, sets in WALLS.items():
            files = []
            for s in a.sets.split(","):
                inflow = Path(a.reference) / "liggghts" / f"insert_{angle}_{s}.csv"
                out = runs / f"{walls}_{angle}_{s}.h5"
                if not out.exists():
                    cmd = [sys.executable, "-m", "jaxchute", "run", "--angle", angle, "--out", str(out)]
                    for v in [f'insertion.replay="{inflow}"', *sets]:
                        cmd += ["--set", v]
                    t0 = time.perf_counter()
                    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                    print(f"{walls} {angle} {s}: {time.perf_counter() - t0:.1f} s", flush=True)
                files.append(str(out))
            done = subprocess.run(
                [
                    sys.executable,
                    str(ROOT / "experiments/tools/compare_liggghts.py"),
                    *files,
                    "--angle",
                    angle,
                    "--reference",
                    a.reference,
                ],
                capture_output=True,
                text=True,
            )
            report += [f"## {angle} degrees, walls {walls} (compare_liggghts exit status {done.returncode})", ""]
            report += [done.stdout.strip(), ""]
    Path(a.out).write_text("\n".join(report) + "\n")
    print("\n".join(report))


if __name__ == "__main__":
    main()
