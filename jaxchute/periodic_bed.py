"""The periodic bed as a domain (`[periodic]`): a rough base of frozen spheres on a floor, a box
one period long along the flow (z, `length`) and across it (x, `width`), inclined by
chute.angle_deg through gravity; the mixture starts on a jittered lattice above the base.

    domain = periodic_bed.domain(config, dtype)   # the model's domain of a periodic config
    inflow = periodic_bed.inflow(config, seed)    # the base and the filling, an Inflow at t = 0

The base's spheres lie at random on the plane y = 0 (random sequential addition,
`base_positions`), touching nothing, above a flat floor at y = -base_diameter / 2 that holds up
any particle slipping between them. The run and its summary: periodic.py.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxchute import neighbors, sizes
from jaxchute.chute import GRAVITY
from jaxchute.config import list_cutoff
from jaxchute.domain import PARKING_SPACING, Domain, list_reach
from jaxchute.insertion import Inflow, draw_particles
from jaxchute.walls import Floor

LATTICE_SPACING = 1.1  # the filling's lattice, in largest diameters
LATTICE_JITTER = 0.05  # random offsets of the lattice sites, in lattice spacings
HEADROOM = 2.0  # the box above the filling, in filling heights: a flowing bed dilates
RSA_ROUNDS = 400  # most rounds of random sequential addition before giving up


def n_base(config) -> int:
    """Frozen spheres of the base: periodic.base_coverage of the floor's area in their sections."""
    p = config.periodic
    return max(1, round(p.base_coverage * p.length * p.width / (math.pi * p.base_diameter**2 / 4)))


def base_positions(config, rng: np.random.Generator) -> np.ndarray:
    """(n_base, 3) m: centres of non-overlapping spheres of base_diameter at random on y = 0 of the
    periodic floor [-width/2, width/2) x [0, length), by random sequential addition: in each
    round every empty cell of a grid of side d / sqrt(2) (which holds one centre at most) draws a
    candidate; a candidate is kept if it is at least d from every kept centre and from every
    candidate of a higher rank (a random priority) near it."""
    p = config.periodic
    d, target = p.base_diameter, n_base(config)
    side = (p.width, p.length)
    cells = [max(1, math.floor(s / (d / math.sqrt(2)))) for s in side]
    cell = [s / c for s, c in zip(side, cells)]
    centre = np.full((*cells, 2), np.nan)
    reach = math.ceil(d / min(cell))  # cells within which a centre can be closer than d
    offsets = [(i, j) for i in range(-reach, reach + 1) for j in range(-reach, reach + 1) if (i, j) != (0, 0)]
    offsets.sort(key=lambda o: o[0] ** 2 + o[1] ** 2)  # the nearest cells first: they rule out the most
    period = np.array(side)

    def close(cand, other):
        """Whether each centre of `other` (k, 2) is nearer than d to the candidate beside it in
        `cand` (k, 2), across the periodic floor; NaN (no centre) never is."""
        gap = cand - other
        gap -= period * np.round(gap / period)
        return np.sum(gap**2, axis=1) < d**2

    count = 0
    for _ in range(RSA_ROUNDS):
        empty = np.isnan(centre[..., 0])
        ci, cj = np.nonzero(empty)
        cand = np.stack([(ci + rng.random(len(ci))) * cell[0], (cj + rng.random(len(cj))) * cell[1]], axis=1)
        rank = rng.permutation(len(ci))
        proposal = np.full_like(centre, np.nan)
        proposal[ci, cj] = cand
        priority = np.full(cells, -1)
        priority[ci, cj] = rank
        # a candidate is kept unless a kept centre, or a candidate of a higher rank, in a cell
        # near it is too close: each test only on the candidates no earlier one ruled out
        alive = np.arange(len(ci))
        for against_kept in (True, False):
            for di, dj in offsets:
                ni, nj = (ci[alive] + di) % cells[0], (cj[alive] + dj) % cells[1]
                if against_kept:
                    out = close(cand[alive], centre[ni, nj])
                else:
                    out = close(cand[alive], proposal[ni, nj]) & (priority[ni, nj] > rank[alive])
                alive = alive[~out]
        keep = alive[: target - count]
        centre[ci[keep], cj[keep]] = cand[keep]
        count += len(keep)
        if count == target:
            xz = centre[~np.isnan(centre[..., 0])]
            return np.column_stack([xz[:, 0] - p.width / 2, np.zeros(len(xz)), xz[:, 1]])
    raise ValueError(
        f"periodic.base_coverage = {p.base_coverage}: random sequential addition placed {count} of "
        f"{target} base spheres in {RSA_ROUNDS} rounds; allowed: a smaller coverage"
    )


