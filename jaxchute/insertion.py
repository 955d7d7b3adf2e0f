"""The inflow: which particle enters when, where and how big (host-side numpy, seeded).

Like LIGGGHTS's `fix insert/stream`, particles are placed at random, without overlap, in the
volume swept behind the insertion face; they move at `insertion.velocity` with no forces until
they cross the face (the plane z = chute.insertion_z), which is their release time. Here the
whole stream is one column behind the face, of depth v_z * (total mass / mass rate), so that the
mean mass rate is exactly `insertion.mass_rate`; the species counts honour the mass fractions.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxchute.config import ConfigError

MAX_TRIES_PER_PARTICLE = 2000


@dataclass(frozen=True)
class Inflow:
    """Per particle, sorted by release time: species index, diameter (m), release time (s),
    position at release (m, on the face), velocity (m/s)."""

    species: np.ndarray
    diameter: np.ndarray
    release_time: np.ndarray
    position: np.ndarray
    velocity: np.ndarray

    def __len__(self):
        return len(self.species)


def species_counts(config):
    """Numbers of particles per species whose masses best match the mass fractions."""
    n = config.insertion.n_particles
    masses = np.array([s.diameter**3 for s in config.species])  # proportional to mass
    fractions = np.array([s.mass_fraction for s in config.species])
    share = fractions / masses
    exact = n * share / share.sum()
    counts = np.floor(exact).astype(int)
    for k in np.argsort(-(exact - counts))[: n - counts.sum()]:
        counts[k] += 1
    return counts


def make_inflow(config, seed=None):
    """The seeded random inflow of `config` (or the replayed one if `insertion.replay` is set).
    The config's validation has checked that the face can carry the mass rate."""
    if config.insertion.replay:
        return replay_inflow(config, config.insertion.replay)
    ins = config.insertion
    seed = ins.seed if seed is None else seed
    rng = np.random.default_rng(seed)
    counts = species_counts(config)
    species = rng.permutation(np.repeat(np.arange(len(counts)), counts))
    diameter = np.array([s.diameter for s in config.species])[species]
    total_mass = config.material.density * np.pi / 6 * np.sum(diameter**3)
    # a column at least one large diameter deep (only a stream of a handful of particles is shorter)
    depth = max(ins.velocity[2] * total_mass / ins.mass_rate, 2 * diameter.max())
    lo = np.array([ins.face_x[0], ins.face_y[0], -depth])
    hi = np.array([ins.face_x[1], ins.face_y[1], 0.0])
    offsets = _random_sequential_packing(rng, diameter / 2, lo, hi, config.chute.radius)
    release_time = -offsets[:, 2] / ins.velocity[2]
    order = np.argsort(release_time, kind="stable")
    velocity = np.asarray(ins.velocity, dtype=float)
    position = offsets[order] + release_time[order, None] * velocity  # where each crosses the face
    position[:, 2] = config.chute.insertion_z
    return Inflow(species[order], diameter[order], release_time[order], position,
                  np.broadcast_to(velocity, position.shape).copy())


def _random_sequential_packing(rng, radius, lo, hi, pipe_radius):
    """Non-overlapping centres for spheres of `radius` inside the box [lo, hi], each sphere also
    inside the half-pipe where it is below the rim. Bins along z keep the overlap test local."""
    n = len(radius)
    centres = np.empty((n, 3))
    bin_size = 2 * radius.max()
    bins: dict[int, list[int]] = {}
    for i, r in enumerate(radius):
        for _ in range(MAX_TRIES_PER_PARTICLE):
            c = rng.uniform(lo + r, hi - r) if np.all(hi - lo > 2 * r) else None
            if c is None:
                raise ConfigError(f"insertion face: smaller than a particle of diameter {2 * r} m")
            if c[1] < 0 and np.hypot(c[0], c[1]) + r > pipe_radius:
                continue
            b = int(np.floor(c[2] / bin_size))
            near = [j for k in (b - 1, b, b + 1) for j in bins.get(k, ())]
            if near:
                d = np.linalg.norm(centres[near] - c, axis=1)
                if np.any(d < radius[near] + r):
                    continue
            centres[i] = c
            bins.setdefault(b, []).append(i)
            break
        else:
            raise ConfigError(
                "insertion.face_x/face_y: could not place particle "
                f"{i} of {n} without overlap after {MAX_TRIES_PER_PARTICLE} tries; enlarge the face "
                "or lower insertion.mass_rate")
    return centres


def replay_inflow(config, path):
    """The inflow of a CSV with columns t_release_s, diameter_m, x_m, y_m (as in LIGGGHTS's
    insert_*.csv of ../shared/reference): each particle appears at (x, y, insertion_z) at its release
    time with `insertion.velocity`. Species are matched by diameter."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"insertion.replay = {str(path)!r}: no such file")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    need = {"t_release_s", "diameter_m", "x_m", "y_m"}
    if not rows or not need <= set(rows[0]):
        raise ConfigError(f"insertion.replay = {str(path)!r}: needs the columns {sorted(need)}")
    t = np.array([float(r["t_release_s"]) for r in rows])
    d = np.array([float(r["diameter_m"]) for r in rows])
    xy = np.array([[float(r["x_m"]), float(r["y_m"])] for r in rows])
    diameters = np.array([s.diameter for s in config.species])
    species = np.argmin(np.abs(d[:, None] - diameters[None, :]), axis=1)
    off = np.abs(diameters[species] - d) > 1e-3 * d
    if np.any(off):
        raise ConfigError(f"insertion.replay = {str(path)!r}: diameter {d[off][0]} m matches no species "
                          f"(species diameters {list(diameters)})")
    order = np.argsort(t, kind="stable")
    position = np.column_stack([xy, np.full(len(t), config.chute.insertion_z)])[order]
    velocity = np.broadcast_to(np.asarray(config.insertion.velocity, float), position.shape).copy()
    return Inflow(species[order], diameters[species][order], t[order], position, velocity)
