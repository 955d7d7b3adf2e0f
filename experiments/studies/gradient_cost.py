"""Cost of exact derivatives on the paper-size case: a plain rollout, its jvp (forward mode) and
its checkpointed reverse mode, each from the same flowing state.

    python -m experiments.studies.gradient_cost [--start-steps 15000] [--steps 2000] [--checkpoint 50]
                                        [--precision float32] [--out experiments/results/gradient_cost.md]

The flowing state (configs/paper.toml, 2000 particles, 30 degrees) is computed once and saved;
each mode then runs in its own subprocess (so that its peak resident memory, getrusage maxrss,
is its own): it compiles the rollout of `--steps` steps with the scalar (mean downstream velocity
of the particles in the chute), reads XLA's memory_analysis() of the compiled program (arguments,
outputs and temporaries: what the program itself holds at its peak), and times one call.
Prints a markdown table and writes it to --out.
"""

from __future__ import annotations

import argparse
import json
import pickle
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments.common import RESULTS, ROOT

CONFIG = ROOT / "configs" / "paper.toml"
ANGLE = 30.0


def _setup(precision):
    import jaxchute
    from jaxchute import gradients as gr
    from jaxchute.config import load_config
    from jaxchute.model import build

    jaxchute.configure()
    config = load_config(CONFIG, [f'run.precision="{precision}"'])
    return config, build(config), gr.params_of(config, ANGLE)


def make_start(path, n_steps, precision):
    """Run the case from t = 0 for n_steps and pickle the state, the list's indices and sizes."""
    import jax
    import numpy as np

    from jaxchute import gradients as gr
    from jaxchute.insertion import make_inflow
    from jaxchute.state import FLOWING

    config, model, params = _setup(precision)
    t0 = time.perf_counter()
    begin = gr.start(model, make_inflow(config, seed=0), params, n_steps)
    state, nbrs = begin.state, begin.nbrs
    wall = time.perf_counter() - t0
    with open(path, "wb") as f:
        pickle.dump(
            {
                "state": jax.device_get(state),
                "idx": np.asarray(nbrs.idx),
                "sizes": (int(nbrs.max_occupancy), int(nbrs.cell_list_capacity)),
                "capacities": begin.capacities,
            },
            f,
        )
    return {"start_s": wall, "n_flowing": int(np.sum(np.asarray(state.status) == FLOWING))}


def measure(mode, path, n_steps, checkpoint, precision):
    """Compile and time one mode from the saved state; returns a dict of its numbers."""
    import jax
    import jax.numpy as jnp

    from jaxchute import gradients as gr
    from jaxchute import neighbors
    from jaxchute.insertion import make_inflow
    from jaxchute.model import make_particles
    from jaxchute.state import FLOWING

    config, model, params = _setup(precision)
    with open(path, "rb") as f:
        saved = pickle.load(f)
    particles = make_particles(model, make_inflow(config, seed=0))
    state = jax.tree.map(jnp.asarray, saved["state"])
    nbrs = neighbors.allocate(model.neighbor_fn, model.domain.grid, state.position, *saved["sizes"])
    state = state.set(pair=neighbors.remap_pairs(state.pair, jnp.asarray(saved["idx"]), nbrs.idx, model.n))
    begin = gr.Start(particles, state, nbrs, saved["capacities"])

    def scalar(final, particles):
        flowing = final.status == FLOWING
        return jnp.sum(jnp.where(flowing, final.velocity[:, 2], 0.0)) / jnp.sum(flowing)

    every = checkpoint if mode == "grad" else 0
    f = gr.scalar_of_run(model, begin, n_steps, scalar, checkpoint_every=every)
    if mode == "plain":
        fn, args = f, (params, state, nbrs)
    elif mode == "jvp":
        fn = lambda p, t, s, n: jax.jvp(lambda q: f(q, s, n), (p,), (t,), has_aux=True)  # noqa: E731
        args = (params, gr.angle_tangent(params), state, nbrs)
    else:
        fn, args = jax.value_and_grad(f, has_aux=True), (params, state, nbrs)
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    memory = compiled.memory_analysis()
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    run_s = time.perf_counter() - t0
    report = out[-1] if mode != "grad" else out[0][1]
    gr.check_room(report)
    value = {"plain": lambda: out[0], "jvp": lambda: out[1], "grad": lambda: out[1].angle_deg}[mode]()
    return {
        "mode": mode,
        "compile_s": compile_s,
        "run_s": run_s,
        "program_bytes": int(memory.temp_size_in_bytes + memory.argument_size_in_bytes + memory.output_size_in_bytes),
        "temp_bytes": int(memory.temp_size_in_bytes),
        "maxrss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "result": float(value),
    }


def table(rows, args, start):
    plain = next(r for r in rows if r["mode"] == "plain")
    label = {
        "plain": "plain rollout",
        "jvp": "forward (jvp, d/d angle)",
        "grad": f"reverse (grad, 5 params, checkpoint every {args.checkpoint})",
    }
    lines = [
        f"Paper case (configs/paper.toml, 2000 particles, {args.precision}, {ANGLE:g} deg), "
        f"{args.steps} steps from the state at step {args.start_steps} "
        f"({start['n_flowing']} particles in the chute); 2 CPU cores, one call after compiling.",
        "",
        "| mode | run s | cost factor | compile s | XLA program memory (MB) | of which temporaries (MB) "
        "| peak RSS of the process (MB) | derivative / value |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {label[r['mode']]} | {r['run_s']:.1f} | {r['run_s'] / plain['run_s']:.2f} | "
            f"{r['compile_s']:.0f} | {r['program_bytes'] / 2**20:.0f} | {r['temp_bytes'] / 2**20:.0f} | "
            f"{r['maxrss_bytes'] / 2**20:.0f} | {r['result']:.6g} |"
        )
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--start-steps", type=int, default=15000)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--checkpoint", type=int, default=50)
    parser.add_argument("--precision", default="float32")
    parser.add_argument("--out", type=Path, default=RESULTS / "gradient_cost.md")
    parser.add_argument("--measure", help=argparse.SUPPRESS)  # internal: one mode in a subprocess
    parser.add_argument("--state", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.measure:
        print(json.dumps(measure(args.measure, args.state, args.steps, args.checkpoint, args.precision)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "start.pkl")
        start = make_start(path, args.start_steps, args.precision)
        print(f"flowing state after {args.start_steps} steps: {start['start_s']:.0f} s", file=sys.stderr)
        rows = []
        for mode in ("plain", "jvp", "grad"):
            out = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    __spec__.name,
                    "--measure",
                    mode,
                    "--state",
                    path,
                    "--steps",
                    str(args.steps),
                    "--checkpoint",
                    str(args.checkpoint),
                    "--precision",
                    args.precision,
                ],
                cwd=ROOT,
                capture_output=True,
                text=True,
                check=True,
            )
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(f"{mode}: {rows[-1]}", file=sys.stderr)
    text = table(rows, args, start)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
