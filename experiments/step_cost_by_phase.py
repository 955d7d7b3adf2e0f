"""The cost of a step through a whole run: wall ms per step of each chunk, against how many
particles wait and flow (does a step cost less when few particles are in play?).

    python experiments/step_cost_by_phase.py [--angle 30] [--set K=V ...]

Runs the packaged case with `run_case` and prints, per kept chunk of ~2000 steps (its
`info["chunks"]`): simulated time, ms per step, list rebuilds in the chunk, and the numbers of
waiting and flowing particles at its end (from the recorded series). The first chunk includes
the compilation.
"""
import argparse

import numpy as np

from jaxchute.config import load_config
from jaxchute.engine import engine_for, run_case
from jaxchute.insertion import make_inflow


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--set", action="append", default=[])
    a = p.parse_args()
    cfg = load_config(None, a.set)
    engine = engine_for(cfg)
    _, _, series, info = run_case(engine, make_inflow(cfg), a.angle)
    step, rebuilds = 0, 0
    for chunk in info["chunks"]:
        at = int(np.searchsorted(series["step"], chunk["step"]))
        flowing = int(series["n_in_chute"][at])
        waiting = engine.n - int(series["n_inserted"][at])
        print(f"t = {chunk['step'] * cfg.run.dt:.2f} s  {chunk['wall_s'] * 1e3 / (chunk['step'] - step):.3f} ms/step  "
              f"rebuilds {chunk['n_rebuilds'] - rebuilds:3d}  waiting {waiting:4d}  flowing {flowing:4d}", flush=True)
        step, rebuilds = chunk["step"], chunk["n_rebuilds"]
    print(f"total {info['wall_time_s']:.1f} s, {info['n_overflows']} overflow reruns and "
          f"{info['n_reach_reruns']} reach reruns (not listed); compiled subset sizes "
          f"{sorted({key[0] for key in engine.compiled})}")


if __name__ == "__main__":
    main()
