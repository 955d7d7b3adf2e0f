"""The periodic chute (`[periodic]`): a steady flow of a bed of the mixture on a rough base of
frozen spheres, periodic along the flow (z, period `length`) and across it (x, period `width`),
inclined by chute.angle_deg through gravity. The standard case of segregation research
(LAMMPS's bench/in.chute, MercuryDPM's segregation drivers).

    results = simulate(config, seed=0)          # PeriodicResults
    write(path, results, command)               # /periodic in an HDF5 file

The bed: the base's spheres lie at random on the plane y = 0 (random sequential addition,
`base_positions`), touching nothing, above a flat floor at y = -base_diameter / 2 that holds up
any particle slipping between them; the mixture starts on a jittered lattice above them, at rest,
and falls, settles and flows. Every `run.record_every` steps a record holds the depth profiles
(bins of `profile_bin` along y, a particle counted in the bin of its centre), the flux and the
species' mean heights (`profiles`); `steady` averages the second half of the run.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxchute import sizes
from jaxchute.config import config_to_toml, list_cutoff
from jaxchute.insertion import Inflow, draw_particles
from jaxchute.state import FLOWING, LOST

LATTICE_SPACING = 1.1  # the filling's lattice, in largest diameters
LATTICE_JITTER = 0.05  # random offsets of the lattice sites, in lattice spacings
HEADROOM = 2.0  # the box above the filling, in filling heights: a flowing bed dilates
BED_SOLID_FRACTION = 0.6  # the bed's height for the segregation index: its volume at this packing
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
        ok = np.ones(len(ci), bool)
        for di, dj in offsets:
            ni, nj = (ci + di) % cells[0], (cj + dj) % cells[1]
            for other, beats in ((centre[ni, nj], None), (proposal[ni, nj], priority[ni, nj] > rank)):
                gap = cand - other
                gap -= np.array(side) * np.round(gap / np.array(side))
                close = np.sum(gap**2, axis=1) < d**2  # NaN (no centre) compares False
                ok &= ~(close if beats is None else close & beats)
        keep = np.flatnonzero(ok)[: target - count]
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


def bed(config, seed: int | None = None) -> Inflow:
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


def n_bins(config) -> int:
    """Depth bins of the profiles, from the floor to the box's top."""
    lo, hi, floor = box(config)
    return math.ceil((hi[1] - floor) / config.periodic.profile_bin)


def profiles(model, state, particles, subset):
    """One record of the periodic chute (the driver's `observe`), sums over the flowing
    particles: per depth bin (B,) their mass (kg), momentum (B, 3) (kg m/s), solid volume by
    species (B, S) (m^3) and count by species (B, S); the mass flux along the flow through a
    cross-section, sum(m v_z) / length (kg/s); the mean velocity (3,) (m/s); each species'
    mean height (S,) (m, NaN where none); the kinetic energy (J)."""
    cfg = model.case.periodic
    flowing = state.status == FLOWING
    y0 = -cfg.base_diameter / 2
    bins = n_bins(model.case)
    where = jnp.clip(jnp.floor((state.position[:, 1] - y0) / cfg.profile_bin).astype(jnp.int32), 0, bins - 1)
    where = jnp.where(flowing, where, bins)  # the others in a bin of their own, dropped
    mass = jnp.where(flowing, particles.mass, 0.0)
    volume = (4.0 / 3.0 * jnp.pi) * particles.radius**3
    by_species = jnp.where(flowing, particles.species, model.n_species)
    key = where * (model.n_species + 1) + by_species

    def per_bin(values):
        return jax.ops.segment_sum(values, where, num_segments=bins + 1)[:bins]

    def per_bin_species(values):
        table = jax.ops.segment_sum(values, key, num_segments=(bins + 1) * (model.n_species + 1))
        return table.reshape(bins + 1, model.n_species + 1)[:bins, : model.n_species]

    momentum = mass[:, None] * state.velocity
    species_volume = jax.ops.segment_sum(jnp.where(flowing, volume, 0.0), by_species, num_segments=model.n_species + 1)
    height_moment = jax.ops.segment_sum(
        jnp.where(flowing, volume * state.position[:, 1], 0.0), by_species, num_segments=model.n_species + 1
    )
    total_mass = jnp.sum(mass)
    return {
        "time": state.step * model.dt,
        "step": state.step,
        "mass": per_bin(mass),
        "momentum": per_bin(momentum),
        "volume": per_bin_species(jnp.where(flowing, volume, 0.0)),
        "count": per_bin_species(flowing.astype(jnp.int32)),
        "flux": jnp.sum(momentum[:, 2]) / cfg.length,
        "velocity_mean": jnp.sum(momentum, axis=0) / jnp.maximum(total_mass, 1e-30),
        "height_by_species": jnp.where(species_volume > 0, height_moment / jnp.maximum(species_volume, 1e-30), jnp.nan)[
            : model.n_species
        ],
        "kinetic_energy": 0.5 * jnp.sum(mass * jnp.sum(state.velocity**2, axis=-1)),
    }


