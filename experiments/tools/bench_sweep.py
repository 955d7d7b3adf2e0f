"""A sweep of angles as one vmapped program, the same cases one after another, and LIGGGHTS.

    python -m experiments.tools.bench_sweep [--angles 15,30,45,60] [--seeds 0] [--t-end 0.5]
                                      [--precision float32] [--cpu-devices 2] [--sharded-only]
                                      [--no-liggghts] [--liggghts-at-a-time 2] [--json FILE]

All on the packaged case (2000 particles) cut at `--t-end` s of simulated time (a case that ends
earlier stops there; `--t-end 4` runs every case to its end), in one sitting on one machine:

- jaxchute's vmapped sweep on one device with every case side by side, and the same cases one
  after another with `jaxchute.simulate` (both compiled first by a whole sweep and run, so
  compile time is not counted; `--sharded-only` skips these two);
- the sweep sharded over `--cpu-devices` XLA CPU devices (one per core: what
  XLA_FLAGS=--xla_force_host_platform_device_count=2 gives `jaxchute sweep` on this machine),
  one slot per device, each slot taking the next case when its case ends; timed on its first
  run (compiling, from an empty compilation cache) and "compiled": the faster of two more runs
  (the second may compile the sizes whose fitted room changed);
- where Debian's `liggghts` is installed, LIGGGHTS serial running the exported deck on the same
  angles with the same particle count and stop time, `--liggghts-at-a-time` processes side by
  side (default 2: both cores busy, as the sharded sweep keeps them; 1: one after another)
  (experiments/tools/bench_liggghts.py; its deck stops at --t-end, or earlier once every particle
  has left).

Prints wall seconds, the neighbour rebuilds (the batch's and each case's alone) and the ratios
of times.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jaxchute
from jaxchute.sweep import sweep


def liggghts_cases(angles, n_particles, t_end, at_a_time=1):
    """Wall seconds of LIGGGHTS running each angle, `at_a_time` processes side by side, and of
    them all."""
    from experiments.tools.bench_liggghts import run_liggghts_case

    def one(angle):
        work = Path(tempfile.mkdtemp(prefix="bench_sweep_liggghts_"))
        try:
            return run_liggghts_case(angle, n_particles, t_end, work)["wall_s"]
        finally:
            shutil.rmtree(work, ignore_errors=True)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=at_a_time) as pool:
        walls = list(pool.map(one, angles))
    return walls, time.perf_counter() - t0


_SHARDED = """
import json, sys, time
import jaxchute
jaxchute.configure()
from jaxchute.sweep import sweep
angles, seeds, overrides = json.loads(sys.argv[1])
cfg = jaxchute.load_config(None, overrides)
walls = []
for _ in range(3):
    t0 = time.perf_counter()
    batch = sweep(cfg, angles, seeds, remember=True, compile_ahead=True)  # as `jaxchute sweep` runs it
    walls.append(time.perf_counter() - t0)
