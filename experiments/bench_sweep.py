"""A sweep of angles as one vmapped program, the same cases one after another, and LIGGGHTS.

    python experiments/bench_sweep.py [--angles 15,30,45,60] [--seeds 0] [--t-end 0.5]
                                      [--precision float32] [--cpu-devices 2] [--no-liggghts] [--json FILE]

All on the packaged case (2000 particles) cut at `--t-end` s of simulated time, in one sitting on
one machine: jaxchute's vmapped sweep and the same cases run one after another with
`jaxchute.simulate` (both compiled first by a 0.02 s warm-up, so compile time is not counted),
the sweep again sharded over `--cpu-devices` XLA CPU devices (one per core: what
XLA_FLAGS=--xla_force_host_platform_device_count=2 gives `jaxchute sweep` on this machine), then, where Debian's `liggghts` is installed, LIGGGHTS serial running the reference deck on the
same angles with the same particle count and stop time (experiments/bench_liggghts.py; its deck
checks the stop time every 0.05 s, so keep --t-end a multiple of 0.05). Prints wall seconds,
particle-steps per second (all N for every step), the neighbour rebuilds (the batch's and each
case's alone) and the ratios of times.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jaxchute
from jaxchute.sweep import sweep

sys.path.insert(0, str(Path(__file__).resolve().parent))


def liggghts_cases(angles, n_particles, t_end):
    """Wall seconds of LIGGGHTS running each angle, one after another."""
    from bench_liggghts import run_liggghts_case

    walls = []
    for angle in angles:
        work = Path(tempfile.mkdtemp(prefix="bench_sweep_liggghts_"))
        try:
            walls.append(run_liggghts_case(angle, n_particles, t_end, work)["wall_s"])
        finally:
            shutil.rmtree(work, ignore_errors=True)
    return walls


_SHARDED = """
import json, sys, time
import jaxchute
from jaxchute.sweep import sweep
angles, seeds, overrides = json.loads(sys.argv[1])
cfg = jaxchute.load_config(None, overrides)
sweep(jaxchute.load_config(None, overrides + ["run.t_end=0.02"]), angles, seeds)
t0 = time.perf_counter()
batch = sweep(cfg, angles, seeds)
print("JSON" + json.dumps([time.perf_counter() - t0, batch[0].extra_attrs["sweep_n_devices"]]))
"""


def sharded_sweep(angles, seeds, overrides, n_devices):
    """Wall seconds of the vmapped sweep sharded over `n_devices` CPU devices (a subprocess:
    XLA's device count is fixed when jax starts); compiled first, as the others."""
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n_devices}", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", _SHARDED, json.dumps([angles, seeds, overrides])], env=env,
                         capture_output=True, text=True, check=True).stdout
    wall, used = json.loads(next(x for x in out.splitlines() if x.startswith("JSON"))[4:])
    assert used == n_devices, used
    return wall


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--angles", default="15,30,45,60")
    p.add_argument("--seeds", default="0")
    p.add_argument("--t-end", type=float, default=0.5)
    p.add_argument("--precision", default="float32")
    p.add_argument("--no-liggghts", action="store_true")
    p.add_argument("--cpu-devices", type=int, default=2,
                   help="also time the sweep sharded over this many CPU devices (0: skip; default 2)")
    p.add_argument("--json", help="also write the numbers here")
    a = p.parse_args(argv)
    angles = [float(x) for x in a.angles.split(",")]
    seeds = [int(x) for x in a.seeds.split(",")]
    prec = f'run.precision="{a.precision}"'
    cfg = jaxchute.load_config(None, [prec, f"run.t_end={a.t_end}"])
    warm = jaxchute.load_config(None, [prec, "run.t_end=0.02"])
    sweep(warm, angles, seeds)
    jaxchute.simulate(warm, angle_deg=angles[0], seed=seeds[0])
    t0 = time.perf_counter()
    batch = sweep(cfg, angles, seeds)
    t_batch = time.perf_counter() - t0
    print(f"vmapped sweep: {t_batch:.1f} s", flush=True)
    t0 = time.perf_counter()
    singles = [jaxchute.simulate(cfg, angle_deg=an, seed=s) for an in angles for s in seeds]
    t_seq = time.perf_counter() - t0
    print(f"one after another: {t_seq:.1f} s", flush=True)
    n, steps = cfg.insertion.n_particles, batch[0].extra_attrs["n_steps"]
    rows = [("jaxchute vmapped sweep", t_batch), ("jaxchute one after another", t_seq)]
    if a.cpu_devices > 1:
        rows.append((f"jaxchute vmapped sweep sharded over {a.cpu_devices} CPU devices",
                     sharded_sweep(angles, seeds, [prec, f"run.t_end={a.t_end}"], a.cpu_devices)))
    lig = None
    if not a.no_liggghts and shutil.which("liggghts"):
        walls = liggghts_cases(angles, n, a.t_end)
        lig = sum(walls) * len(seeds)
        rows.append(("LIGGGHTS serial, one after another", lig))
        print(f"LIGGGHTS per angle (s): {[round(w, 1) for w in walls]}"
              + (f", times {len(seeds)} seeds" if len(seeds) > 1 else ""))
    cases = len(singles)
    print(f"{cases} cases ({a.angles} deg x seeds {a.seeds}), t_end {a.t_end} s ({steps} steps), {n} particles, "
          f"{a.precision}")
    print("| run | wall s | particle-steps/s (all N) | one-after-another jaxchute / this | LIGGGHTS / this |")
    print("|---|---|---|---|---|")
    for name, wall in rows:
        ratio = f"{lig / wall:.2f}" if lig else "n/a"
        print(f"| {name} | {wall:.1f} | {cases * n * steps / wall:.3g} | {t_seq / wall:.2f} | {ratio} |")
    print(f"neighbour rebuilds: batch {batch[0].extra_attrs['sweep_batch_rebuilds']}, cases alone "
          f"{[r.extra_attrs['n_rebuilds'] for r in singles]}")
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "cases": cases, "steps": steps, "n": n,
                                            "rebuilds_batch": batch[0].extra_attrs["sweep_batch_rebuilds"],
                                            "rebuilds_alone": [r.extra_attrs["n_rebuilds"] for r in singles]}))


if __name__ == "__main__":
    main()
