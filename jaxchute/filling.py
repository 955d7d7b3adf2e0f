"""The settle of a fill (`[fill]`) and its saved state: the region packed by packing.py is
settled under gravity until it is at rest, and the settled state saved, so that the run proper
(and a second run or a sweep of the case) starts from it instead of filling again.

    settled = settle(config)                                 # pack, then a run of the case's model until at rest
    settled, read = settled_states(config, [(30.0, 0), (30.0, 1)])   # from fill.state; the missing settled, added
    write_state("settled.h5", settled, config, command)      # /settled/HASH: the state under its case's hash
    runs, _ = driver.run(model, [driver.Case(inputs, settled.inflow, start=settled.start)])

The settle is a run of the case's own model and gravity (model.case_inputs): every particle
released at t = 0 at rest, until the mean translational kinetic energy of the particles in play
falls below `fill.settle_ke` (J per particle: LIGGGHTS's `compute ke` over the atom count, thermo's
ke with `thermo_modify norm yes`), checked at each chunk boundary (about every 2000 steps), or
until `fill.settle_max_time`. The settled state is everything a chunk boundary carries:
positions, velocities, spins, forces and torques, status, the open contacts' tangential
histories (pairs and walls) and the mesh's candidate facets; the run proper starts from it at
t = 0 (`model.resumed_state`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxchute import driver, model
from jaxchute.config import ConfigError, config_to_toml
from jaxchute.insertion import Inflow
from jaxchute.packing import packed_inflow, region_of, solid_fraction
from jaxchute.state import FLOWING, open_contacts

FORMAT = 1  # the layout of a settled state's group /settled/HASH
INFO = ("config_hash", "time_s", "n_steps", "at_rest", "kinetic_energy", "settle_ke", "packed_solid_fraction", "n_lost")


def mean_kinetic_energy(status, velocity, mass) -> float:
    """The mean translational kinetic energy (J) per particle in play (FLOWING; 0 where none)."""
    flowing = np.asarray(status) == FLOWING
    v = np.asarray(velocity, np.float64)[flowing]
    m = np.asarray(mass, np.float64)[flowing]
    return float(0.5 * np.sum(m * np.sum(v**2, axis=1)) / max(1, int(flowing.sum())))


def at_rest(settle_ke: float):
    """The settle's end (driver.run's `until`): the mean kinetic energy per particle in play below
    `settle_ke` (J)."""

    def rule(status, velocity, particles) -> bool:
        return mean_kinetic_energy(status, velocity, particles.mass) < settle_ke

    return rule


@dataclass(frozen=True)
class Settled:
    """A settled fill: `inflow` (its particles: species, diameters m, the settled places m and
    velocities m/s, released at t = 0), `start` (model.resumed_state's arrays: position,
    velocity, spin, force, torque, status, wall {name: (N, slots, ...)}, facets (N, K), pairs
    (2, C) and pair {name: (C, ...)}, the open contacts), and how it went (`info`: config_hash,
    time_s, n_steps, at_rest, kinetic_energy J per particle, packed_solid_fraction, n_lost)."""

    inflow: Inflow
    start: dict
    info: dict


def hash_key(config):
    """The part of a case's config its settled state depends on: [run]'s t_end, snapshots and
    checkpoints, [analysis], [optimise] and fill.state set to their defaults."""
    default_run = type(config.run)()
    return dataclasses.replace(
        config,
        run=dataclasses.replace(
            config.run,
            t_end=default_run.t_end,
            snapshot_every=default_run.snapshot_every,
            checkpoint_every=default_run.checkpoint_every,
        ),
        analysis=type(config.analysis)(),
        optimise=type(config.optimise)(),
        fill=dataclasses.replace(config.fill, state=""),
    )


def config_hash(config) -> str:
    """sha256 of the case's `hash_key` config as TOML and the bytes of its mesh files: equal
    hashes, the same settled state."""
    h = hashlib.sha256(config_to_toml(hash_key(config)).encode())
    for path in config.chute.mesh:
        h.update(b"\0" + hashlib.sha256(Path(path).read_bytes()).digest())
    return h.hexdigest()


def check_region(config, domain) -> None:
    """ConfigError where the fill's region reaches out of the domain's box, or past its exit
    plane where an exit leaves the flow (its particles would be lost or leave at once)."""
    lo, hi = region_of(config.fill).bounds()
    box_lo = np.asarray(domain.grid.origin, float)
    box_hi = box_lo + np.asarray(domain.grid.size, float)
    keys = "fill.lower, fill.upper" if config.fill.region == "box" else "fill.centre, radius, length"
    corners = np.array([[(lo, hi)[k >> a & 1][a] for a in range(3)] for k in range(8)])
    past = float(np.max(domain.beyond(corners, np)))
    if domain.rest_speed is None and past > 0:
        raise ConfigError(
            f"{keys}: the region reaches {past:g} m past the exit plane (normal {list(domain.exit_normal)}, "
            f"at {domain.exit_at:g} m; a chute's z = chute.length), where particles leave; "
            "allowed: a region short of it"
        )
    if np.any(lo < box_lo) or np.any(hi > box_hi):
        raise ConfigError(
            f"{keys}: the region [{', '.join(f'{v:g}' for v in lo)}] .. [{', '.join(f'{v:g}' for v in hi)}] m "
            f"reaches out of the domain's box [{', '.join(f'{v:g}' for v in box_lo)}] .. "
            f"[{', '.join(f'{v:g}' for v in box_hi)}] m; allowed: a region inside it (inside the walls)"
        )


def settle_cases(config, cases, progress: bool = False, n_slots: int = 1, devices=None) -> list[Settled]:
    """Pack and settle the fill of each (angle, seed) of `cases` (of `config`'s case otherwise):
    one run of the case's model through a batch of `n_slots` slots (a sweep's: driver.run),
    each case until `at_rest` or fill.settle_max_time, the slots at most the cases, a multiple of
    the `devices` (default one). Returns one Settled per case, in order."""
    if not cases:
        return []
    per = len(devices) if devices else 1
    n_slots = per * math.ceil(min(n_slots, len(cases)) / per)
    m = model.build(config)
    check_region(config, m.domain)
    configs = [model.case_config(config, a, seed) for a, seed in cases]
    inflows = [packed_inflow(c) for c in configs]
    last = math.ceil(config.fill.settle_max_time / m.dt - 1e-9)
    runs, _ = driver.run(
        m,
        [
            driver.Case(_held(model.case_inputs(m, a)), inflow, f"fill {a:g} deg seed {seed}")
            for (a, seed), inflow in zip(cases, inflows)
        ],
        n_slots=n_slots,
        devices=devices,
        last_step=last,
        until=at_rest(config.fill.settle_ke),
        progress=progress,
        label="fill" if len(cases) == 1 else f"fill of {len(cases)} cases",
    )
    return [_settled(c, inflow, run, m.dt) for c, inflow, run in zip(configs, inflows, runs)]


def _held(inputs):
    """A settle's CaseInputs: its meshes held still where they are at t = 0 and none removed
    (mesh.Rates.still), as the exported deck holds them; the run proper's clock, and with it the
    meshes' `start` and `remove_at`, starts at the settle's end."""
    return inputs if inputs.mesh_rates is None else inputs._replace(mesh_rates=inputs.mesh_rates.still())


def settle(config, progress: bool = False) -> Settled:
    """The settled fill of `config`'s case (its angle and seed)."""
    return settle_cases(config, [(config.chute.angle_deg, config.insertion.seed)], progress)[0]