def filling_layout(config) -> tuple[int, int, int, float]:
    """(sites across, sites along, layers, spacing m) of the filling's lattice."""
    p = config.periodic
    spacing = LATTICE_SPACING * sizes.largest(config.species)
    nx, nz = max(1, math.floor(p.width / spacing)), max(1, math.floor(p.length / spacing))
    return nx, nz, math.ceil(p.n_particles / (nx * nz)), spacing


def fill_top(config) -> float:
    """The filling's highest centre (m) above the base plane."""
    _, _, layers, spacing = filling_layout(config)
    return config.periodic.base_diameter / 2 + spacing * (layers + 0.5)


def inflow(config, seed: int | None = None) -> Inflow:
    """The bed of `seed` (default insertion.seed) as an Inflow released at t = 0 and at rest: the
    base's spheres first (species 0; the model freezes the first n_base particles), then the
    mixture on a jittered lattice above them, its species and diameters drawn by mass fraction."""
    p = config.periodic
    rng = np.random.default_rng(config.insertion.seed if seed is None else seed)
    base = base_positions(config, rng)
    species, diameter = draw_particles(config, rng, p.n_particles)
    nx, nz, layers, spacing = filling_layout(config)
    i, k, j = np.meshgrid(np.arange(nx), np.arange(layers), np.arange(nz), indexing="ij")
    sites = np.stack([i.ravel(), k.ravel(), j.ravel()], axis=1)
    sites = sites[np.lexsort((sites[:, 2], sites[:, 0], sites[:, 1]))][: p.n_particles]  # lowest layers first
    x = -p.width / 2 + (sites[:, 0] + 0.5) * (p.width / nx)
    z = (sites[:, 2] + 0.5) * (p.length / nz)
    y = p.base_diameter / 2 + spacing * (sites[:, 1] + 1.0)
    jitter = LATTICE_JITTER * spacing * rng.uniform(-1, 1, (p.n_particles, 3))
    filling = np.column_stack([x, y, z]) + jitter
    n = len(base) + p.n_particles
    return Inflow(
        species=np.concatenate([np.zeros(len(base), int), species]),
        diameter=np.concatenate([np.full(len(base), p.base_diameter), diameter]),
        release_time=np.zeros(n),
        position=np.concatenate([base, filling]),
        velocity=np.zeros((n, 3)),
    )


def box(config) -> tuple[np.ndarray, np.ndarray, float]:
    """(lower corner (3,), upper corner (3,), floor height) m of the flow's box: one period
    along x and z; along y from below the floor to HEADROOM filling heights above the filling."""
    p = config.periodic
    floor = -p.base_diameter / 2
    top = fill_top(config) * (1 + HEADROOM)
    margin = list_cutoff(config)
    return np.array([-p.width / 2, floor - margin, 0.0]), np.array([p.width / 2, top, p.length]), floor


