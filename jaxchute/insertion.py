"""The inflow: which particle enters when, where and how big (host-side numpy, seeded).

Like LIGGGHTS's `fix insert/stream`, particles are placed at random, without overlap, in the
volume swept behind the insertion face; they move at `insertion.velocity` with no forces until
they cross the face (the plane z = chute.insertion_z), which is their release time. Here the
whole stream is one column behind the face, of depth v_z * (total mass / mass rate), so that the
mean mass rate is exactly `insertion.mass_rate` (in expectation where a species has a size
distribution: the column's depth then follows the expected mass, as LIGGGHTS's insert/stream
sets its rate from the expected particle mass); the species counts honour the mass fractions
and each particle's diameter is drawn from its species' distribution (`draw_particles`).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxchute import sizes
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


def species_counts(config, n=None):
    """Numbers of particles per species (of `n`, default insertion.n_particles) whose (expected)
    masses best match the mass fractions."""
    n = config.insertion.n_particles if n is None else n
    masses = np.array([sizes.mean_cube(s) for s in config.species])  # proportional to the mean mass
    fractions = np.array([s.mass_fraction for s in config.species])
    share = fractions / masses
    exact = n * share / share.sum()
    counts = np.floor(exact).astype(int)
    for k in np.argsort(-(exact - counts))[: n - counts.sum()]:
        counts[k] += 1
    return counts


def draw_particles(config, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(species index (n,), diameter (n,) m) of `n` particles in random order: the species counts
    best match the mass fractions (`species_counts`), each particle's diameter is drawn by
    number from its species' distribution by mass (sizes.draw_diameters; species in the order
    listed). Species of one diameter draw nothing from `rng` beyond the permutation."""
    counts = species_counts(config, n)
    species = rng.permutation(np.repeat(np.arange(len(counts)), counts))
    diameter = np.array([s.diameter for s in config.species])[species]
    for k, s in enumerate(config.species):
        if s.distribution != "constant":
            diameter[species == k] = sizes.draw_diameters(s, rng, int(counts[k]))
    return species, diameter


def stream_mass(config, species, diameter) -> float:
    """The mass (kg) that sets the depth of the stream's column: the particles' own where every
    species has one diameter, else their expected mass (counts times mean particle masses)."""
    if all(s.distribution == "constant" for s in config.species):
        return float(config.material.density * np.pi / 6 * np.sum(diameter**3))
    counts = np.bincount(species, minlength=len(config.species))
    cubes = np.array([sizes.mean_cube(s) for s in config.species])
    return float(config.material.density * np.pi / 6 * np.sum(counts * cubes))


def make_inflow(config, seed=None):
    """The seeded random inflow of `config` (or the replayed one if `insertion.replay` is set).
    The config's validation has checked that the face can carry the mass rate."""
    if config.insertion.replay:
        return replay_inflow(config, config.insertion.replay)
    ins = config.insertion
    seed = ins.seed if seed is None else seed
    rng = np.random.default_rng(seed)
    species, diameter = draw_particles(config, rng, ins.n_particles)
    total_mass = stream_mass(config, species, diameter)
    # a column at least one large diameter deep (only a stream of a handful of particles is shorter)
    depth = max(ins.velocity[2] * total_mass / ins.mass_rate, 2 * diameter.max())
    lo = np.array([ins.face_x[0], ins.face_y[0], -depth])
    hi = np.array([ins.face_x[1], ins.face_y[1], 0.0])
    # with size distributions the largest are placed first, as LIGGGHTS inserts them: a random
    # order jams (a 3 mm +- 10 % and a 3.5 mm +- 17 % species with 2 mm ones at the paper's
    # solid fraction 0.24 left a third of the particles unplaced); species of one diameter
    # keep the random order of their draw
    placing = (
        np.arange(len(diameter))
        if all(s.distribution == "constant" for s in config.species)
        else np.argsort(-diameter, kind="stable")
    )
    offsets = np.empty((len(diameter), 3))
    offsets[placing] = _random_sequential_packing(rng, diameter[placing] / 2, lo, hi, config.chute.radius)
    release_time = -offsets[:, 2] / ins.velocity[2]
    order = np.argsort(release_time, kind="stable")
    velocity = np.asarray(ins.velocity, dtype=float)
    position = offsets[order] + release_time[order, None] * velocity  # where each crosses the face
    position[:, 2] = config.chute.insertion_z
    return Inflow(
        species[order], diameter[order], release_time[order], position, np.broadcast_to(velocity, position.shape).copy()
    )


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
                "or lower insertion.mass_rate"
            )
    return centres


REPLAY_COLUMNS = ("t_release_s", "diameter_m", "x_m", "y_m")
REPLAY_DIAMETER_TOLERANCE = 1e-3
"""How far (relative) a replayed diameter may lie from its species' diameter or bounds (the
LIGGGHTS outputs it replays carry 4 to 6 digits)."""


