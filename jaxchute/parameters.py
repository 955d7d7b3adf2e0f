"""The design parameters of `optimise --params`: the float config keys that a run takes per case,
so that runs at many values of them are ONE vmapped program (sweep.run_variants).

    bounds = check_design(config, ["chute.angle_deg", "wall.friction"], {"chute.angle_deg": (15, 60), ...})
    config_at(config, {"chute.angle_deg": 40.0, "wall.friction": 0.3})     # a validated Config
    values_of(config, keys)                                                 # the config's values

Per case a run takes (driver.Case) its CaseInputs (the angle, gravity, the contact properties of
[material] and [wall]: model.case_inputs) and its inflow (insertion.Inflow: every particle's
release time, place and velocity, host arrays). So the keys of DESIGN move per case:

- chute.angle_deg: CaseInputs' angle and gravity;
- [material] and [wall] friction, rolling_friction, restitution: CaseInputs' materials (a
  collection box keeps the config's [wall] E, nu and rolling friction, and a [[mesh_material]]
  its own values: both are the Model's);
- mesh_motion.rpm (TURNING): CaseInputs' mesh rates (mesh.Rates), every turning mesh at that
  speed; the Model's is the fastest of the cases (`fastest`: its bounds and blow-up speed hold
  every case's);
- insertion.velocity.z (the downstream component of insertion.velocity) and insertion.mass_rate:
  the case's inflow, drawn for its values (the same seed: the same random stream, but another
  draw, since the packets' sizes and the column's depth change). The Model makes room for the
  deepest waiting column of the cases it runs (model.build's column_depth).

NOT_TRACED names the float keys that are not, and why. Every other key is refused too.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

from jaxchute.config import SCHEMA, ConfigError, replace

DESIGN = {
    "chute.angle_deg": "deg",
    "wall.friction": "",
    "wall.rolling_friction": "",
    "wall.restitution": "",
    "material.friction": "",
    "material.rolling_friction": "",
    "material.restitution": "",
    "insertion.velocity.z": "m/s",
    "insertion.mass_rate": "kg/s",
    "mesh_motion.rpm": "rpm",
}
"""The keys `optimise --params` and `sweep --over` move, with their units."""

TURNING = "mesh_motion.rpm"
"""The turning speed (rpm, > 0) of every mesh of [[mesh_motion]] that turns, each in its own
sense: a drum's shell and end caps together."""

INFLOW_KEYS = ("insertion.velocity.z", "insertion.mass_rate")
"""The keys that change a case's inflow, not its CaseInputs."""

_GEOMETRY = "static geometry of the Model (its walls, the lists' box, parking, the rim): one compile per value"
NOT_TRACED = {
    "chute.radius": "the half-pipe's radius is " + _GEOMETRY,
    "chute.length": "the exit plane is " + _GEOMETRY,
    "chute.insertion_z": "the insertion face is " + _GEOMETRY,
    "material.youngs_modulus": "the time step's stability check (run.dt against the Rayleigh time) depends on it",
    "wall.youngs_modulus": "the time step's stability check (run.dt against the Rayleigh time) depends on it",
    "material.poisson_ratio": "the time step's stability check (run.dt against the Rayleigh time) depends on it",
    "wall.poisson_ratio": "the time step's stability check (run.dt against the Rayleigh time) depends on it",
    "material.density": "the particles' masses are the Model's (model.make_particles)",
    "run.dt": "the time step is the Model's and sets the steps of every chunk",
    "run.t_end": "the run's length is the Model's (its step count)",
}
"""Float config keys that a run does not take per case, and why."""


def _allowed() -> str:
    return ", ".join(DESIGN)


def check_keys(keys, flag: str = "--params") -> list:
    """The `keys` of --params (or sweep's --over, `flag`), checked: each one of DESIGN, once;
    ConfigError naming the key."""
    keys = list(keys)
    if not keys:
        raise ConfigError(f"{flag} is empty; allowed: one or more of {_allowed()}")
    for k in keys:
        if k in DESIGN:
            continue
        if k in NOT_TRACED:
            raise ConfigError(f"{flag} {k}: not taken per case ({NOT_TRACED[k]}); allowed: {_allowed()}")
        section, _, name = k.partition(".")
        if section in ("mesh_motion", "mesh_material"):
            raise ConfigError(
                f"{flag} {k}: a [[{section}]] key that a run cannot move per case (only {TURNING}: every turning "
                f"mesh's speed); allowed: {_allowed()}"
            )
        if name in SCHEMA.get(section, {}):
            raise ConfigError(f"{flag} {k}: a config key that a run cannot move per case; allowed: {_allowed()}")
        raise ConfigError(f"{flag} {k}: no such config key; allowed: {_allowed()}")
    if len(set(keys)) != len(keys):
        raise ConfigError(f"{flag} {','.join(keys)} names a key twice; allowed: each key once")
    return keys


def check_estimator(config) -> None:
    """--params needs the smoothed estimator: forward mode carries d/d angle only (its tangent is
    the angle's; the materials' would be one more tangent each, the inflow's none: a release
    moves in whole steps). ConfigError otherwise."""
    estimator = config.optimise.estimator
    if estimator != "smoothed":
        raise ConfigError(
            f'optimise.estimator = "{estimator}" is angle-only (its tangent is d/d angle); allowed: "smoothed" '
            "with --params, or the angle-only form --init DEG --bounds LO,HI"
        )


def values_of(config, keys) -> list:
    """The config's values of `keys` (floats)."""
    out = []
    for k in keys:
        if k == "insertion.velocity.z":
            out.append(float(config.insertion.velocity[2]))
        elif k == TURNING:
            out.append(abs(_turning(config)[0].rpm))
        else:
            section, name = k.split(".")
            out.append(float(getattr(getattr(config, section), name)))
    return out


