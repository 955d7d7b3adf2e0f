"""The README's main job, timed as a user meets it: first with an empty compilation cache, then again.

    python -m experiments.tools.main_job [--runs 2] [--keep DIR]

Runs `jaxchute sweep --angles 15,30,45,60 --seeds 0,1,2 --set insertion.n_particles=100 --out
study.h5 --figures study_figures` (the README's main set-up command without its `pip install`)
in a fresh folder with a compilation cache of its own (JAXCHUTE_CACHE_DIR, empty at the first
run), `--runs` times one after another, and prints each run's wall time (the whole process:
Python's start, imports, compiling or loading, the sweep, the file and the figures) and the
sweep's own time as the command reports it ("done in ... s").
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMAND = [
    "sweep",
    "--angles",
    "15,30,45,60",
    "--seeds",
    "0,1,2",
    "--set",
    "insertion.n_particles=100",
    "--out",
    "study.h5",
    "--figures",
    "study_figures",
    "--overwrite",
]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=2, help="runs one after another (the first with an empty cache)")
    p.add_argument("--keep", help="work in this folder and keep it (default: a temporary one, removed)")
    a = p.parse_args(argv)
    work = Path(a.keep or tempfile.mkdtemp(prefix="main_job_"))
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, JAXCHUTE_CACHE_DIR=str(work / "cache"))
    shutil.rmtree(work / "cache", ignore_errors=True)
    print("| run | cache | wall s (whole command) | sweep s (as reported) |")
    print("|---|---|---|---|")
    try:
        for i in range(a.runs):
            t0 = time.perf_counter()
            p_ = subprocess.run(
                [sys.executable, "-m", "jaxchute", *COMMAND], cwd=work, env=env, capture_output=True, text=True
            )
            wall = time.perf_counter() - t0
            if p_.returncode != 0:
                sys.exit(f"run {i + 1} failed ({p_.returncode}):\n{p_.stderr[-3000:]}")
            done = re.search(r"sweep: done in ([\d.]+) s", p_.stderr)
            cache = "empty" if i == 0 else "warm"
            print(f"| {i + 1} | {cache} | {wall:.1f} | {done[1] if done else '?'} |", flush=True)
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
