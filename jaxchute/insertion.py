"""The inflow: which particle enters when, where and how big (host-side numpy, seeded).

Particles wait behind the insertion face (the plane z = chute.insertion_z), moving at
`insertion.velocity` with no forces, and are released when their centre crosses it: their
release time. `insertion.mode` chooses how they are placed behind it, at random and without
overlap:

- "stream" (the default): LIGGGHTS's `fix insert/stream` (docs/physics.md, "Inflow"): a packet
  every insert_every steps (`stream_packets`), of mass_rate * insert_every * dt on average, its
  particles placed largest species first at depths r .. extrude + r behind the face, clear of
  the packets before it; each is released in the step its centre reaches the face;
- "column": the whole stream is one column behind the face, of depth v_z * (total mass / mass
  rate), so that the mean mass rate is exactly `insertion.mass_rate`; the species counts honour
  the mass fractions (`species_counts`), in random order.

Each particle's diameter is its species' or, for a species with a size distribution, drawn from
it (`diameters_of`); the mass rate then holds in expectation (the column's depth and the
packets' counts follow the expected particle masses, as insert/stream sets its rate).

`insertion.replay` replays a recorded inflow instead (e.g. LIGGGHTS's insert_*.csv).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxchute import sizes
from jaxchute.config import ConfigError

MAX_TRIES_PER_PARTICLE = 2000
"""The column's tries per particle before the packing gives up."""
MAX_ATTEMPTS_PER_PARTICLE = 50
"""insert/stream's `maxattempt` default: tries per particle of a packet, pooled over the packet."""
RELEASE_TINY = 1e-14
"""m, insert/stream's FIX_INSERT_STREAM_TINY: the round-off guard of its release step counts."""


@dataclass(frozen=True)
class Inflow:
    """Per particle, sorted by release time: species index, diameter (m), release time (s),
    position at release (m, on the face; in the stream mode up to one step's travel behind it),
    velocity (m/s)."""

    species: np.ndarray
    diameter: np.ndarray
    release_time: np.ndarray
    position: np.ndarray
    velocity: np.ndarray

    def __len__(self):
        return len(self.species)

    @classmethod
    def at_once(cls, species, diameter, position, velocity) -> Inflow:
        """Every particle released at t = 0 at its `position` (m) with its `velocity` (m/s): a
        packed or settled bed, or a frame read back."""
        return cls(
            np.asarray(species, np.int64),
            np.asarray(diameter, np.float64),
            np.zeros(len(species)),
            np.asarray(position, np.float64),
            np.asarray(velocity, np.float64),
        )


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


def diameters_of(config, rng: np.random.Generator, species: np.ndarray) -> np.ndarray:
    """Diameters (m) of particles of these `species`: each species' one diameter, or drawn by
    number from its distribution by mass (sizes.draw_diameters; species in the order listed).
    Species of one diameter draw nothing from `rng`."""
    diameter = np.array([s.diameter for s in config.species])[species]
    for k, s in enumerate(config.species):
        if s.distribution != "constant":
            diameter[species == k] = sizes.draw_diameters(s, rng, int(np.sum(species == k)))
    return diameter