print("JSON" + json.dumps([walls, batch[0].extra_attrs["sweep_n_devices"]]))
"""


def sharded_sweep(angles, seeds, overrides, n_devices):
    """Wall seconds of the vmapped sweep sharded over `n_devices` CPU devices (a subprocess:
    XLA's device count is fixed when jax starts), three times: the first run compiles its chunks
    (the compilation cache starts empty) and learns its lists' room, the second starts from the
    room fitted to that need (compiling the sizes whose room changed), the third finds everything
    compiled. Returns the three walls."""
    env = dict(
        os.environ,
        XLA_FLAGS=f"--xla_force_host_platform_device_count={n_devices}",
        JAX_PLATFORMS="cpu",
        JAXCHUTE_CACHE_DIR=tempfile.mkdtemp(prefix="bench_sweep_xla_"),
    )
    out = subprocess.run(
        [sys.executable, "-c", _SHARDED, json.dumps([angles, seeds, overrides])],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    walls, used = json.loads(next(x for x in out.splitlines() if x.startswith("JSON"))[4:])
    assert used == n_devices, used
    return walls


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--angles", default="15,30,45,60")
    p.add_argument("--seeds", default="0")
    p.add_argument("--t-end", type=float, default=0.5)
    p.add_argument("--precision", default="float32")
    p.add_argument("--no-liggghts", action="store_true")
    p.add_argument("--liggghts-at-a-time", type=int, default=2, help="LIGGGHTS processes side by side (default 2)")
    p.add_argument(
        "--cpu-devices",
        type=int,
        default=2,
        help="also time the sweep sharded over this many CPU devices (0: skip; default 2)",
    )
    p.add_argument("--json", help="also write the numbers here")
    p.add_argument(
        "--sharded-only",
        action="store_true",
        help="skip the one-device rows (the vmapped sweep and the cases one after another)",
    )
    a = p.parse_args(argv)
    jaxchute.configure()  # JAXCHUTE_REPRODUCIBLE=1 for reproducible mode
    angles = [float(x) for x in a.angles.split(",")]
    seeds = [int(x) for x in a.seeds.split(",")]
    prec = f'run.precision="{a.precision}"'
    cfg = jaxchute.load_config(None, [prec, f"run.t_end={a.t_end}"])
    rows, batch, singles, t_seq = [], None, [], None
    cases, n = len(angles) * len(seeds), cfg.insertion.n_particles
    if not a.sharded_only:
        # compiled first: a short sweep and run compile the first subset sizes, a whole sweep the rest
        side_by_side = len(angles) * len(seeds)  # every case in a slot of its own
        sweep(cfg, angles, seeds, batch_size=side_by_side)
        jaxchute.simulate(cfg, angle_deg=angles[0], seed=seeds[0])
        t0 = time.perf_counter()
        batch = sweep(cfg, angles, seeds, batch_size=side_by_side)
        t_batch = time.perf_counter() - t0
        print(f"vmapped sweep: {t_batch:.1f} s", flush=True)
        t0 = time.perf_counter()
        singles = [jaxchute.simulate(cfg, angle_deg=an, seed=s) for an in angles for s in seeds]
        t_seq = time.perf_counter() - t0
        print(f"one after another: {t_seq:.1f} s", flush=True)
        rows = [
            ("jaxchute vmapped sweep, every case side by side, 1 device (compiled)", t_batch),
            ("jaxchute one after another (compiled)", t_seq),
        ]
    if a.cpu_devices > 1:
        walls = sharded_sweep(angles, seeds, [prec, f"run.t_end={a.t_end}"], a.cpu_devices)
        first, compiled = walls[0], min(walls[1:])  # compiled: the faster of the two later runs
        print(f"sharded sweep: runs {', '.join(f'{w:.1f}' for w in walls)} s", flush=True)
        rows += [
            (f"jaxchute vmapped sweep sharded over {a.cpu_devices} CPU devices (first run, compiling)", first),
            (f"jaxchute vmapped sweep sharded over {a.cpu_devices} CPU devices (compiled)", compiled),
        ]
    lig = None
    if not a.no_liggghts and shutil.which("liggghts"):
        walls, lig = liggghts_cases(angles, n, a.t_end, a.liggghts_at_a_time)
        lig *= len(seeds)
        at = "one after another" if a.liggghts_at_a_time == 1 else f"{a.liggghts_at_a_time} cases at a time"
        rows.append((f"LIGGGHTS serial, {at}", lig))
        print(
            f"LIGGGHTS per angle (s): {[round(w, 1) for w in walls]}"
            + (f", times {len(seeds)} seeds" if len(seeds) > 1 else "")
        )
    print(f"{cases} cases ({a.angles} deg x seeds {a.seeds}), t_end {a.t_end} s, {n} particles, {a.precision}")
    print("| run | wall s | one-after-another jaxchute / this | LIGGGHTS / this |")
    print("|---|---|---|---|")
    for name, wall in rows:
        ratio = f"{lig / wall:.2f}" if lig else "n/a"
        seq = f"{t_seq / wall:.2f}" if t_seq else "n/a"
        print(f"| {name} | {wall:.1f} | {seq} | {ratio} |")
    rebuilds = {}
    if batch:
        rebuilds = {
            "rebuilds_batch": batch[0].extra_attrs["n_rebuilds"],
            "rebuilds_alone": [r.extra_attrs["n_rebuilds"] for r in singles],
        }
        print(f"neighbour rebuilds: batch {rebuilds['rebuilds_batch']}, cases alone {rebuilds['rebuilds_alone']}")
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "cases": cases, "t_end": a.t_end, "n": n, **rebuilds}))


if __name__ == "__main__":
    main()