def config_at(config, values: dict):
    """`config` with the design keys set to `values` ({key: value}), validated (ConfigError)."""
    sections = {}
    for k, v in values.items():
        if k == "insertion.velocity.z":
            vx, vy, _ = config.insertion.velocity
            sections.setdefault("insertion", {})["velocity"] = [vx, vy, float(v)]
        elif k == TURNING:
            if not float(v) > 0:
                raise ConfigError(f"{TURNING} = {v!r}: allowed: a turning speed > 0 rpm (each mesh keeps its sense)")
            _turning(config)
            sections["mesh_motion"] = [
                dataclasses.replace(m, rpm=math.copysign(float(v), m.rpm)) if m.rpm != 0 else m
                for m in config.mesh_motion
            ]
        else:
            section, name = k.split(".")
            sections.setdefault(section, {})[name] = float(v)
    return replace(config, **sections)


def _turning(config) -> list:
    """The [[mesh_motion]] tables that turn (rpm != 0); ConfigError when none does."""
    turning = [m for m in config.mesh_motion if m.rpm != 0]
    if not turning:
        raise ConfigError(f"{TURNING}: no [[mesh_motion]] turns (rpm != 0); allowed: a config with a turning mesh")
    return turning


def fastest(config, variants):
    """`config` with each [[mesh_motion]] at the speed of its fastest among `config` and the
    `variants` (configs of the same meshes): the Model whose bounds and blow-up speed hold every
    case's (a turning mesh sweeps the same box at any nonzero rpm; the blow-up speed grows with
    it)."""
    if not config.mesh_motion:
        return config
    tables = list(config.mesh_motion)
    for v in variants:
        for i, (m, other) in enumerate(zip(tables, v.mesh_motion)):
            if abs(other.rpm) > abs(m.rpm):
                tables[i] = dataclasses.replace(m, rpm=other.rpm)
    return replace(config, mesh_motion=tables) if tables != list(config.mesh_motion) else config


def check_design(config, keys, bounds, inits=None) -> tuple[dict, dict]:
    """({key: (lo, hi)}, {key: start}) of `optimise --params`: known keys (`check_keys`), a
    finite LO < HI for every key and none for another, every corner of the bounds' box a valid
    config (so every point inside is: the config's checks are monotone in each key), a rolling
    resistance only with a rolling model, and the starts (`inits`, default the config's values,
    or the middle of the bounds where the config's lies outside them) inside the bounds.
    Raises ConfigError naming the key and value."""
    keys = check_keys(keys)
    bounds, inits = dict(bounds or {}), dict(inits or {})
    for flag, given in (("--bounds", bounds), ("--init", inits)):
        extra = [k for k in given if k not in keys]
        if extra:
            raise ConfigError(f"{flag} {extra[0]}: not among --params {','.join(keys)}; allowed: the keys of --params")
    out = {}
    for k in keys:
        if k not in bounds:
            raise ConfigError(f"--params {k} has no --bounds; allowed: --bounds {k}=LO,HI (finite, LO < HI)")
        lo, hi = (float(b) for b in bounds[k])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ConfigError(f"--bounds {k}={lo!r},{hi!r}: allowed: finite LO < HI")
        if k.endswith("rolling_friction") and config.material.rolling_model == "none":
            raise ConfigError(
                f"--params {k}: a rolling resistance acts only with a rolling model, but material.rolling_model = "
                '"none"; allowed: --set material.rolling_model="epsd2" (or "cdt")'
            )
        if k == "insertion.mass_rate" and config.insertion.replay:
            raise ConfigError(
                f"--params {k}: insertion.replay = {config.insertion.replay!r} replays its own release times, "
                "which no mass rate changes; allowed: a drawn inflow (insertion.replay unset)"
            )
        out[k] = (lo, hi)
    for corner in itertools.product(*(out[k] for k in keys)):
        try:
            config_at(config, dict(zip(keys, corner)))
        except ConfigError as e:
            at = ", ".join(f"{k}={v:g}" for k, v in zip(keys, corner))
            raise ConfigError(f"--bounds: the corner {at} is not a valid case ({e})") from None
    starts = {}
    for k, here in zip(keys, values_of(config, keys)):
        lo, hi = out[k]
        if k in inits:
            x = float(inits[k])
            if not (lo <= x <= hi):
                raise ConfigError(f"--init {k}={x!r} lies outside --bounds {k}={lo!r},{hi!r}; allowed: between them")
            starts[k] = x
        else:
            starts[k] = here if lo <= here <= hi else 0.5 * (lo + hi)
    return out, starts


def deepest_column(config, keys, bounds, seeds) -> float | None:
    """The deepest waiting column (m) of the inflows within `bounds`: the seeds' inflows at the
    corner of the fastest insertion.velocity.z and the least insertion.mass_rate among the keys
    (a column's depth is v_z times the stream's duration, mass / rate), 1 % deeper for the
    packets' chance; None when no key changes the inflow. A Model of that room serves every
    iteration of an optimisation (sweep.run_variants)."""
    from jaxchute.insertion import make_inflow  # numpy only

    corner = {k: bounds[k][1] if k == "insertion.velocity.z" else bounds[k][0] for k in keys if k in INFLOW_KEYS}
    if not corner:
        return None
    cfg = config_at(config, corner)
    v_z = cfg.insertion.velocity[2]
    return 1.01 * max(float(make_inflow(cfg, seed=s).release_time.max()) * v_z for s in seeds)