def _settled(config, inflow, run, dt) -> Settled:
    """The Settled of a case's settle run (a driver.CaseRun) from its packed `inflow`."""
    if run.fault is not None:
        raise driver.SimulationFault(f"the settle of the fill: {run.fault}")
    state, nbrs = run.state, run.nbrs
    opened = np.asarray(open_contacts(state.pair))
    status = np.asarray(state.status)
    ke = mean_kinetic_energy(status, state.velocity, np.asarray(run.particles.mass))
    start = {
        **{k: np.asarray(getattr(state, k)) for k in ("position", "velocity", "spin", "force", "torque", "status")},
        "wall": {k: np.asarray(v) for k, v in state.wall.items()},
        "facets": np.asarray(state.facets),
        "pairs": np.asarray(nbrs.idx)[:, opened],
        "pair": {k: np.asarray(v)[opened] for k, v in state.pair.items()},
    }
    n_steps = int(state.step)
    info = {
        "config_hash": config_hash(config),
        "time_s": n_steps * dt,
        "n_steps": n_steps,
        "at_rest": ke < config.fill.settle_ke,
        "kinetic_energy": ke,
        "settle_ke": config.fill.settle_ke,
        "packed_solid_fraction": solid_fraction(region_of(config.fill), inflow.diameter / 2),
        "n_lost": int(np.sum(status != FLOWING)),
    }
    settled_inflow = dataclasses.replace(
        inflow, position=np.asarray(state.position, np.float64), velocity=np.asarray(state.velocity, np.float64)
    )
    return Settled(settled_inflow, start, info)


