"""The cost of a step through a whole run: wall ms per step of each chunk, against how many
particles wait and flow (does a step cost less when few particles are in play?).

    python experiments/step_cost_by_phase.py [--angle 30] [--set K=V ...]

Runs the packaged case chunk by chunk (as run_case does, with the same overflow recovery) and
prints, per chunk of ~2000 steps: simulated time, ms per step, list rebuilds in the chunk, and
the numbers of waiting and flowing particles at its end.
"""
import argparse
import time

import jax
import numpy as np

from jaxchute import neighbors
from jaxchute.config import load_config
from jaxchute.engine import engine_for
from jaxchute.insertion import make_inflow
from jaxchute.state import FLOWING, WAITING


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--set", action="append", default=[])
    a = p.parse_args()
    cfg = load_config(None, a.set)
    engine = engine_for(cfg)
    particles, state, nbrs = engine.init(make_inflow(cfg))
    last_step = round(cfg.run.t_end / cfg.run.dt)
    started = time.perf_counter()
    while int(state.step) < last_step:
        t0 = time.perf_counter()
        new, new_nbrs, _ = engine.chunk(state, nbrs, particles, a.angle, last_step)
        jax.block_until_ready(new)
        wall = time.perf_counter() - t0
        if neighbors.overflowed(new_nbrs):
            fresh = engine.reallocate(state, new_nbrs)
            state = state.set(pair_history=neighbors.remap_history(state.pair_history, nbrs.idx, fresh.idx))
            nbrs = fresh
            print(f"list overflow: rerun with sizes {engine.capacity} ({wall:.1f} s, with compilation)")
            continue
        if bool(new.contact_overflow):
            engine.grow_contacts()
            print(f"contact overflow: rerun with room {engine.contact_capacity} ({wall:.1f} s)")
            continue
        steps = int(new.step) - int(state.step)
        status = np.asarray(new.status)
        print(f"t = {int(new.step) * cfg.run.dt:.2f} s  {wall * 1e3 / steps:.3f} ms/step  "
              f"rebuilds {int(new.n_rebuilds) - int(state.n_rebuilds):3d}  waiting {np.sum(status == WAITING):4d}  "
              f"flowing {np.sum(status == FLOWING):4d}", flush=True)
        state, nbrs = new, new_nbrs
        if not np.any(status <= FLOWING):
            break
    print(f"total {time.perf_counter() - started:.1f} s (the first chunk includes compilation)")


if __name__ == "__main__":
    main()
