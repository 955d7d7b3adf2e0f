"""The memory a case needs, from the config alone: checked by the command line before a run.

    parts = memory_estimate(cfg)          # bytes by part: particles, pairs, cells, bins, ...
    check_memory(cfg)                     # ConfigError (one line) if it exceeds this machine

An estimate, not a measurement (``experiments/tools/scaling.py`` sets it beside the peak
resident memory): it tells a case that cannot fit from one that may.  Standard library only, so
that the check runs before jax is imported.
"""

from __future__ import annotations

import math
import os

from jaxchute import packing, sizes
from jaxchute.config import Config, ConfigError, n_steps_bound

__all__ = ["memory_estimate", "check_memory", "machine_memory", "MEMORY_KEYS"]


PARTICLE_WORDS = 96
"""Words (4 bytes in float32, 8 in float64) per particle: the state (position, velocity, spin,
force, torque, wall history, exit time and velocity: 27), the fixed data (radius, mass, inertia,
species, release, parking: 10), the list's reference positions (3), twice over for the step's
new state, and room for the temporaries of a step."""
PAIRS_PER_PARTICLE_BOUND = 16
"""Neighbour-list pairs per particle the estimate allows for (the engine starts at 4 and grows
the lists; 29 partners is the most crowded particle of the study, the mean is 3)."""
PAIR_WORDS = 8
"""Words per pair: its two indices, the tangential history (3) and the pair force (3)."""
ROLLING_STATE_WORDS = 3
"""Words of contact state per pair and per particle and wall that `rolling_model = "epsd2"`
adds (its rolling torque)."""
CELL_SOLID_FRACTION = 0.35
"""Packing of the smallest spheres a cell row is sized for (as neighbors.row_capacity_estimate)."""
BIN_BYTES = 64
"""Bytes per exit-time bin on the host: edges, counts, volumes, large volumes, phi (float64),
and the noise floor's permuted copies of them."""
SNAPSHOT_WORDS = 14
"""Float64 values per particle in a snapshot (position, velocity, spin, radius, species, id)."""


SOFT_BIN_WORDS = 4
"""Float64 values per particle and soft bin of the differentiable objective (membership, its
CDF terms and their derivatives): an (N, bins) matrix each."""


def memory_estimate(cfg: Config, optimise: bool = False) -> dict[str, float]:
    """Bytes one case needs, by part, from the config alone:

    particles   N * PARTICLE_WORDS * w                               (w = 4 or 8 bytes)
    pairs       N * PAIRS_PER_PARTICLE_BOUND * PAIR_WORDS * w  (+ ROLLING_STATE_WORDS per pair
                and per particle and wall with epsd2)
    cells       rows * room * 8, rows = ceil(H / c) * ceil(Z / c) rows of cells of side
                c = 2 r_max + r_min (the list cutoff) over the height H = R + 2c + max(face_y, 0)
                + 0.03 m and the length Z = L + |insertion column| + 4c, room = ceil(0.35 * 3 c^3
                / (4/3 pi r_min^3)) + 2 particles per row, an int32 index and its sort key each
    bins        (t_end / bin_width + 1) * BIN_BYTES                  (host, float64)
    snapshots   (t_end / dt / snapshot_every) * N * SNAPSHOT_WORDS * 8   (kept until written)
    soft_bins   with `optimise`: N * (t_end / bin_width + 1) * SOFT_BIN_WORDS * 8

    An estimate (the lists grow on overflow, compiled programs need more): it tells a case that
    cannot fit from one that may; the keys of each part are in :data:`MEMORY_KEYS`.
    """
    n = _particles_of(cfg)
    word = 8 if cfg.run.precision == "float64" else 4
    r = [sizes.smallest(cfg.species) / 2, sizes.largest(cfg.species) / 2]
    cutoff = 2 * max(r) + min(r)
    ins, chute = cfg.insertion, cfg.chute
    # mean particle mass (kg) of the mix: 1 / sum_i (mass fraction_i / mean particle mass_i)
    mean_mass = 1.0 / math.fsum(
        s.mass_fraction / (cfg.material.density * math.pi / 6 * sizes.mean_cube(s)) for s in cfg.species
    )
    column = ins.velocity[2] * n * mean_mass / ins.mass_rate if ins.velocity[2] > 0 else 0.0
    height = chute.radius + 2 * cutoff + max(ins.face_y[1], 0.0) + 0.03
    length = chute.length + max(column - chute.insertion_z, 0.0) + 4 * cutoff
    rows = math.ceil(height / cutoff) * math.ceil(length / cutoff)
    if cfg.periodic.enabled:  # rows along y over the box's floor, as deep as the bed's lattice
        rows = math.ceil(cfg.periodic.width / cutoff) * math.ceil(cfg.periodic.length / cutoff)
    room = math.ceil(CELL_SOLID_FRACTION * 3 * cutoff**3 / (4 / 3 * math.pi * min(r) ** 3)) + 2
    steps = n_steps_bound(cfg)
    snapshots = steps / cfg.run.snapshot_every if cfg.run.snapshot_every else 0.0
    rolling = ROLLING_STATE_WORDS if cfg.material.rolling_model == "epsd2" else 0
    return {
        "particles": float(n * (PARTICLE_WORDS + 2 * rolling) * word),  # two walls
        "pairs": float(n * PAIRS_PER_PARTICLE_BOUND * (PAIR_WORDS + rolling) * word),
        "cells": float(rows * room * 8),
        "bins": (cfg.run.t_end / cfg.analysis.bin_width + 1) * BIN_BYTES,
        "snapshots": snapshots * n * SNAPSHOT_WORDS * 8,
        "soft_bins": n * (cfg.run.t_end / cfg.analysis.bin_width + 1) * SOFT_BIN_WORDS * 8 if optimise else 0.0,
    }


