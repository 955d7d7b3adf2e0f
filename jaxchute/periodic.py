"""Runs of the periodic chute (`[periodic]`) and their summary: a steady flow of a bed of the
mixture on a rough base of frozen spheres (its domain: periodic_bed.py), periodic along the
flow and across it, inclined by chute.angle_deg through gravity. The standard case of
segregation research (LAMMPS's bench/in.chute, MercuryDPM's segregation drivers).

    results = simulate(config, seed=0)          # PeriodicResults
    write(path, results, command)               # /periodic in an HDF5 file

The bed starts at rest on its lattice, falls, settles and flows. Every `run.record_every` steps
a record holds the depth profiles (bins of `profile_bin` along y, a particle counted in the bin
of its centre), the flux and the species' mean heights (`profiles`); `steady` averages the
second half of the run.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxchute import periodic_bed, sizes
from jaxchute.config import config_to_toml
from jaxchute.state import FLOWING, LOST

BED_SOLID_FRACTION = 0.6  # the bed's height for the segregation index: its volume at this packing


def n_bins(config) -> int:
    """Depth bins of the profiles, from the floor to the box's top."""
    lo, hi, floor = periodic_bed.box(config)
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
    the run; counts; whether it completed, and the fault's message; wall_time_s, the run's wall
    time (s), of which compile_time_s went to the first calls of its programs (tracing, lowering,
    compiling or loading from the compilation cache: driver._call_chunk) and steps_time_s to the
    rest of its chunks (the steps, and the host's work between chunks); `final`: every particle at
    the end (position m, velocity m/s, diameter m, species, frozen), from which a run can go on
    (`periodic_bed.continued`, `simulate(..., start=...)`) or LAMMPS can start (lammps.py)."""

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
    compile_time_s: float = 0.0
    steps_time_s: float = 0.0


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
        np.sum(run.inflow.diameter[periodic_bed.n_base(config) :] ** 3)
        * math.pi
        / 6
        / (BED_SOLID_FRACTION * p.width * p.length)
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
        n_base=periodic_bed.n_base(config),
        n_lost=int(np.sum(status == LOST)),
        completed=run.fault is None,
        message=run.fault or "",
        wall_time_s=float(run.wall_time_s),
        n_rebuilds=int(np.asarray(run.state.n_rebuilds)),
        compile_time_s=float(sum(c["compile_s"] for c in run.chunks)),
        steps_time_s=float(sum(c["wall_s"] - c["compile_s"] for c in run.chunks)),
        final={
            "position": np.asarray(run.state.position, float),
            "velocity": np.asarray(run.state.velocity, float),
            "diameter": np.asarray(run.inflow.diameter, float),
            "species": np.asarray(run.inflow.species, np.int32),
            "frozen": np.arange(len(status)) < periodic_bed.n_base(config),
        },
    )


def simulate(config, angle_deg=None, seed=None, progress=False, capacities=None, start=None, remember=False):
    """Run the periodic chute of `config` at `angle_deg` (default chute.angle_deg) with the bed of
    `seed` (default insertion.seed), or from the bed `start` (an Inflow: periodic_bed.continued,
    periodic_bed.tiled), for run.t_end; `remember`: start from the lists' room the last run of
    the case kept, and keep this run's (driver.run); returns (PeriodicResults, the grown Capacities)."""
    from jaxchute import driver
    from jaxchute.engine import case_config
    from jaxchute.model import build, case_inputs

    angle = config.chute.angle_deg if angle_deg is None else float(angle_deg)
    seed = config.insertion.seed if seed is None else int(seed)
    config = case_config(config, angle, seed)
    model = build(config)
    inflow = periodic_bed.inflow(config, seed) if start is None else start
    if len(inflow) != model.n:
        raise ValueError(f"the bed has {len(inflow)} particles, the config {model.n}")
    case = driver.Case(case_inputs(model, angle), inflow, f"periodic {angle:g} deg seed {seed}")
    (run,), capacities = driver.run(
        model,
        [case],
        observe=profiles,
        capacities=capacities,
        progress=progress,
        label=case.label,
        remember=remember,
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
        "compile_time_s": results.compile_time_s,
        "steps_time_s": results.steps_time_s,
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