def draw_particles(config, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(species index (n,), diameter (n,) m) of `n` particles in random order: the species counts
    best match the mass fractions (`species_counts`), each diameter by `diameters_of`."""
    counts = species_counts(config, n)
    species = rng.permutation(np.repeat(np.arange(len(counts)), counts))
    return species, diameters_of(config, rng, species)


def stream_mass(config, species, diameter) -> float:
    """The mass (kg) that sets the depth of the stream's column: the particles' own where every
    species has one diameter, else their expected mass (counts times mean particle masses)."""
    if all(s.distribution == "constant" for s in config.species):
        return float(config.material.density * np.pi / 6 * np.sum(diameter**3))
    counts = np.bincount(species, minlength=len(config.species))
    cubes = np.array([sizes.mean_cube(s) for s in config.species])
    return float(config.material.density * np.pi / 6 * np.sum(counts * cubes))


def make_inflow(config, seed=None):
    """The seeded random inflow of `config` in its `insertion.mode` (or the replayed one if
    `insertion.replay` is set). The config's validation has checked that the face can carry the
    mass rate."""
    if config.insertion.replay:
        return replay_inflow(config, config.insertion.replay)
    rng = np.random.default_rng(config.insertion.seed if seed is None else seed)
    if config.insertion.mode == "stream":
        return stream_inflow(config, rng)
    return column_inflow(config, rng)


def column_inflow(config, rng):
    """The whole stream as one column behind the face (mode "column")."""
    ins = config.insertion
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
    offsets[placing] = _random_sequential_packing(rng, diameter[placing] / 2, lo, hi, pipe_radius(config))
    release_time = -offsets[:, 2] / ins.velocity[2]
    order = np.argsort(release_time, kind="stable")
    velocity = np.asarray(ins.velocity, dtype=float)
    position = offsets[order] + release_time[order, None] * velocity  # where each crosses the face
    position[:, 2] = config.chute.insertion_z
    return Inflow(
        species[order], diameter[order], release_time[order], position, np.broadcast_to(velocity, position.shape).copy()
    )


def stream_packets(config):
    """(insert_every, extrude): the steps between insert/stream's packets and the depth (m) of
    the volume behind the face that each fills: insert_every = round(extrude_length / (v_z dt))
    and extrude = (insert_every + 1/2) v_z dt, so that LIGGGHTS's own int(extrude / (v_z dt)) is
    insert_every whatever the rounding (`liggghts.write_deck` writes this extrude)."""
    step_length = config.insertion.velocity[2] * config.run.dt
    insert_every = round(config.insertion.extrude_length / step_length)
    return insert_every, (insert_every + 0.5) * step_length


def number_fractions(config):
    """(fractions, mean mass): the number fraction of each species in the mix of the mass
    fractions and the mean particle mass (kg), as particledistribution/discrete computes them
    (mass fraction / particle mass, normalised; a species' expected particle mass where it has a
    size distribution)."""
    mass = config.material.density * np.pi / 6 * np.array([sizes.mean_cube(s) for s in config.species])
    fractions = np.array([s.mass_fraction for s in config.species]) / mass
    fractions /= fractions.sum()
    return fractions, float(fractions @ mass)


def packet_counts(rng, fractions, n):
    """Particles per species in a packet of n, as particledistribution/discrete's exact count:
    floor(n w_k) of species k, then each of the remaining ones to a species drawn with
    probability proportional to its remainder n w_k - floor(n w_k)."""
    exact = n * fractions
    counts = np.floor(exact).astype(int)
    remainders = np.cumsum(exact - counts)
    gap = n - int(counts.sum())
    for _ in range(gap):
        counts[min(int(np.searchsorted(remainders, rng.uniform() * gap)), len(counts) - 1)] += 1
    return counts


@dataclass(frozen=True)
class Insertions:
    """insert/stream's packets as inserted, per particle in the order of insertion: species
    index, diameter (m), insertion step, centre (x, y, -depth behind the face) (m) at it."""

    species: np.ndarray
    diameter: np.ndarray
    insert_step: np.ndarray
    centre: np.ndarray


def insert_stream(config, rng) -> Insertions:
    """insert/stream's packets (docs/physics.md, "Inflow"). Packet k enters at step
    1 + k insert_every with int(mean count + u) particles (u uniform in [0, 1); the last packet
    takes what is left of insertion.n_particles), species by `packet_counts`, placed largest
    species first by `_place_packet` clear of the particles of earlier packets near the
    insertion volume (those moved on at the insertion velocity: insert/stream checks against
    the particles that are there, the released ones included)."""
    ins, dt = config.insertion, config.run.dt
    v_step = ins.velocity[2] * dt  # m per step
    insert_every, extrude = stream_packets(config)
    fractions, mean_mass = number_fractions(config)
    per_packet = ins.mass_rate / mean_mass * insert_every * dt
    r_max = sizes.largest(config.species) / 2
    species, diameter = np.empty(0, dtype=np.int64), np.empty(0)
    centre, insert_step = np.empty((0, 3)), np.empty(0, dtype=np.int64)
    n_left, step = ins.n_particles, 1
    while n_left > 0:
        n = min(int(per_packet + rng.uniform()), n_left)
        s = np.repeat(np.arange(len(fractions)), packet_counts(rng, fractions, n))  # species after species
        d = diameters_of(config, rng, s)
        largest_first = np.argsort(-d, kind="stable")
        # the earlier particles where insert/stream looks, at their depth now (centre z = -depth):
        # from r_max in front of the face to extrude + 3 r_max behind it
        now = centre + np.outer(step - insert_step, [0.0, 0.0, v_step])
        near = (now[:, 2] <= r_max) & (now[:, 2] >= -(extrude + 3 * r_max))
        placed = _place_packet(rng, d[largest_first] / 2, now[near], diameter[near] / 2, config, extrude)
        species = np.concatenate([species, s[largest_first]])
        diameter = np.concatenate([diameter, d[largest_first]])
        centre = np.vstack([centre, placed])
        insert_step = np.concatenate([insert_step, np.full(n, step)])
        n_left -= n
        step += insert_every
    return Insertions(species, diameter, insert_step, centre)


def release_step(config, insertions: Insertions) -> np.ndarray:
    """The step insert/stream releases each inserted particle: its insertion step plus
    int(depth / (v_z dt)), the steps its centre takes to reach the face."""
    v_step = config.insertion.velocity[2] * config.run.dt
    return insertions.insert_step + ((RELEASE_TINY - insertions.centre[:, 2]) / v_step).astype(np.int64)


def stream_inflow(config, rng):
    """The inflow of insert/stream (mode "stream"): `insert_stream`'s particles, each released
    at its `release_step` where insert/stream releases it: at its inserted (x, y), behind the
    face by what is left of its depth after the whole steps (less than v_z dt), so that no two
    particles overlap while they wait."""
    inserted = insert_stream(config, rng)
    steps = release_step(config, inserted)
    v = np.asarray(config.insertion.velocity, dtype=float)
    position = inserted.centre + np.outer(steps - inserted.insert_step, v * config.run.dt)
    position[:, 2] += config.chute.insertion_z
    order = np.argsort(steps, kind="stable")
    velocity = np.broadcast_to(v, position.shape).copy()
    release_time = steps[order] * config.run.dt
    return Inflow(inserted.species[order], inserted.diameter[order], release_time, position[order], velocity)


def _place_packet(rng, radius, near, near_radius, config, extrude):
    """Centres (x, y, -depth) (m) of one packet's spheres of `radius`, placed one after another
    as insert/stream places them: the centre uniform on the face, the depth uniform in
    [r, extrude + r], drawn again while the sphere touches or overlaps one placed before it or
    one of `near` (centres, radii `near_radius`), or reaches through the half-pipe below the rim
    (which insert/stream does not check: the exported deck refuses a face where it could);
    MAX_ATTEMPTS_PER_PARTICLE tries per particle, pooled over the packet. The overlap test
    looks only at the spheres in the 27 cells around a candidate (`_Cells`)."""
    ins = config.insertion
    m, n = len(near), len(radius)
    centres = np.vstack([near, np.empty((n, 3))])
    radii = np.concatenate([near_radius, radius])
    cells = _Cells(CELL_MARGIN * 2 * float(radii.max()) if len(radii) else 1.0)
    for k in range(m):
        cells.add(k, centres[k])
    lo = np.array([ins.face_x[0], ins.face_y[0], 0.0])
    span = np.array([ins.face_x[1] - ins.face_x[0], ins.face_y[1] - ins.face_y[0], extrude])
    tries = 0
    for i, r in enumerate(radius):
        while True:
            if tries >= n * MAX_ATTEMPTS_PER_PARTICLE:
                raise ConfigError(
                    f"insertion.face_x/face_y: insert/stream placed only {i} of a packet's {n} particles "
                    f"in {tries} tries; enlarge the face, lower insertion.mass_rate or lengthen "
                    "insertion.extrude_length"
                )
            tries += 1
            c = lo + rng.uniform(size=3) * span
            c[2] = -(c[2] + r)
            if c[1] < 0 and np.hypot(c[0], c[1]) + r > pipe_radius(config):
                continue
            k = m + i
            close = cells.around(c)
            if close and np.any(np.sum((centres[close] - c) ** 2, axis=1) <= (radii[close] + r) ** 2):
                continue
            centres[k] = c
            cells.add(k, c)
            break
    return centres[m:]


def pipe_radius(config) -> float:
    """The half-pipe's radius (m) that inserted spheres must stay within below the rim; a mesh
    chute's face is checked against its facets instead (infinite here)."""
    return config.chute.radius if config.chute.walls == "half-pipe" else math.inf


def _random_sequential_packing(rng, radius, lo, hi, pipe_radius):
    """Non-overlapping centres for spheres of `radius` inside the box [lo, hi], each sphere also
    inside the half-pipe where it is below the rim. Cells of two largest radii (`_Cells`) keep
    the overlap test local."""
    n = len(radius)
    centres = np.empty((n, 3))
    cells = _Cells(CELL_MARGIN * 2 * float(radius.max()))
    for i, r in enumerate(radius):
        for _ in range(MAX_TRIES_PER_PARTICLE):
            c = rng.uniform(lo + r, hi - r) if np.all(hi - lo > 2 * r) else None
            if c is None:
                raise ConfigError(f"insertion face: smaller than a particle of diameter {2 * r} m")
            if c[1] < 0 and np.hypot(c[0], c[1]) + r > pipe_radius:
                continue
            near = cells.around(c)
            if near:
                d = np.linalg.norm(centres[near] - c, axis=1)
                if np.any(d < radius[near] + r):
                    continue
            centres[i] = c
            cells.add(i, c)
            break
        else:
            raise ConfigError(
                "insertion.face_x/face_y: could not place particle "
                f"{i} of {n} without overlap after {MAX_TRIES_PER_PARTICLE} tries; enlarge the face "
                "or lower insertion.mass_rate"
            )
    return centres


CELL_MARGIN = 1.001
"""`_Cells`' side, in largest diameters: a little more than one, so that a sphere in a cell not
next to a candidate's is farther than any two radii, rounding included."""


class _Cells:
    """A spatial hash of sphere centres in cubic cells of `side` (m): `around(c)` lists the
    spheres in the 3 x 3 x 3 cells around point c, every sphere closer than `side` to it among
    them. With spheres no larger than side / 2, the overlap tests of random sequential addition
    need no others: placing N spheres costs O(N), where bins along z alone cost O(N x the face's
    area), O(N^2) for a face that grows with N (experiments/tools/scaling.py)."""

    def __init__(self, side: float):
        self.side = side
        self.cells: dict[tuple[int, int, int], list[int]] = {}

    def _key(self, c):
        return tuple(int(v) for v in np.floor(np.asarray(c) / self.side))

    def add(self, index: int, c) -> None:
        self.cells.setdefault(self._key(c), []).append(index)

    def around(self, c) -> list[int]:
        x, y, z = self._key(c)
        get = self.cells.get
        return [
            j for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) for j in get((x + dx, y + dy, z + dz), ())
        ]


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
