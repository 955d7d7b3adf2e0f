"""The cost of a step through a whole run: wall ms per step of each chunk, against how many
particles wait and flow (does a step cost less when few particles are in play?).

    python -m experiments.tools.step_cost_by_phase [--angle 30] [--set K=V ...]

Runs the packaged case through the driver and prints, per kept chunk of ~2000 steps (its
`CaseRun.chunks`): simulated time, ms per step, list rebuilds in the chunk, and the numbers of
waiting and flowing particles at its end (from the recorded series). The first chunk includes
the compilation.
"""

import argparse

import numpy as np

import jaxchute
from jaxchute import driver
from jaxchute.chunk import PROGRAMS
from jaxchute.config import load_config
from jaxchute.insertion import make_inflow
from jaxchute.model import build, case_inputs


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--set", action="append", default=[])
    a = p.parse_args()
    jaxchute.configure()
    cfg = load_config(None, a.set)
    model = build(cfg)
    (run,), _ = driver.run(model, [driver.Case(case_inputs(model, a.angle), make_inflow(cfg))])
    series = run.series
    step, rebuilds = 0, 0
    for chunk in run.chunks:
        at = int(np.searchsorted(series["step"], chunk["step"]))
        flowing = int(series["n_in_chute"][at])
        waiting = model.n - int(series["n_inserted"][at])
        print(
            f"t = {chunk['step'] * cfg.run.dt:.2f} s  {chunk['wall_s'] * 1e3 / (chunk['step'] - step):.3f} ms/step  "
            f"rebuilds {chunk['n_rebuilds'] - rebuilds:3d}  waiting {waiting:4d}  flowing {flowing:4d}",
            flush=True,
        )
        step, rebuilds = chunk["step"], chunk["n_rebuilds"]
    print(
        f"total {run.wall_time_s:.1f} s, {run.n_overflows} overflow reruns and "
        f"{run.n_reach_reruns} reach reruns (not listed); compiled subset sizes "
        f"{sorted({key[0] for key in PROGRAMS.programs(model)})}"
    )


if __name__ == "__main__":
    main()
