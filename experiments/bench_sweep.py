"""A sweep of angles as one vmapped program against the same cases run one after another.

    python experiments/bench_sweep.py [--angles 15,30,45,60] [--seeds 0] [--t-end 0.3] [--precision float32]

Both are compiled first (a 0.02 s warm-up of each); then the sweep and the sequential runs of
the packaged case are timed, and the script prints both times, their ratio, and the neighbour
rebuild counts (the batch's, and each case's alone).
"""
import argparse
import time

import jaxchute
from jaxchute.sweep import sweep


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--angles", default="15,30,45,60")
    p.add_argument("--seeds", default="0")
    p.add_argument("--t-end", type=float, default=0.3)
    p.add_argument("--precision", default="float32")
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
    t0 = time.perf_counter()
    singles = [jaxchute.simulate(cfg, angle_deg=an, seed=s) for an in angles for s in seeds]
    t_seq = time.perf_counter() - t0
    print(f"{len(singles)} cases, t_end {a.t_end} s, {cfg.insertion.n_particles} particles, {a.precision}: "
          f"vmapped sweep {t_batch:.1f} s, one after another {t_seq:.1f} s, ratio {t_seq / t_batch:.2f}")
    print(f"rebuilds: batch {batch[0].extra_attrs['sweep_batch_rebuilds']}, cases alone "
          f"{[r.extra_attrs['n_rebuilds'] for r in singles]}")


if __name__ == "__main__":
    main()