def tree(settled: Settled, config) -> dict:
    """One case's group of a state file: its info as attributes, the config as TOML, the
    particles and the start's arrays."""
    inflow = settled.inflow
    return {
        "format": FORMAT,
        **settled.info,
        "config_toml": config_to_toml(config),
        "species": np.asarray(inflow.species, np.int32),
        "diameter": np.asarray(inflow.diameter, np.float64),
        "start": settled.start,
    }


def write_states(path, groups: dict, command: str, output=None) -> Path:
    """Write a state file (HDF5, atomic: results.write_results' rule): /settled/HASH per case,
    `groups` {config hash: `tree`}."""
    from jaxchute.results import write_results

    return write_results(path, [], command=command, extra_groups={"settled": groups}, output=output)


def write_state(path, settled: Settled, config, command: str, output=None) -> Path:
    """Write one case's settled state to `path` as a new state file."""
    return write_states(path, {settled.info["config_hash"]: tree(settled, config)}, command, output)


def read_groups(path) -> dict:
    """{config hash: group tree} of the state file `path` ({} where there is no file). A file
    that is not a state file is a ConfigError naming fill.state."""
    from jaxchute.results import load_group

    path = Path(path)
    if not path.exists():
        return {}
    try:
        groups = load_group(path, "settled")
    except (OSError, KeyError) as e:
        raise ConfigError(
            f"fill.state = {str(path)!r}: not a settled state ({' '.join(str(e).split())}); allowed: a file "
            "that `jaxchute fill` or a run with [fill] wrote, or a path where none is yet"
        ) from None
    for name, g in groups.items():
        if not isinstance(g, dict) or int(g.get("format", -1)) != FORMAT or "start" not in g:
            raise ConfigError(
                f"fill.state = {str(path)!r}: /settled/{name} is not a settled state of format {FORMAT}; allowed: "
                "a file that this jaxchute's `fill` or a run with [fill] wrote"
            )
    return groups


def _of_group(g: dict) -> Settled:
    start = g["start"]
    inflow = Inflow.at_once(g["species"], g["diameter"], start["position"], start["velocity"])
    return Settled(inflow, {k: start[k] for k in start}, {k: g[k] for k in INFO})


def read_state(path, config) -> Settled | None:
    """The settled state of `config`'s case in the state file `path` (its config_hash), or None
    (no file, or none of this case in it)."""
    g = read_groups(path).get(config_hash(config))
    return None if g is None else _of_group(g)


def settled_states(config, cases, progress=False, command="", output=None, n_slots=1, devices=None):
    """(one Settled per (angle, seed) of `cases`, per case whether it was read from fill.state):
    those the file holds are read, the others settled in one batch (`settle_cases`) and, with
    fill.state, added to it (the cases already there kept)."""
    path = config.fill.state
    groups = read_groups(path) if path else {}
    configs = [model.case_config(config, a, seed) for a, seed in cases]
    hashes = [config_hash(c) for c in configs]
    missing = [k for k, h in enumerate(hashes) if h not in groups]
    fresh = settle_cases(config, [cases[k] for k in missing], progress, n_slots, devices)
    if missing and path:
        new = {hashes[k]: tree(st, configs[k]) for k, st in zip(missing, fresh)}
        write_states(path, {**groups, **new}, command or "jaxchute fill", output=output)
    settled = dict(zip(missing, fresh))
    out = [settled[k] if k in settled else _of_group(groups[h]) for k, h in enumerate(hashes)]
    return out, [k not in settled for k in range(len(cases))]


def settled_state(config, progress: bool = False, command: str = "", output=None) -> tuple[Settled, bool]:
    """(the settled state of `config`'s case, whether it was read from fill.state)."""
    (one,), (read,) = settled_states(
        config, [(config.chute.angle_deg, config.insertion.seed)], progress, command, output
    )
    return one, read


__all__ = [
    "mean_kinetic_energy",
    "at_rest",
    "Settled",
    "hash_key",
    "config_hash",
    "check_region",
    "settle_cases",
    "settle",
    "tree",
    "write_states",
    "write_state",
    "read_groups",
    "read_state",
    "settled_states",
    "settled_state",
]