@dataclasses.dataclass
class PeriodicResults:
    """A run of the periodic chute: its config, angle (deg) and seed; `series` (per record:
    time s, flux kg/s, velocity_mean m/s, height_by_species m, kinetic_energy J, and the
    segregation index); `profiles` (depth y of the bins' centres above the base plane (B,) m and
    per record velocity (T, B, 3) m/s, solid_fraction (T, B), concentration (T, B, S): each
    species' share of the solid volume); `steady`: the profiles averaged over the second half of
    the run; counts; whether it completed, and the fault's message; `final`: every particle at
    the end (position m, velocity m/s, diameter m, species, frozen), from which a run can go on
    (`bed_of`, `simulate(..., bed=...)`) or LAMMPS can start (lammps.py)."""

    config: object
    angle_deg: float
    seed: int
    series: dict
    profiles: dict
    steady: dict
    n_particles: int
    n_base: int
    n_lost: int
    completed: bool
    message: str
    wall_time_s: float
    n_rebuilds: int
    final: dict = dataclasses.field(default_factory=dict)


def segregation_index(height_by_species, large: int, small: int, bed_height):
    """(mean height of the large - mean height of the small) / bed height: 0 mixed, > 0 the large
    on top (the usual sign of size segregation in a chute flow)."""
    return (height_by_species[..., large] - height_by_species[..., small]) / bed_height


def _profiles(mass, momentum, volume, cell_volume):
    """velocity (m/s), solid fraction and concentration by species of sums per bin (leading axes
    kept) over bins of `cell_volume` (m^3, times the records summed)."""
    total = volume.sum(axis=-1)
    return {
        "velocity": np.where(mass[..., None] > 0, momentum / np.maximum(mass, 1e-300)[..., None], np.nan),
        "solid_fraction": total / cell_volume,
        "concentration": np.where(total[..., None] > 0, volume / np.maximum(total, 1e-300)[..., None], np.nan),
    }