def species_of_diameters(config, diameter) -> tuple[np.ndarray, np.ndarray]:
    """(species index, relative gap) of particles of `diameter` (m): the species whose diameters
    (its one diameter, or its bounds) lie nearest, and how far outside them the diameter lies,
    relative to it (0 inside a distribution's bounds)."""
    d = np.asarray(diameter, np.float64)
    lo, hi = np.array([sizes.diameter_range(s) for s in config.species]).T
    gap = np.maximum(np.maximum(lo[None, :] - d[:, None], d[:, None] - hi[None, :]), 0.0)
    species = np.argmin(gap, axis=1)
    return species, gap[np.arange(d.size), species] / np.abs(d)


def replay_diameters(config, species, diameter) -> np.ndarray:
    """The diameters (m) replayed particles get: their species' one diameter, or their own
    (within the bounds) for a species with a size distribution."""
    lo, hi = np.array([sizes.diameter_range(s) for s in config.species]).T
    return np.clip(np.asarray(diameter, np.float64), lo[species], hi[species])


def _replay_error(path, where: str, problem: str, allowed: str) -> ConfigError:
    return ConfigError(f"insertion.replay = {str(path)!r}, {where}: {problem}; allowed: {allowed}")


def read_replay(config, path=None) -> dict[str, np.ndarray]:
    """The columns t_release_s (s), diameter_m, x_m, y_m (m) of a replay CSV, checked: every cell
    a finite number, release times >= 0, each diameter one species' (or within its bounds), each centre (x, y) on the
    insertion face. A bad file raises ConfigError naming the file, the row (1 = the header) and
    the column. numpy only, so the CLI checks it before jax loads."""
    path = Path(config.insertion.replay if path is None else path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            body = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise _replay_error(path, "cannot read it", reason, "a readable UTF-8 CSV text file") from None
    header = [h.strip() for h in header or ()]
    missing = [c for c in REPLAY_COLUMNS if c not in header]
    if missing:
        raise _replay_error(
            path,
            "row 1 (header)",
            f"no column {', '.join(missing)}",
            f"a header with the columns {', '.join(REPLAY_COLUMNS)}",
        )
    rows = [(k, r) for k, r in enumerate(body, start=2) if any(c.strip() for c in r)]
    if not rows:
        raise _replay_error(path, "after the header", "no particle", "one row per particle")
    columns = {c: header.index(c) for c in REPLAY_COLUMNS}
    data = {c: np.empty(len(rows)) for c in REPLAY_COLUMNS}
    for n, (k, row) in enumerate(rows):
        if len(row) < len(header):
            raise _replay_error(
                path, f"row {k}", f"{len(row)} cells, the header has {len(header)}", "a cell in every column"
            )
        for c, j in columns.items():
            try:
                value = float(row[j])
            except ValueError:
                raise _replay_error(
                    path, f"row {k}, column {c}", f"{row[j]!r} is not a number", "finite numbers"
                ) from None
            if not np.isfinite(value):
                raise _replay_error(path, f"row {k}, column {c}", f"{row[j]!r} is not finite", "finite numbers")
            data[c][n] = value
    rownum = [k for k, _ in rows]
    ins = config.insertion

    def refuse_where(bad, column, problem, allowed):
        if np.any(bad):
            n = int(np.flatnonzero(bad)[0])
            raise _replay_error(
                path, f"row {rownum[n]}, column {column}", f"{float(data[column][n])!r} {problem}", allowed
            )

    refuse_where(data["t_release_s"] < 0, "t_release_s", "is negative", "release times >= 0 s")
    _, gap = species_of_diameters(config, data["diameter_m"])
    ranges = [sizes.diameter_range(s) for s in config.species]
    refuse_where(
        gap > REPLAY_DIAMETER_TOLERANCE,
        "diameter_m",
        "m matches no species",
        "the species' diameters " + ", ".join(f"{lo:g}" if lo == hi else f"{lo:g}..{hi:g}" for lo, hi in ranges) + " m",
    )
    for column, (lo, hi), key in (("x_m", ins.face_x, "face_x"), ("y_m", ins.face_y, "face_y")):
        refuse_where(
            (data[column] < lo) | (data[column] > hi),
            column,
            "m lies off the insertion face",
            f"insertion.{key} = [{lo:g}, {hi:g}] m",
        )
    return data


def replay_inflow(config, path):
    """The inflow of a CSV with columns t_release_s, diameter_m, x_m, y_m (as in LIGGGHTS's
    insert_*.csv, which `liggghts.write_replay` writes from a deck's run; checked by
    `read_replay`): each particle appears at (x, y, insertion_z) at its release time with
    `insertion.velocity`. Species are matched by diameter (`species_of_diameters`)."""
    data = read_replay(config, path)
    t, d = data["t_release_s"], data["diameter_m"]
    xy = np.column_stack([data["x_m"], data["y_m"]])
    species, _ = species_of_diameters(config, d)
    diameter = replay_diameters(config, species, d)
    order = np.argsort(t, kind="stable")
    position = np.column_stack([xy, np.full(len(t), config.chute.insertion_z)])[order]
    velocity = np.broadcast_to(np.asarray(config.insertion.velocity, float), position.shape).copy()
    return Inflow(species[order], diameter[order], t[order], position, velocity)