def _particles_of(cfg: Config) -> int:
    """The particles of a case: the stream's, the fill's (packing.count), or the periodic bed's
    with its base (at most MAX_BASE_COVERAGE of the floor in spheres of base_diameter)."""
    if cfg.fill.enabled:
        return packing.count(cfg)
    if not cfg.periodic.enabled:
        return cfg.insertion.n_particles
    p = cfg.periodic
    return p.n_particles + math.ceil(p.base_coverage * p.length * p.width / (math.pi * p.base_diameter**2 / 4))


MEMORY_KEYS = {
    "particles": ("insertion.n_particles",),
    "pairs": ("insertion.n_particles",),
    "cells": ("chute.length", "insertion.n_particles"),
    "bins": ("analysis.bin_width", "run.t_end"),
    "snapshots": ("run.snapshot_every", "insertion.n_particles"),
    "soft_bins": ("analysis.bin_width", "insertion.n_particles"),
}
"""The keys that set each part of :func:`memory_estimate`."""


def machine_memory() -> int | None:
    """Physical memory of this machine in bytes (os.sysconf), None where unknown."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def _gib(b: float) -> str:
    return f"{b / 2**30:.3g} GiB"


def check_memory(cfg: Config, available: int | None = None, optimise: bool = False) -> None:
    """Refuse (ConfigError, one line) a case whose :func:`memory_estimate` exceeds `available`
    bytes (default: this machine's physical memory; nothing is checked where it is unknown)."""
    available = machine_memory() if available is None else available
    parts = memory_estimate(cfg, optimise)
    total = math.fsum(parts.values())
    if available is None or total <= available:
        return
    part = max(parts, key=parts.get)
    values = {
        "insertion.n_particles": cfg.insertion.n_particles,
        "chute.length": cfg.chute.length,
        "analysis.bin_width": cfg.analysis.bin_width,
        "run.t_end": cfg.run.t_end,
        "run.snapshot_every": cfg.run.snapshot_every,
    }
    values["periodic.n_particles"] = cfg.periodic.n_particles
    values["fill.n_particles"] = _particles_of(cfg)  # the count (of fill.solid_fraction, if that is the target)
    renamed = {"insertion.n_particles": "periodic.n_particles"} if cfg.periodic.enabled else {}
    renamed = {"insertion.n_particles": "fill.n_particles"} if cfg.fill.enabled else renamed
    keys = [renamed.get(k, k) for k in MEMORY_KEYS[part]]
    named = ", ".join(f"{k} = {values[k]!r}" for k in keys)
    raise ConfigError(
        f"{named}: the case needs about {_gib(total)} of memory ({part}: {_gib(parts[part])}) "
        f"and this machine has {_gib(available)}; allowed: a case that fits (fewer "
        f"particles, a shorter chute, wider analysis.bin_width, rarer run.snapshot_every)"
    )