def summarise(config, run, angle_deg: float, seed: int) -> PeriodicResults:
    """PeriodicResults of a finished run (a driver.CaseRun)."""
    p = config.periodic
    s = run.series
    y0 = -p.base_diameter / 2
    bins = n_bins(config)
    depth = y0 + (np.arange(bins) + 0.5) * p.profile_bin
    cell_volume = p.profile_bin * p.width * p.length

    mass, momentum, volume = (np.asarray(s[k], float) for k in ("mass", "momentum", "volume"))
    n_rec = len(s["time"])
    half = slice(n_rec // 2, n_rec)
    per_record = _profiles(mass, momentum, volume, cell_volume)
    steady = _profiles(*(x[half].sum(axis=0) for x in (mass, momentum, volume)), cell_volume * (n_rec - n_rec // 2))
    sizes_of = [sizes.mean_cube(sp) for sp in config.species]
    large, small = int(np.argmax(sizes_of)), int(np.argmin(sizes_of))
    bed_height = float(
        np.sum(run.inflow.diameter[n_base(config) :] ** 3) * math.pi / 6 / (BED_SOLID_FRACTION * p.width * p.length)
    )
    height = np.asarray(s["height_by_species"], float)
    series = {
        "time": np.asarray(s["time"], float),
        "flux": np.asarray(s["flux"], float),
        "velocity_mean": np.asarray(s["velocity_mean"], float),
        "height_by_species": height,
        "kinetic_energy": np.asarray(s["kinetic_energy"], float),
        "segregation_index": segregation_index(height, large, small, bed_height),
    }
    status = np.asarray(run.state.status)
    return PeriodicResults(
        config=config,
        angle_deg=float(angle_deg),
        seed=int(seed),
        series=series,
        profiles={"depth": depth, "time": series["time"], **per_record},
        steady={"depth": depth, **steady, "from_time": float(series["time"][n_rec // 2]) if n_rec else math.nan},
        n_particles=p.n_particles,
        n_base=n_base(config),
        n_lost=int(np.sum(status == LOST)),
        completed=run.fault is None,
        message=run.fault or "",
        wall_time_s=float(run.wall_time_s),
        n_rebuilds=int(np.asarray(run.state.n_rebuilds)),
        final={
            "position": np.asarray(run.state.position, float),
            "velocity": np.asarray(run.state.velocity, float),
            "diameter": np.asarray(run.inflow.diameter, float),
            "species": np.asarray(run.inflow.species, np.int32),
            "frozen": np.arange(len(status)) < n_base(config),
        },
    )


def bed_of(final: dict) -> Inflow:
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


def simulate(config, angle_deg=None, seed=None, progress=False, capacities=None, start=None):
    """Run the periodic chute of `config` at `angle_deg` (default chute.angle_deg) with the bed of
    `seed` (default insertion.seed), or from the bed `start` (an Inflow: `bed_of`, `tiled`), for
    run.t_end; returns (PeriodicResults, the grown Capacities)."""
    from jaxchute import driver
    from jaxchute.engine import case_config
    from jaxchute.model import build, case_inputs

    angle = config.chute.angle_deg if angle_deg is None else float(angle_deg)
    seed = config.insertion.seed if seed is None else int(seed)
    config = case_config(config, angle, seed)
    model = build(config)
    inflow = bed(config, seed) if start is None else start
    if len(inflow) != model.n:
        raise ValueError(f"the bed has {len(inflow)} particles, the config {model.n}")
    case = driver.Case(case_inputs(model, angle), inflow, f"periodic {angle:g} deg seed {seed}")
    (run,), capacities = driver.run(
        model, [case], observe=profiles, capacities=capacities, progress=progress, label=case.label
    )
    return summarise(config, run, angle, seed), capacities


def tree(results: PeriodicResults) -> dict:
    """The /periodic group of the HDF5 file (results.write_results' extra_groups)."""
    return {
        "config_toml": config_to_toml(results.config),
        "angle_deg": results.angle_deg,
        "seed": results.seed,
        "n_particles": results.n_particles,
        "n_base": results.n_base,
        "n_lost": results.n_lost,
        "completed": results.completed,
        "message": results.message,
        "wall_time_s": results.wall_time_s,
        "n_rebuilds": results.n_rebuilds,
        "series": results.series,
        "profiles": results.profiles,
        "steady": results.steady,
        "final": results.final,
    }


def write(path, results: PeriodicResults, command: str, output=None):
    """Write `results` to `path` (HDF5, atomic; `output`: as results.write_results) as the group
    /periodic."""
    from jaxchute.results import write_results

    return write_results(path, [], command=command, extra_groups={"periodic": tree(results)}, output=output)
