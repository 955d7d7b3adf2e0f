"""Where a step's time goes: times each part of the step on a flowing paper-size state.

    python experiments/profile_step.py [--t-warm 0.3] [--precision float32] [--angle 30]

Runs the paper case to t_warm (a flowing bed), then times, each jitted alone and repeated:
the whole step (no rebuild), advance, pair forces, wall forces, a neighbour rebuild with the
history remap, and one chunk of steps. Prints ms per call and particle-steps per second.
"""
import argparse
import dataclasses
import time

import jax
import numpy as np

from jaxchute import neighbors, step as stepmod
from jaxchute.config import load_config
from jaxchute.insertion import make_inflow
from jaxchute.engine import engine_for, run_case
from jaxchute import chute


def timed(fn, *args, repeat=20):
    out = fn(*args)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(repeat):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / repeat * 1e3


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--t-warm", type=float, default=0.3)
    p.add_argument("--precision", default="float32")
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--set", action="append", default=[])
    a = p.parse_args()
    cfg = load_config(None, [f'run.precision="{a.precision}"', f"run.t_end={a.t_warm}"] + a.set)
    engine = engine_for(cfg)
    inflow = make_inflow(cfg)
    t0 = time.perf_counter()
    state, particles, series, info = run_case(engine, inflow, a.angle)
    wall = time.perf_counter() - t0
    n_steps = int(state.step)
    print(f"warm-up run: {n_steps} steps in {wall:.1f} s (incl. compile) = {n_steps / wall:.0f} steps/s, "
          f"{n_steps * engine.n / wall:.3g} particle-steps/s; rebuilds {int(state.n_rebuilds)} "
          f"({1000 * int(state.n_rebuilds) / n_steps:.1f} per 1000 steps), capacity {info['capacity']}, "
          f"in chute {int(series['n_in_chute'][-1])}")
    _, _, nbrs = engine.init(inflow)
    nbrs = neighbors.allocate(engine.neighbor_fn, engine.grid, state.position, *info["capacity"])
    g = chute.gravity(np.asarray(a.angle, engine.dtype))
    m = engine.model
    f_step = jax.jit(lambda s, nb: engine.step(s, nb, particles, g))
    f_adv = jax.jit(lambda s: stepmod.advance(s, particles, m))
    f_pair = jax.jit(lambda s, idx: stepmod.pair_forces(s, particles, idx, m, engine.contact_capacity))
    f_wall = jax.jit(lambda s: stepmod.wall_forces(s, particles, m))
    f_inter = jax.jit(lambda s, idx: stepmod.interact(s, particles, idx, g, m, engine.contact_capacity))
    f_reb = jax.jit(lambda nb, s: neighbors.rebuild(engine.neighbor_fn.update, nb, s.pair_history, s.position, engine.grid))
    f_needs = jax.jit(lambda s, nb: neighbors.needs_rebuild(s.position, nb.reference_position, s.status <= 1, engine.grid))
    rows = [("full step (no rebuild)", timed(f_step, state, nbrs)),
            ("advance", timed(f_adv, state)),
            ("needs_rebuild", timed(f_needs, state, nbrs)),
            ("interact", timed(f_inter, state, nbrs.idx)),
            ("  pair forces", timed(f_pair, state, nbrs.idx)),
            ("  wall forces", timed(f_wall, state)),
            ("rebuild + history remap", timed(f_reb, nbrs, state))]
    t_chunk = timed(engine.chunk, state, nbrs, particles, a.angle, 10**9, repeat=2)
    steps = engine.records_per_chunk * engine.record_every
    rows.append((f"chunk of {steps} steps, per step", t_chunk / steps))
    n = engine.n
    print(f"N = {n}, K = {nbrs.idx.shape[1]}, cell capacity {nbrs.cell_list_capacity}, {a.precision}")
    for name, ms in rows:
        print(f"{name:32s} {ms:8.3f} ms   {n / ms * 1e3:10.3g} particle-steps/s")


if __name__ == "__main__":
    main()
