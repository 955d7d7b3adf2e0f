"""One case, run and summarised: `simulate()` and the `Results` of a finished run.

    results = simulate(config, angle_deg=45, seed=3)

A single run is the driver's batch of one slot (driver.py); sweeps (sweep.py), forward-mode
runs (estimators.py), the starts of differentiable rollouts (gradients.py) and the validation
runs (validation.py) are calls of the same driver.
"""

from __future__ import annotations

import numpy as np

from jaxchute import collection, domain, driver, filling, observables, packing, vessels
from jaxchute.config import config_to_toml, is_large, large_species_index
from jaxchute.driver import SimulationFault
from jaxchute.insertion import make_inflow
from jaxchute.model import build, case_config, case_inputs
from jaxchute.results import Results
from jaxchute.room import Capacities
from jaxchute.state import EXITED, FLOWING, LOST, WAITING

__all__ = ["simulate", "collect", "case_config", "SimulationFault"]


def simulate(
    config,
    angle_deg=None,
    seed=None,
    progress=False,
    capacities: Capacities | None = None,
    checkpoint=None,
    resume=None,
    remember=False,
    compile_ahead=False,
    settled=None,
) -> Results:
    """Run the case of `config` at `angle_deg` (default chute.angle_deg) with the inflow of
    `seed` (default insertion.seed); returns `Results`. A fault (NaN, blow-up) stops the run:
    the results up to there are returned with `completed = False` and the reason in `message`.
    `capacities`: the lists' room to start from (default: the model's first guess);
    `checkpoint`, `resume`, `remember`, `compile_ahead`: as `driver.run` (checkpoint.py, room.py).
    With `[fill]` the run starts from the settled fill `settled` (filling.Settled; default
    filling.settled_state: read from fill.state where it holds this case's, else packed and
    settled first)."""
    angle = config.chute.angle_deg if angle_deg is None else float(angle_deg)
    seed = config.insertion.seed if seed is None else int(seed)
    config = case_config(config, angle, seed)
    model = build(config)
    label = f"seed {seed}" if config.gravity.vector else f"{angle:g} deg seed {seed}"  # a vessel: no angle
    if config.fill.enabled and resume is None:
        if settled is None:
            settled, _ = filling.settled_state(config, progress=progress)
        case = driver.Case(case_inputs(model, angle), settled.inflow, label, start=settled.start)
    elif config.fill.enabled:  # the checkpoint holds the state; the fill's particles, as packed
        case = driver.Case(case_inputs(model, angle), packing.packed_inflow(config, seed), label)
    else:
        case = driver.Case(case_inputs(model, angle), make_inflow(config, seed=seed), label)
    (run,), capacities = driver.run(
        model,
        [case],
        capacities=capacities,
        progress=progress,
        label=case.label,
        checkpoint=checkpoint,
        resume=resume,
        remember=remember,
        compile_ahead=compile_ahead,
    )
    return collect(config, run, capacities)


def collect(config, run: driver.CaseRun, capacities: Capacities | None = None) -> Results:
    """Results of a finished (or stopped) run of `config`'s case from the driver's CaseRun."""
    state, particles = run.state, run.particles
    status = np.asarray(state.status)
    collecting = config.collection.enabled
    # with the collection box a bead that left the chute flies on (FLOWING): its exit time tells
    exited = np.flatnonzero(np.isfinite(np.asarray(state.exit_time)) if collecting else status == EXITED)
    exited = exited[np.argsort(np.asarray(state.exit_time)[exited], kind="stable")]
    species = np.asarray(particles.species)
    diameter = np.asarray(run.inflow.diameter, np.float64)  # the inflow's, in float64
    large = is_large(config, species, diameter)
    inserted = status != WAITING
    volume = diameter**3
    phi_bar = float(volume[inserted & large].sum() / max(volume[inserted].sum(), 1e-300))
    exit_time = np.asarray(state.exit_time, np.float64)[exited]
    exit_velocity = np.asarray(state.exit_velocity, np.float64)[exited]
    summary = observables.summarize_exits(
        exit_time,
        diameter[exited],
        large[exited],
        phi_bar,
        config.analysis.bin_width,
        exit_velocity=exit_velocity,
    )
    bins = summary.pop("bins")
    n_steps = int(state.step)
    if collecting:
        box = collection.summary(
            config, np.asarray(state.position), species, diameter, status, np.asarray(state.velocity)
        )
        past = np.asarray(state.position)[:, 2] > config.chute.length  # the box lies past the chute's exit
        rest = domain.at_rest(status, past, state.velocity, config.collection.rest_speed)
        completed = run.fault is None and rest
        message = run.fault or (
            f"completed: every bead rests (slower than {config.collection.rest_speed} m/s) past the chute's end"
            if completed
            else f"stopped at t_end = {config.run.t_end} s with beads still moving (or in the chute)"
        )
        experiment = {
            # Eq. 1 is per species: the large species' (the last listed, or analysis.large_species)
            "segregation_intensity_expt": float(box["segregation_intensity"][large_species_index(config)]),
            "n_collected": box["n_collected"],
        }
    else:
        box, experiment = {}, {}
        completed = run.fault is None and not np.any(status <= FLOWING)
        message = run.fault or (
            "completed: every particle has left the chute"
            if completed
            else f"stopped at t_end = {config.run.t_end} s with particles still in the chute"
        )
    drum = vessels.bed(config, np.asarray(state.position, np.float64), diameter / 2, ~large, status == FLOWING)
    capacity = capacities.list_sizes(capacities.n) if capacities else (0, 0)
    return Results(
        angle_deg=config.chute.angle_deg,
        seed=config.insertion.seed,
        config_toml=config_to_toml(config),
        n_inserted=int(inserted.sum()),
        n_exited=len(exited),
        n_lost=int((status == LOST).sum()),
        **{k: float(v) for k, v in summary.items()},
        exit_time=exit_time,
        exit_species=species[exited].astype(np.int32),
        exit_velocity=exit_velocity,
        exit_release_time=np.asarray(particles.release_time, np.float64)[exited],
        exit_diameter=diameter[exited],
        exit_position=np.asarray(state.exit_position, np.float64)[exited],
        series=run.series,
        bins=bins,
        snapshots=snapshot_tree(run.snapshots),
        collection=box,
        extra_attrs={
            **experiment,
            **drum,
            "message": message,
            "completed": completed,
            "fault": run.fault is not None,
            "n_steps": n_steps,
            "simulated_time_s": n_steps * config.run.dt,
            "wall_time_s": run.wall_time_s,
            "n_rebuilds": int(state.n_rebuilds),
            "n_overflows": run.n_overflows,
            "neighbor_capacity": capacity[0],
            "cell_capacity": capacity[1],
            "contact_capacity": capacities.contact_room(capacities.n) if capacities else 0,
            "wall_contact_capacity": capacities.wall_room(capacities.n) if capacities else 0,
            "phi_bar": phi_bar,
            "precision": config.run.precision,
        },
    )


def snapshot_tree(frames):
    """The `snapshots` group of a run (results.py writes it): `time` (T,) s, `step` (T,) and one
    subgroup per frame, 00000, 00001, ... ({} without frames)."""
    if not frames:
        return {}
    tree = {"time": np.array([f["time"] for f in frames]), "step": np.array([f["step"] for f in frames])}
    tree.update({f"{k:05d}": frame for k, frame in enumerate(frames)})
    return tree