def continued(final: dict) -> Inflow:
    """The bed a run ended with (PeriodicResults.final, or /periodic/final of a results file) as
    an Inflow to start another run from: same particles, places and velocities (spins and
    contact histories start at zero)."""
    n = len(final["diameter"])
    return Inflow(
        species=np.asarray(final["species"], int),
        diameter=np.asarray(final["diameter"], float),
        release_time=np.zeros(n),
        position=np.asarray(final["position"], float),
        velocity=np.where(np.asarray(final["frozen"])[:, None], 0.0, np.asarray(final["velocity"], float)),
    )


def tiled(config, bed: Inflow, across: int, along: int):
    """(config, bed) of a box `across` x `along` times as wide and long, the bed repeated
    periodically: the same flow, more particles (for scaling studies). The base comes first."""
    p = config.periodic
    frozen = np.arange(len(bed)) < n_base(config)
    shifts = [(i * p.width, k * p.length) for i in range(across) for k in range(along)]

    def repeat(mask):
        position = np.concatenate([bed.position[mask] + [dx, 0.0, dz] for dx, dz in shifts])
        position[:, 0] = position[:, 0] - p.width / 2 * (across - 1)  # the box stays centred on x = 0
        return position

    def part(mask):
        return (
            np.tile(bed.species[mask], len(shifts)),
            np.tile(bed.diameter[mask], len(shifts)),
            repeat(mask),
            np.tile(bed.velocity[mask], (len(shifts), 1)),
        )

    base, flow = part(frozen), part(~frozen)
    n = len(bed) * len(shifts)
    big = dataclasses.replace(
        config,
        periodic=dataclasses.replace(
            p,
            width=p.width * across,
            length=p.length * along,
            n_particles=p.n_particles * len(shifts),
            base_coverage=n_base(config) * math.pi * p.base_diameter**2 / 4 / (p.width * p.length),  # the actual
        ),
    )
    if n_base(big) != len(base[0]):
        raise ValueError(f"the tiled base has {len(base[0])} spheres, its config {n_base(big)}")
    return big, Inflow(
        species=np.concatenate([base[0], flow[0]]),
        diameter=np.concatenate([base[1], flow[1]]),
        release_time=np.zeros(n),
        position=np.concatenate([base[2], flow[2]]),
        velocity=np.concatenate([base[3], flow[3]]),
    )


def domain(config, dtype) -> Domain:
    """The periodic bed's Domain, its grid in `dtype`: one period along x and z, the floor, the
    base's spheres frozen (the first n_base particles), parking above the box; no exit, no rim.
    A particle is lost once it leaves the box's top."""
    n = n_base(config) + config.periodic.n_particles
    lo, hi, floor = box(config)
    cutoff = list_cutoff(config)
    _, skin = list_reach(config.species)
    spacing = PARKING_SPACING * cutoff
    xs = lo[0] + spacing * (np.arange(max(1, math.floor((hi[0] - lo[0]) / spacing))) + 0.5)
    zs = lo[2] + spacing * (np.arange(max(1, math.floor((hi[2] - lo[2]) / spacing))) + 0.5)
    layers = math.ceil(n / (len(xs) * len(zs)))
    ys = hi[1] + 2 * cutoff + spacing * np.arange(layers)
    x, y, z = np.meshgrid(xs, ys, zs, indexing="ij")
    parking = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)[:n]
    top = ys[-1] + 2 * cutoff
    size = np.array([hi[0] - lo[0], top - lo[1], hi[2] - lo[2]], dtype)
    grid = neighbors.Grid(lo.astype(dtype), size, cutoff, skin, periodic=(True, False, True))
    return Domain(
        kind="periodic bed",
        walls=(Floor(floor, (lo[0], hi[0], lo[2], hi[2])),),
        mesh=None,
        grid=grid,
        parking=parking,
        face_z=0.0,
        max_speed=3.0 * GRAVITY * config.run.t_end + 1.0,  # no faster than a free fall for the whole run
        row_capacity=neighbors.row_capacity_estimate(grid, sizes.smallest(config.species) / 2, solid_fraction=0.6),
        n_frozen=n_base(config),
    )
