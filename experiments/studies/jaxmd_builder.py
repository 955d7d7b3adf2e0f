"""jaxchute's neighbour-list builder (neighbors.neighbor_fn) against jax-md's own
(`partition.neighbor_list`, OrderedSparse, its cell list), on the periodic chute's bed:
configs/periodic.toml's start (its base and the mixture on a jittered lattice), and that bed
tiled across and along (`--tiles`, 2: about 9k spheres).

    python -m experiments.studies.jaxmd_builder [--tiles 1,2] [--repeat 5]

Both build every pair closer than the grid's cutoff (2 r_max + skin), in the box periodic along x
and z and open along y (jax-md's `space.periodic` with a side along y two cutoffs longer than the
box, so that nothing wraps); the script checks that they list the same pairs. jaxchute's runs
build with the radii (each pair's reach r_i + r_j + skin: fewer pairs), shown as a third row.
Per builder: `allocate` (a new list on the host, with its compilation), the first `update`
(compiling it, jitted) and the best of `--repeat` updates on positions moved by ~skin/4 (a
rebuild: jax-md's update rebuilds whenever a particle moved more than its dr_threshold, here 0).
"""

from __future__ import annotations

import argparse
import importlib.metadata as metadata
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxchute
from experiments.common import ROOT
from jaxchute import neighbors, periodic_bed
from jaxchute.config import load_config
from jaxchute.model import build
from jaxchute.room import Capacities


def seconds(f, *args):
    """(result, wall seconds) of f(*args), its arrays ready."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    return out, time.perf_counter() - t0


def best_ms(f, args, repeat):
    """The best of `repeat` calls of f(*args), in ms (after one call)."""
    jax.block_until_ready(f(*args))
    return 1e3 * min(seconds(f, *args)[1] for _ in range(repeat))


def pairs(nbrs, n):
    """The set of (i, j) pairs of an OrderedSparse list (each pair once, i < j)."""
    i, j = np.asarray(nbrs.idx)
    keep = i < n
    return set(zip(np.minimum(i, j)[keep].tolist(), np.maximum(i, j)[keep].tolist()))


def measure(label, allocate, update, position, moved, repeat, n):
    """One row: allocate, first update (compiling), best update; and the list built on `moved`."""
    nbrs, t_allocate = seconds(allocate, position)
    jitted = jax.jit(update)
    rebuilt, t_first = seconds(jitted, moved, nbrs)
    ms = best_ms(jitted, (moved, nbrs), repeat)
    overflow = int(rebuilt.did_buffer_overflow)
    listed = len(pairs(rebuilt, n))
    print(
        f"| {n} | {label} | {listed} | {t_allocate:.2f} | {t_first:.2f} | {ms:.1f} | {1e3 * ms / n:.2f} | "
        f"{'yes' if overflow else 'no'} |",
        flush=True,
    )
    return rebuilt


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "periodic.toml"))
    ap.add_argument("--tiles", default="1,2", help="the bed tiled k x k, for each k")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    jaxchute.configure()
    from jax_md import partition, space  # after configure(): float64 and the cache set first

    base = load_config(a.config)
    start = periodic_bed.inflow(base, seed=0)
    print(f"jax {jax.__version__}, jax-md {metadata.version('jax-md')}, run.precision {base.run.precision}")
    print("| spheres | builder | pairs | allocate (s) | first update (s) | update (ms) | us/sphere | overflow |")
    print("|---|---|---|---|---|---|---|---|")
    for k in [int(t) for t in a.tiles.split(",")]:
        cfg, bed = periodic_bed.tiled(base, start, k, k) if k > 1 else (base, start)
        model = build(cfg)
        grid, n, dtype = model.domain.grid, model.n, model.dtype
        pair_room, row_room = Capacities.initial(model).list_sizes(n)
        pair_room *= 4  # room for every pair within the cutoff, not only within the radii
        origin, size = jnp.asarray(grid.origin, dtype), np.asarray(grid.size)
        lab = neighbors.wrap(jnp.asarray(bed.position, dtype), grid)  # in the box along x and z
        shift = jnp.asarray(np.random.default_rng(1).normal(scale=grid.skin / 4, size=lab.shape), dtype)
        position = lab - origin
        moved = jnp.asarray(np.clip(neighbors.wrap(lab + shift, grid) - origin, 0.0, size * (1 - 1e-9)), dtype)
        radius = jnp.asarray(bed.diameter / 2, dtype)

        fn = neighbors.neighbor_fn(grid)
        ours = measure(
            "jaxchute, cutoff",
            lambda p: fn.allocate(p, pair_room, row_room),
            lambda p, nb: fn.update(p, nb),
            position,
            moved,
            a.repeat,
            n,
        )
        measure(
            "jaxchute, radii (runs)",
            lambda p: fn.allocate(p, pair_room, row_room, radius),
            lambda p, nb: fn.update(p, nb, radius),
            position,
            moved,
            a.repeat,
            n,
        )
        side = np.where(grid.periodic, grid.size, size + 2 * grid.cutoff)
        displacement, _ = space.periodic(jnp.asarray(side, dtype))
        theirs_fn = partition.neighbor_list(
            displacement, jnp.asarray(side, dtype), grid.cutoff, dr_threshold=0.0, format=partition.OrderedSparse
        )
        theirs = measure("jax-md neighbor_list", theirs_fn.allocate, theirs_fn.update, position, moved, a.repeat, n)
        same = pairs(ours, n) == pairs(theirs, n)
        print(f"|  | same pairs (cutoff) | {'yes' if same else 'NO'} |  |  |  |  |  |", flush=True)


if __name__ == "__main__":
    main()
