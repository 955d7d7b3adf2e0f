"""The neighbour list's build and the contact-state remap of a rebuild against N, on the
periodic chute's settled bed tiled k x k (experiments/tools/scaling.py's beds): best of --repeat
calls, each jitted with the positions as arguments.

    python -m experiments.tools.list_build_cost RUNS/settle_24_0.5.h5 [--tiles 1,2,4,8] [--repeat 3]

Prints per N: ms per build and per rebuild with remap, microseconds per particle, and the list's
canonical sort two ways on its own pairs (shuffled): one integer key per pair
(`neighbors.canonical`, what `build` does) and `lax.sort` on the two keys (what it did).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxchute
from jaxchute import neighbors, periodic_bed
from jaxchute.config import config_from_dict, tomllib
from jaxchute.model import build, contact_fields, initial_state
from jaxchute.results import load_group
from jaxchute.room import Capacities


def best_ms(f, args, repeat):
    jax.block_until_ready(f(*args))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("settled", help="a periodic run's results (its final bed)")
    ap.add_argument("--tiles", default="1,2,4,8")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    jaxchute.configure()
    saved = load_group(a.settled, "periodic")
    base = config_from_dict(tomllib.loads(saved["config_toml"]))
    bed = periodic_bed.continued(saved["final"])
    print(
        "| spheres | pairs listed | build (ms) | build us/sphere | rebuild + remap (ms) | rebuild + remap us/sphere "
        "| sort, one key (ms) | sort, two keys (ms) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for k in [int(t) for t in a.tiles.split(",")]:
        cfg, tiled_bed = periodic_bed.tiled(base, bed, k, k) if k > 1 else (base, bed)
        model = build(cfg)
        capacities = Capacities.initial(model)
        _, state, nbrs = initial_state(model, tiled_bed, capacities)
        position = jnp.asarray(tiled_bed.position, model.dtype)
        grid = model.domain.grid
        update = model.neighbor_fn.update
        nbrs = update(position - grid.origin, nbrs)
        listed = int(np.sum(np.asarray(nbrs.idx[0]) < model.n))
        # a contact state at every listed pair: the remap carries them all (room: the contact lists')
        pair = contact_fields(model.law, nbrs.idx.shape[1], model.dtype)
        pair = {name: jnp.where((nbrs.idx[0] < model.n)[:, None], 1.0, v) for name, v in pair.items()}
        room = capacities.contact_room(model.n)
        build_ms = best_ms(jax.jit(lambda p, nb: update(p - grid.origin, nb)), (position, nbrs), a.repeat)
        rebuild_ms = best_ms(
            jax.jit(lambda p, nb, pr: neighbors.rebuild(update, nb, pr, p, grid, room)),
            (position, nbrs, pair),
            a.repeat,
        )
        n = model.n
        shuffle = np.random.default_rng(0).permutation(nbrs.idx.shape[1])
        i, j = (jnp.asarray(np.asarray(x)[shuffle]) for x in nbrs.idx)
        one_key = best_ms(jax.jit(lambda i, j: neighbors.canonical(i, j, n)), (i, j), a.repeat)
        two_keys = best_ms(
            jax.jit(lambda i, j: jax.lax.sort((jnp.minimum(i, j), jnp.maximum(i, j)), num_keys=2)), (i, j), a.repeat
        )
        print(
            f"| {n} | {listed} | {build_ms:.1f} | {1e3 * build_ms / n:.2f} | {rebuild_ms:.1f} | "
            f"{1e3 * rebuild_ms / n:.2f} | {one_key:.1f} | {two_keys:.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
