"""One case of jaxchute: frozen dataclasses, TOML loading, overrides and validation.

A config is a TOML file with the sections of ``docs/interface.md``::

    cfg = load_config("configs/small.toml", overrides=["run.precision=float64"])
    cfg.run.dt, cfg.species[-1].diameter, rayleigh_time(cfg)
    text = config_to_toml(cfg)            # fully resolved, enough to rerun the case

Every key has a default (the seed study's case, ``jaxchute/data/paper.toml``), so an empty
file, ``config_from_dict({})`` and ``Config()`` are all the paper case.  Loading is driven by
one table, :data:`SCHEMA` (section -> key -> kind, check, unit); the few checks that involve
several keys are the functions in :data:`_CROSS_CHECKS`.  Bad input raises
:class:`ConfigError` with one line that names the dotted key, the value and what is allowed.
Nothing is ever clamped silently.

Only the standard library (and numpy, through the observables' declarations) is used here,
so that the command line can report a bad config before it imports jax.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from jaxchute import observables as _observables  # numpy only: the observables' declarations
from jaxchute import sizes  # numpy only: the species' size distributions

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "ConfigError",
    "distinct",
    "refuse_periodic",
    "refuse_fill",
    "Material",
    "Wall",
    "Species",
    "MeshMaterial",
    "Chute",
    "WALL_KINDS",
    "Insertion",
    "Run",
    "Analysis",
    "Optimise",
    "Collection",
    "Config",
    "SCHEMA",
    "DT_FRACTION",
    "MASS_FRACTION_TOLERANCE",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "config_to_toml",
    "apply_overrides",
    "parse_override",
    "replace",
    "validate",
    "rayleigh_time",
    "rayleigh_time_of",
    "key",
    "large_species_index",
    "is_large",
    "species_table",
    "MAX_STEPS",
]

DT_FRACTION = 0.2
"""The largest allowed ``run.dt`` as a fraction of the Rayleigh time of the smallest species."""

MASS_FRACTION_TOLERANCE = 1e-6
"""How far the species' mass fractions may sum away from 1."""

MAX_STEPS = 2**31
"""Steps of a run must stay below this: the engine's step counter is an int32."""


class ConfigError(ValueError):
    """A bad config: the message (one line) names the key, the value and what is allowed."""


# --------------------------------------------------------------------------------------------
# Value kinds (the type of a key) and checks (its allowed range).
# --------------------------------------------------------------------------------------------


def _is_number(v: Any) -> bool:
    """int or float, never bool (numpy numbers count too)."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and type(v).__name__ != "bool_"


def _is_integer(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool) and type(v).__name__ != "bool_"


@dataclass(frozen=True)
class Kind:
    """How a raw TOML value becomes a typed one; ``convert`` returns None for a wrong type."""

    description: str
    convert: Callable[[Any], Any]


def _to_float(v):
    return float(v) if _is_number(v) else None


def _to_int(v):
    return int(v) if _is_integer(v) else None


def _to_str(v):
    return v if isinstance(v, str) else None


def _to_floats(n):
    def convert(v):
        if isinstance(v, (list, tuple)) and len(v) == n and all(_is_number(x) for x in v):
            return tuple(float(x) for x in v)
        return None

    return convert


def _to_bool(v):
    return v if isinstance(v, bool) else None


REAL = Kind("a number (int or float)", _to_float)
BOOL = Kind("a boolean (true or false)", _to_bool)
INT = Kind("an integer", _to_int)
STR = Kind("a string", _to_str)
VEC3 = Kind("a list of 3 numbers [x, y, z]", _to_floats(3))
PAIR = Kind("a list of 2 numbers [lo, hi]", _to_floats(2))


def _to_optional_vec3(v):
    if isinstance(v, (list, tuple)) and len(v) == 0:
        return ()
    return _to_floats(3)(v)


OPTIONAL_VEC3 = Kind("[] or a list of 3 numbers [x, y, z]", _to_optional_vec3)


def _to_strs(v):
    if isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v):
        return tuple(v)
    return None


STRS = Kind("a list of strings", _to_strs)


def _num(x) -> str:
    return repr(x) if isinstance(x, float) else str(x)


@dataclass(frozen=True)
class Range:
    """lo < x (or <=) and x < hi (or <=); None: unbounded."""

    lo: float | None = None
    hi: float | None = None
    lo_inclusive: bool = False
    hi_inclusive: bool = False

    def ok(self, v) -> bool:  # written so that NaN fails
        lo_ok = self.lo is None or (v >= self.lo if self.lo_inclusive else v > self.lo)
        hi_ok = self.hi is None or (v <= self.hi if self.hi_inclusive else v < self.hi)
        return bool(lo_ok and hi_ok)

    def allowed(self, name: str) -> str:
        lo_op = "<=" if self.lo_inclusive else "<"
        hi_op = "<=" if self.hi_inclusive else "<"
        if self.hi is None:
            return f"{name} {'>=' if self.lo_inclusive else '>'} {_num(self.lo)}"
        if self.lo is None:
            return f"{name} {hi_op} {_num(self.hi)}"
        return f"{_num(self.lo)} {lo_op} {name} {hi_op} {_num(self.hi)}"


@dataclass(frozen=True)
class OneOf:
    values: tuple

    def ok(self, v) -> bool:
        return v in self.values

    def allowed(self, name: str) -> str:
        return f"{name} one of " + ", ".join(_toml_value(x) for x in self.values)


@dataclass(frozen=True)
class NonEmpty:
    def ok(self, v) -> bool:
        return bool(v.strip())

    def allowed(self, name: str) -> str:
        return f"{name} a non-empty string"


@dataclass(frozen=True)
class Increasing:
    def ok(self, v) -> bool:
        return v[0] < v[1]

    def allowed(self, name: str) -> str:
        return f"{name} = [lo, hi] with lo < hi"


POSITIVE = Range(lo=0)
NON_NEGATIVE = Range(lo=0, lo_inclusive=True)


@dataclass(frozen=True)
class Spec:
    """One key: its kind, the check of its value (None: any) and its unit (for comments)."""

    kind: Kind
    check: Any = None
    unit: str = ""


def key(default: Any = dataclasses.MISSING, kind: Kind = REAL, check: Any = None, unit: str = ""):
    """A config key: a dataclass field whose metadata carries its kind, check and unit (the one
    declaration of the key; :data:`SCHEMA` is read from these)."""
    return field(default=default, metadata={"spec": Spec(kind, check, unit)})


# --------------------------------------------------------------------------------------------
# The dataclasses.  Their defaults are the seed study's case (docs/interface.md); each field is
# one key with its kind, check and unit.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Contact:
    """The keys of a contact law shared by [material] and [wall]."""

    youngs_modulus: float = key(5e6, REAL, POSITIVE, "Pa")
    poisson_ratio: float = key(0.45, REAL, Range(0, 0.5, lo_inclusive=True))
    restitution: float = key(0.9, REAL, Range(0, 1, hi_inclusive=True))
    friction: float = key(0.3, REAL, NON_NEGATIVE)
    rolling_friction: float = key(0.0, REAL, NON_NEGATIVE)  # mu_r of material.rolling_model


ROLLING_MODELS = ("none", "epsd2", "cdt")
"""`material.rolling_model`: no rolling resistance, or LIGGGHTS 3.8's `rolling_friction` model of
that name (jaxchute/contact.py)."""


@dataclass(frozen=True)
class Material(_Contact):
    """Particle-particle material (paper Table I)."""

    density: float = key(2500.0, REAL, POSITIVE, "kg/m^3")
    rolling_model: str = key("none", STR, OneOf(ROLLING_MODELS))  # for particle-particle and particle-wall contacts


@dataclass(frozen=True)
class Wall(_Contact):
    """Particle-wall properties; in a file, every key left out takes [material]'s value."""


@dataclass(frozen=True)
class MeshMaterial(_Contact):
    """The particle-wall properties of one mesh of chute.mesh (`[[mesh_material]]`): `file` names
    it as chute.mesh does (resolved alike); every key left out takes [wall]'s value."""

    file: str = key("", STR, NonEmpty())


@dataclass(frozen=True)
class NonZero:
    """A vector of non-zero length (or none: [])."""

    def ok(self, v) -> bool:
        return len(v) == 0 or math.fsum(x * x for x in v) > 0.0

    def allowed(self, name: str) -> str:
        return f"{name} [] or a vector of non-zero length"


@dataclass(frozen=True)
class MeshMotion:
    """How one mesh of chute.mesh moves (`[[mesh_motion]]`, LIGGGHTS's `fix move/mesh`): from
    `start` it turns at `rpm` about the axis through `point` along `axis` (right-handed) and
    moves at `velocity`; from `remove_at` (0: never) it is gone, as a plug a deck `unfix`es."""

    file: str = key("", STR, NonEmpty())
    rpm: float = key(0.0, REAL, None, "1/min")  # revolutions per minute about `axis` (negative: the other way)
    axis: tuple[float, float, float] = key((0.0, 0.0, 1.0), VEC3, NonZero())  # the rotation axis's direction
    point: tuple[float, float, float] = key((0.0, 0.0, 0.0), VEC3, None, "m")  # a point on the axis at `start`
    velocity: tuple[float, float, float] = key((0.0, 0.0, 0.0), VEC3, None, "m/s")  # translation
    start: float = key(0.0, REAL, NON_NEGATIVE, "s")  # the mesh is still before this time
    remove_at: float = key(0.0, REAL, NON_NEGATIVE, "s")  # the mesh is removed from this time on (0: never)


@dataclass(frozen=True)
class Gravity:
    """Gravity as a vector in the domain's frame (a drum's, a hopper's); [] (the default): the
    chute's, g (0, -cos theta, sin theta) of chute.angle_deg."""

    vector: tuple[float, float, float] | tuple[()] = key((), OPTIONAL_VEC3, NonZero(), "m/s^2")


@dataclass(frozen=True)
class Outlet:
    """The plane through which particles leave and are recorded (times, species, positions,
    velocities): crossing it along `normal` from the side it points away from. [] (the
    default): the chute's exit, the plane z = chute.length crossed downstream."""

    point: tuple[float, float, float] | tuple[()] = key((), OPTIONAL_VEC3, None, "m")
    normal: tuple[float, float, float] | tuple[()] = key((), OPTIONAL_VEC3, NonZero())


@dataclass(frozen=True)
class Species:
    """One particle species: its name, its share of the mass and its diameters: one `diameter`
    (distribution "constant", the default) or a distribution by mass (jaxchute/sizes.py):
    "normal" and "lognormal" of mean `diameter` and standard deviation `sigma` by mass,
    "uniform" over `bounds`; `bounds` truncates each (resolved: the normal's and log-normal's
    default is 3 sigma, a uniform's `diameter` is the middle of its bounds)."""

    name: str = key(kind=STR, check=NonEmpty())
    diameter: float = key(kind=REAL, check=POSITIVE, unit="m")
    mass_fraction: float = key(kind=REAL, check=Range(0, 1, hi_inclusive=True))
    distribution: str = key("constant", STR, OneOf(sizes.DISTRIBUTIONS))
    sigma: float = key(0.0, REAL, POSITIVE, "m")  # normal, lognormal: standard deviation by mass
    bounds: tuple[float, float] | tuple[()] = key((), PAIR, Increasing(), "m")  # [lo, hi] (() where constant)


WALL_KINDS = ("half-pipe", "mesh")
"""The values of chute.walls: the analytic half-pipe (walls.py) or the facets of chute.mesh (mesh.py)."""


@dataclass(frozen=True)
class Chute:
    length: float = key(1.3, REAL, POSITIVE, "m")  # exit at z = length
    radius: float = key(0.025, REAL, POSITIVE, "m")  # half-pipe radius
    angle_deg: float = key(30.0, REAL, Range(0, 90, lo_inclusive=True, hi_inclusive=True), "deg")
    insertion_z: float = key(0.3, REAL, POSITIVE, "m")  # the insertion face z = insertion_z (< length)
    # the walls: "half-pipe" (the analytic half-pipe of `radius` and its closed top) or "mesh"
    walls: str = key("half-pipe", STR, OneOf(WALL_KINDS))
    mesh: tuple[str, ...] = key((), STRS)  # with walls = "mesh": STL files (m, chute frame), relative to the config


INFLOW_MODES = ("stream", "column")
"""The values of insertion.mode (jaxchute/insertion.py: LIGGGHTS's insert/stream, or one column)."""


@dataclass(frozen=True)
class Insertion:
    n_particles: int = key(2000, INT, Range(lo=1, lo_inclusive=True))
    mass_rate: float = key(0.1, REAL, POSITIVE, "kg/s")
    velocity: tuple[float, float, float] = key((0.0, 0.0, 0.1), VEC3, None, "m/s")
    face_x: tuple[float, float] = key((-0.021, 0.021), PAIR, Increasing(), "m")
    face_y: tuple[float, float] = key((-0.010, 0.030), PAIR, Increasing(), "m")
    seed: int = key(0, INT, Range(0, 2**32 - 1, lo_inclusive=True, hi_inclusive=True))
    replay: str = key("", STR)  # a CSV of release times, positions, diameters ("" = none)
    # the inflow: "stream" (insert/stream's packets) or "column" (one random column behind the face)
    mode: str = key("stream", STR, OneOf(INFLOW_MODES))
    # depth behind the face of each stream packet (stream mode and export-liggghts's insert/stream)
    extrude_length: float = key(0.01, REAL, POSITIVE, "m")


@dataclass(frozen=True)
class Run:
    dt: float = key(1e-5, REAL, POSITIVE, "s")
    t_end: float = key(4.0, REAL, POSITIVE, "s")  # upper bound; a run ends once all have left
    record_every: int = key(1000, INT, Range(lo=1, lo_inclusive=True), "steps")  # series samples (< 2^31)
    snapshot_every: int = key(0, INT, NON_NEGATIVE, "steps")  # particle snapshots (0: none; < 2^31)
    precision: str = key("float32", STR, OneOf(("float32", "float64")))
    # wall time between checkpoints (0: none on a timer; an interrupt always writes one)
    checkpoint_every: float = key(0.0, REAL, NON_NEGATIVE, "s")


@dataclass(frozen=True)
class Analysis:
    bin_width: float = key(0.05, REAL, POSITIVE, "s")  # exit-time bins for phi and S
    smoothing: float = key(0.01, REAL, POSITIVE, "s")  # soft bins of the differentiable S
    large_species: str = key("", STR)  # the species counted "large" in phi, S, S_w ("": the last listed)
    large_diameter: float = key(0.0, REAL, NON_NEGATIVE, "m")  # or: particles at least this big are large (0: unset)


OBJECTIVES = _observables.OBJECTIVES
"""The scalars of a run's exits `jaxchute optimise` can minimise: the observables declared with a
smooth twin (jaxchute.observables.OBSERVABLES; jaxchute.objective computes them)."""

BED_OBJECTIVES = ("radial_segregation",)
"""The scalars of a drum's bed at the end of a run (engine.collect, vessels.py) whose size
|index| `optimise` with the smoothed estimator can minimise (no smooth twin: the estimator smooths)."""


TANGENT_DAMPING_MODES = ("uniform", "fluctuation", "species_fluctuation")  # chunk.TangentDamping


@dataclass(frozen=True)
class Optimise:
    """`jaxchute optimise`: what it minimises and how it estimates the angle derivative (or,
    with --params, the gradient in several keys)."""

    objective: str = key("segregation_intensity_weighted", STR, OneOf(OBJECTIVES + BED_OBJECTIVES))
    estimator: str = key("smoothed", STR, OneOf(("smoothed", "pathwise")))  # jaxchute/estimators.py
    learning_rate: float = key(2.0, REAL, POSITIVE, "deg")  # Adam's step size on the angle
    perturbation_deg: float = key(5.0, REAL, POSITIVE, "deg")  # std of the smoothed estimator's perturbations
    n_perturbations: int = key(2, INT, Range(lo=1, lo_inclusive=True))  # antithetic pairs per seed and iteration
    # decay rate of the pathwise estimator's tangents (0: exact); above the ~200-260/s growth
    # rate measured on the study's case
    tangent_damping: float = key(300.0, REAL, NON_NEGATIVE, "1/s")
    # what is damped: "uniform" the whole tangent; "fluctuation" each particle's deviation from
    # the mean over the flowing particles of its bin along z (the mean kept); "species_fluctuation"
    # from the mean of its bin and species (jaxchute/chunk.py, TangentDamping)
    tangent_damping_mode: str = key("uniform", STR, OneOf(TANGENT_DAMPING_MODES))
    tangent_damping_bin: float = key(0.0, REAL, NON_NEGATIVE, "m")  # the bins' length along z (0: the whole chute)
    max_exit_speed: float = key(0.0, REAL, NON_NEGATIVE, "m/s")  # cap on the mean exit speed (0: none)
    penalty: float = key(10.0, REAL, NON_NEGATIVE, "(m/s)^-2")  # weight of (speed - cap)^2 above the cap
    min_throughput: float = key(0.0, REAL, NON_NEGATIVE, "kg/s")  # floor on the exits' mass rate (0: none)
    throughput_penalty: float = key(1000.0, REAL, NON_NEGATIVE, "(kg/s)^-2")  # weight of (floor - Q)^2 below it
    # `optimise --params`: the perturbations' std and Adam's step, as fractions of each key's bound width
    perturbation_fraction: float = key(0.1, REAL, POSITIVE)
    learning_rate_fraction: float = key(0.05, REAL, POSITIVE)


@dataclass(frozen=True)
class Collection:
    """The study's experiment (docs/physics.md, "The experiment"): beads fly past the chute's end
    into an open box standing level in the lab, whose floor is cut into partitions by dividers;
    a run ends when every bead is at rest (or lost). Disabled (the default): beads leave the
    chute at z = L and are parked there."""

    enabled: bool = key(False, BOOL)
    drop: float = key(0.10, REAL, POSITIVE, "m")  # the box floor below the exit's lowest point (lab vertical)
    start: float = key(-0.02, REAL, None, "m")  # the box's upstream wall, downstream of the exit (lab horizontal)
    length: float = key(0.30, REAL, POSITIVE, "m")  # the box floor along the flow (lab horizontal)
    width: float = key(0.10, REAL, POSITIVE, "m")  # the box floor across the flow (x), centred on the chute axis
    wall_height: float = key(0.10, REAL, POSITIVE, "m")  # the box's side walls above its floor
    n_partitions: int = key(10, INT, Range(lo=1, lo_inclusive=True))  # equal partitions of the floor
    direction: str = key("along", STR, OneOf(("along", "across")))  # partitions follow one another along or across
    divider_height: float = key(0.02, REAL, NON_NEGATIVE, "m")  # dividers between partitions (0: lines on the floor)
    rest_speed: float = key(0.1, REAL, POSITIVE, "m/s")  # every bead slower than this, past the exit: the run ends
    restitution: float = key(0.9, REAL, Range(0, 1, hi_inclusive=True))  # bead-box (E, nu: [wall]'s)
    friction: float = key(0.3, REAL, NON_NEGATIVE)  # bead-box


MAX_BASE_COVERAGE = 0.54
"""Random sequential addition of discs on a plane jams at a coverage of 0.547."""


@dataclass(frozen=True)
class Periodic:
    """A steady chute flow (docs/physics.md, "The periodic chute"): a bed of `n_particles` of the
    mixture on a rough base of frozen spheres, inclined by chute.angle_deg, periodic along the
    flow (z, period `length`) and across it (x, period `width`); no inflow, no exit. Disabled
    (the default): the study's half-pipe chute."""

    enabled: bool = key(False, BOOL)
    length: float = key(0.04, REAL, POSITIVE, "m")  # the period along the flow (z)
    width: float = key(0.02, REAL, POSITIVE, "m")  # the period across the flow (x)
    n_particles: int = key(2000, INT, Range(lo=1, lo_inclusive=True))  # flowing particles of the mixture
    base_diameter: float = key(0.002, REAL, POSITIVE, "m")  # the frozen spheres of the rough base
    # the base spheres' share of the floor's area (random sequential addition; at most MAX_BASE_COVERAGE)
    base_coverage: float = key(0.5, REAL, Range(0, MAX_BASE_COVERAGE, hi_inclusive=True))
    profile_bin: float = key(0.001, REAL, POSITIVE, "m")  # depth bins of the profiles


FILL_REGIONS = ("box", "cylinder")
"""The values of fill.region (jaxchute/filling.py)."""
AXES = ("x", "y", "z")
RSA_JAMMING = 0.38
"""Random sequential addition of equal spheres jams at a solid fraction of 0.384 (3-D)."""


@dataclass(frozen=True)
class Fill:
    """A region filled with the mixture before the run, as LIGGGHTS's `fix insert/pack`
    (jaxchute/filling.py): spheres placed at random without overlap, then settled under gravity
    until their mean kinetic energy falls below `settle_ke` (or for `settle_max_time`); the run
    proper starts from the settled state. Disabled (the default): [insertion]'s inflow."""

    enabled: bool = key(False, BOOL)
    # "box" (lower, upper) or "cylinder" (centre, axis, radius, length)
    region: str = key("box", STR, OneOf(FILL_REGIONS))
    lower: tuple[float, float, float] = key((-0.01, 0.0, 0.0), VEC3, None, "m")  # box: its lowest corner (domain frame)
    upper: tuple[float, float, float] = key((0.01, 0.02, 0.02), VEC3, None, "m")  # box: its highest corner
    centre: tuple[float, float, float] = key((0.0, 0.01, 0.01), VEC3, None, "m")  # cylinder: the midpoint of its axis
    axis: str = key("z", STR, OneOf(AXES))  # cylinder: the axis it lies along
    radius: float = key(0.01, REAL, POSITIVE, "m")  # cylinder
    length: float = key(0.02, REAL, POSITIVE, "m")  # cylinder, along its axis
    # the packing's target, one of the two: its solid volume over the region's (below RSA_JAMMING), or a count
    solid_fraction: float = key(0.0, REAL, Range(0, RSA_JAMMING, lo_inclusive=True))
    n_particles: int = key(0, INT, NON_NEGATIVE)
    # settled: the mean translational kinetic energy per particle below this
    # (1e-10 J: an rms speed of 3 mm/s for the paper mixture's mean bead of 2.1e-5 kg)
    settle_ke: float = key(1e-10, REAL, POSITIVE, "J")
    settle_max_time: float = key(1.0, REAL, POSITIVE, "s")  # the settle's longest time (then the run goes on unsettled)
    # HDF5 file of the settled state: read when it holds this case's, else written ("": neither)
    state: str = key("", STR)


DEFAULT_SPECIES = (
    Species(name="small", diameter=0.002, mass_fraction=0.3),
    Species(name="large", diameter=0.003, mass_fraction=0.7),
)


@dataclass(frozen=True)
class Config:
    """One fully resolved case.  Hashable, so it can be a static argument of ``jax.jit``."""

    material: Material = field(default_factory=Material)
    wall: Wall = field(default_factory=Wall)
    species: tuple[Species, ...] = DEFAULT_SPECIES
    chute: Chute = field(default_factory=Chute)
    insertion: Insertion = field(default_factory=Insertion)
    run: Run = field(default_factory=Run)
    analysis: Analysis = field(default_factory=Analysis)
    optimise: Optimise = field(default_factory=Optimise)
    collection: Collection = field(default_factory=Collection)
    periodic: Periodic = field(default_factory=Periodic)
    gravity: Gravity = field(default_factory=Gravity)
    outlet: Outlet = field(default_factory=Outlet)
    fill: Fill = field(default_factory=Fill)
    mesh_material: tuple[MeshMaterial, ...] = ()
    mesh_motion: tuple[MeshMotion, ...] = ()


_CLASSES = {
    "material": Material,
    "wall": Wall,
    "species": Species,
    "chute": Chute,
    "insertion": Insertion,
    "run": Run,
    "analysis": Analysis,
    "optimise": Optimise,
    "collection": Collection,
    "periodic": Periodic,
    "gravity": Gravity,
    "outlet": Outlet,
    "fill": Fill,
    "mesh_material": MeshMaterial,
    "mesh_motion": MeshMotion,
}
PER_MESH = ("mesh_material", "mesh_motion")
"""The arrays of tables with one table per mesh of chute.mesh, named by its `file`."""

SCHEMA: dict[str, dict[str, Spec]] = {
    section: {f.name: f.metadata["spec"] for f in dataclasses.fields(cls)} for section, cls in _CLASSES.items()
}
"""section -> key -> Spec (kind, check, unit), read from the dataclasses' fields."""
SECTIONS = tuple(SCHEMA)


# --------------------------------------------------------------------------------------------
# Formatting values for messages and for TOML output.
# --------------------------------------------------------------------------------------------

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def _toml_string(s: str) -> str:
    out = []
    for ch in s:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else _toml_string(k)


def _toml_value(v: Any) -> str:
    """A value in TOML syntax (also how values are shown in error messages)."""
    if isinstance(v, bool) or type(v).__name__ == "bool_":
        return "true" if v else "false"
    if _is_integer(v):
        return str(int(v))
    if _is_number(v):
        return repr(float(v))  # repr round-trips; 'inf', '-inf', 'nan' are TOML too
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return _toml_value(dataclasses.asdict(v))
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def _show(v: Any) -> str:
    try:
        return _toml_value(v)
    except TypeError:
        return repr(v)


def _type_name(v: Any) -> str:
    if isinstance(v, Mapping):
        return "table"
    if isinstance(v, (list, tuple)):
        return "array"
    return {"bool": "boolean", "str": "string", "int": "integer"}.get(type(v).__name__, type(v).__name__)


# --------------------------------------------------------------------------------------------
# Loading.
# --------------------------------------------------------------------------------------------


def _convert(key: str, raw: Any, spec: Spec) -> Any:
    value = spec.kind.convert(raw)
    name = key.rsplit(".", 1)[-1]
    if value is None:
        raise ConfigError(
            f"{key} = {_show(raw)} has the wrong type ({_type_name(raw)}); allowed: {spec.kind.description}"
        )
    floats = (value,) if isinstance(value, float) else value if isinstance(value, tuple) else ()
    floats = tuple(x for x in floats if isinstance(x, float))  # not a list of strings
    if not all(math.isfinite(x) for x in floats):
        allowed = spec.check.allowed(name) if spec.check else spec.kind.description
        raise ConfigError(f"{key} = {_show(raw)} is not finite; allowed: finite values, {allowed}")
    if spec.check is not None and not spec.check.ok(value):
        raise ConfigError(f"{key} = {_show(raw)} is out of range; allowed: {spec.check.allowed(name)}")
    return value


def _table(section: str, raw: Any, where: str) -> Mapping:
    if not isinstance(raw, Mapping):
        raise ConfigError(
            f"{where} = {_show(raw)} has the wrong type ({_type_name(raw)}); "
            f"allowed: a table [{section}] of keys " + ", ".join(SCHEMA[section])
        )
    return raw


def _reject_unknown(section: str, raw: Mapping, where: str, header: str) -> None:
    for key in raw:
        if key not in SCHEMA[section]:
            raise ConfigError(
                f"unknown key {where}.{key} = {_show(raw[key])}; allowed keys in "
                f"{header}: " + ", ".join(SCHEMA[section])
            )


def _load_section(section: str, raw: Any, defaults: Mapping[str, Any]) -> dict[str, Any]:
    """Typed, checked values of one [section]; keys left out take ``defaults``."""
    raw = _table(section, raw, section)
    _reject_unknown(section, raw, section, f"[{section}]")
    return {
        key: _convert(f"{section}.{key}", raw.get(key, defaults[key]), spec) for key, spec in SCHEMA[section].items()
    }


def _defaults(cls) -> dict[str, Any]:
    return {f.name: f.default for f in dataclasses.fields(cls)}


_SPECIES_REQUIRED = {
    "constant": ("name", "diameter", "mass_fraction"),
    "normal": ("name", "diameter", "mass_fraction", "sigma"),
    "lognormal": ("name", "diameter", "mass_fraction", "sigma"),
    "uniform": ("name", "mass_fraction", "bounds"),
}
"""The keys each [[species]] needs, by distribution (the others of SCHEMA["species"] may be left out)."""
_SPECIES_REFUSED = {"constant": ("sigma", "bounds"), "uniform": ("sigma",)}
"""Keys that have no meaning for a distribution (refused rather than ignored)."""
MIDPOINT_TOLERANCE = 1e-9
"""How far a uniform species' `diameter` may lie from the middle of its bounds (relative)."""


def _load_one_species(where: str, entry: Mapping) -> Species:
    """The Species of one [[species]] table, its size distribution checked and resolved."""
    keys = ", ".join(SCHEMA["species"])
    _reject_unknown("species", entry, where, "[[species]]")
    spec = SCHEMA["species"]
    distribution = _convert(f"{where}.distribution", entry.get("distribution", "constant"), spec["distribution"])
    for k in _SPECIES_REQUIRED[distribution]:
        if k not in entry:
            raise ConfigError(
                f"{where}.{k} is missing; allowed: a [[species]] of distribution {_show(distribution)} needs "
                + ", ".join(_SPECIES_REQUIRED[distribution])
                + f" (keys: {keys})"
            )
    for k in _SPECIES_REFUSED.get(distribution, ()):
        if k in entry:
            raise ConfigError(
                f"{where}.{k} = {_show(entry[k])} has no meaning for distribution {_show(distribution)}; "
                f"allowed: leave it out, or a distribution that has it ("
                + ", ".join(d for d in sizes.DISTRIBUTIONS if k not in _SPECIES_REFUSED.get(d, ()))
                + ")"
            )
    v = {k: _convert(f"{where}.{k}", entry[k], spec[k]) for k in spec if k in entry}
    v["distribution"] = distribution
    if distribution == "uniform":
        lo, hi = v["bounds"]
        middle = (lo + hi) / 2
        if "diameter" in v and not abs(v["diameter"] - middle) <= MIDPOINT_TOLERANCE * middle:
            raise ConfigError(
                f"{where}.diameter = {_show(v['diameter'])} m is not the mean by mass of the uniform "
                f"{where}.bounds = {_show(list(v['bounds']))}; allowed: leave it out, or (lo + hi) / 2 = {_num(middle)}"
            )
        v["diameter"] = v.get("diameter", middle)
    elif distribution != "constant" and "bounds" not in v:
        v["bounds"] = sizes.default_bounds(distribution, v["diameter"], v["sigma"])
        if not v["bounds"][0] > 0:
            raise ConfigError(
                f"{where}.sigma = {_show(v['sigma'])} m: the default lower bound diameter - "
                f"{sizes.BOUND_SIGMAS:g} sigma = {_num(v['bounds'][0])} m is not positive; allowed: "
                f"sigma < diameter / {sizes.BOUND_SIGMAS:g} = {_num(v['diameter'] / sizes.BOUND_SIGMAS)} m, "
                f"or {where}.bounds = [lo, hi] with 0 < lo"
            )
    if "bounds" in v:
        lo, hi = v["bounds"]
        if not (lo > 0 and lo <= v["diameter"] <= hi):
            raise ConfigError(
                f"{where}.bounds = {_show(list(v['bounds']))} m: allowed: 0 < lo <= diameter = "
                f"{_num(v['diameter'])} m <= hi"
            )
    return Species(**v)


def _load_species(raw: Any) -> tuple[Species, ...]:
    keys = ", ".join(SCHEMA["species"])
    if not isinstance(raw, (list, tuple)):
        raise ConfigError(
            f"species = {_show(raw)} has the wrong type ({_type_name(raw)}); "
            f"allowed: an array of tables [[species]] with keys {keys}"
        )
    if not raw:
        raise ConfigError(f"species = []: no species; allowed: at least one [[species]] with keys {keys}")
    out = []
    for i, entry in enumerate(raw):
        where = f"species.{i}"
        if not isinstance(entry, Mapping):
            raise ConfigError(
                f"{where} = {_show(entry)} has the wrong type ({_type_name(entry)}); allowed: a table with keys {keys}"
            )
        out.append(_load_one_species(where, entry))
    names = [s.name for s in out]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise ConfigError(
                f"species.{i}.name = {_show(name)} repeats species."
                f"{names.index(name)}.name; allowed: unique species names"
            )
    return tuple(out)


def _load_per_mesh(section: str, raw: Any, defaults: Mapping, meshes: tuple, resolved) -> tuple:
    """The tables of a PER_MESH `section` ([[mesh_material]], [[mesh_motion]]): each `file` one of
    chute.mesh (`meshes`, as written; compared as `resolved` paths), once; the keys left out take
    `defaults` ([wall]'s values, or the section's own defaults)."""
    cls = _CLASSES[section]
    keys = ", ".join(SCHEMA[section])
    if not isinstance(raw, list) or not all(isinstance(e, Mapping) for e in raw):
        raise ConfigError(
            f"{section} = {_show(raw)} has the wrong type ({_type_name(raw)}); "
            f"allowed: an array of tables [[{section}]] with keys {keys}"
        )
    files = [str(resolved(m)) for m in meshes]
    out, seen = [], {}
    for i, entry in enumerate(raw):
        where = f"{section}.{i}"
        _reject_unknown(section, entry, where, f"[[{section}]]")
        if "file" not in entry:
            raise ConfigError(f"{where}.file is missing; allowed: one of chute.mesh = {_show(list(meshes))}")
        name = _convert(f"{where}.file", entry["file"], SCHEMA[section]["file"])
        path = str(resolved(name))
        if path not in files:
            raise ConfigError(
                f"{where}.file = {_show(name)} is not one of chute.mesh = {_show(list(meshes))}; "
                "allowed: a file of chute.mesh, as written there"
            )
        if path in seen:
            raise ConfigError(
                f"{where}.file = {_show(name)} repeats {section}.{seen[path]}.file; allowed: one table per mesh"
            )
        seen[path] = i
        values = {
            k: _convert(f"{where}.{k}", entry.get(k, defaults[k]), spec)
            for k, spec in SCHEMA[section].items()
            if k != "file"
        }
        out.append(cls(file=path, **values))
    return tuple(out)


def species_table(s: Species) -> dict[str, Any]:
    """The [[species]] table of `s`: name, diameter, mass_fraction, and for a distribution its
    distribution, sigma (normal, lognormal) and bounds."""
    table = {"name": s.name, "diameter": s.diameter, "mass_fraction": s.mass_fraction}
    if s.distribution != "constant":
        table["distribution"] = s.distribution
        if s.distribution != "uniform":
            table["sigma"] = s.sigma
        if s.bounds:  # a Species built by hand may leave them to their default
            table["bounds"] = list(s.bounds)
    return table


def config_from_dict(
    d: Mapping[str, Any], *, base_dir: str | os.PathLike | None = None, check_files: bool = True
) -> Config:
    """The validated :class:`Config` of a TOML-like dict (as ``tomllib`` gives it).

    Missing sections and keys take the paper case's defaults; missing [wall] keys take
    [material]'s values.  A relative ``insertion.replay`` is resolved against ``base_dir``
    (default: the current directory) and stored as an absolute path; with ``check_files``
    it must exist.
    """
    if not isinstance(d, Mapping):
        raise ConfigError(
            f"config = {_show(d)} has the wrong type ({_type_name(d)}); "
            f"allowed: a table of sections " + ", ".join(SECTIONS)
        )
    for section in d:
        if section not in SCHEMA:
            raise ConfigError(
                f"unknown section {section} = {_show(d[section])}; allowed sections: " + ", ".join(SECTIONS)
            )
    material = _load_section("material", d.get("material", {}), _defaults(Material))
    wall = _load_section("wall", d.get("wall", {}), material)
    sections = {
        name: _CLASSES[name](**_load_section(name, d.get(name, {}), _defaults(_CLASSES[name])))
        for name in (
            "chute",
            "insertion",
            "run",
            "analysis",
            "optimise",
            "collection",
            "periodic",
            "gravity",
            "outlet",
            "fill",
        )
    }
    species = _load_species(d["species"]) if "species" in d else DEFAULT_SPECIES

    def resolved(name: str) -> Path:
        """A file's absolute path, a relative one taken from base_dir (default: the current directory)."""
        path = Path(name).expanduser()
        if not path.is_absolute():
            path = Path(base_dir if base_dir is not None else os.getcwd()) / path
        return Path(os.path.abspath(path))

    replay = sections["insertion"].replay
    if replay:
        path = resolved(replay)
        if check_files and not path.is_file():
            raise ConfigError(
                f"insertion.replay = {_show(replay)}: no such file ({path}); "
                f'allowed: "" (no replay) or an existing CSV file'
            )
        sections["insertion"] = dataclasses.replace(sections["insertion"], replay=str(path))

    state = sections["fill"].state
    if state:  # need not exist: a run writes it
        sections["fill"] = dataclasses.replace(sections["fill"], state=str(resolved(state)))

    meshes = sections["chute"].mesh
    if meshes:
        paths = [resolved(name) for name in meshes]
        for path in paths:
            if check_files and not path.is_file():
                raise ConfigError(
                    f"chute.mesh = {_show(list(meshes))}: no such file {str(path)!r}; allowed: paths of STL files"
                )
        sections["chute"] = dataclasses.replace(sections["chute"], mesh=tuple(str(p) for p in paths))

    per_mesh = {
        "mesh_material": _load_per_mesh("mesh_material", d.get("mesh_material", []), wall, meshes, resolved),
        "mesh_motion": _load_per_mesh("mesh_motion", d.get("mesh_motion", []), _defaults(MeshMotion), meshes, resolved),
    }
    cfg = Config(material=Material(**material), wall=Wall(**wall), species=species, **per_mesh, **sections)
    for check in _CROSS_CHECKS:
        check(cfg)
    return cfg


# --------------------------------------------------------------------------------------------
# Checks that involve several keys.
# --------------------------------------------------------------------------------------------


def rayleigh_time_of(radius: float, youngs_modulus: float, poisson_ratio: float, density: float) -> float:
    """t_R = pi r sqrt(rho / G) / (0.1631 nu + 0.8766), G = E / (2 (1 + nu))  [s]."""
    shear_modulus = youngs_modulus / (2.0 * (1.0 + poisson_ratio))
    return math.pi * radius * math.sqrt(density / shear_modulus) / (0.1631 * poisson_ratio + 0.8766)


def rayleigh_time(cfg: Config) -> float:
    """The Rayleigh time of the smallest particle a species can have, with [material]'s
    properties [s]."""
    m = cfg.material
    r = sizes.smallest(cfg.species) / 2.0
    return rayleigh_time_of(r, m.youngs_modulus, m.poisson_ratio, m.density)


def _check_mass_fractions(cfg: Config) -> None:
    total = math.fsum(s.mass_fraction for s in cfg.species)
    if abs(total - 1.0) > MASS_FRACTION_TOLERANCE:
        terms = " + ".join(f"{_num(s.mass_fraction)} ({s.name})" for s in cfg.species)
        raise ConfigError(
            f"species.*.mass_fraction = {terms} = {total:.9g} does not sum to 1; "
            f"allowed: a sum of 1 within {MASS_FRACTION_TOLERANCE:g}"
        )


def _check_time_step(cfg: Config) -> None:
    t_r = rayleigh_time(cfg)
    if not cfg.run.dt <= DT_FRACTION * t_r:
        i, smallest = min(enumerate(cfg.species), key=lambda t: sizes.diameter_range(t[1])[0])
        where = "diameter" if smallest.distribution == "constant" else "bounds[0]"
        raise ConfigError(
            f"run.dt = {_num(cfg.run.dt)} s is too large for the contact stiffness; allowed: "
            f"run.dt <= {DT_FRACTION} * t_R = {DT_FRACTION * t_r:.4g} s, where t_R = {t_r:.4g} s "
            f"is the Rayleigh time of the smallest particle (species.{i}.{where} = "
            f"{_num(sizes.diameter_range(smallest)[0])} m, {smallest.name!r}; "
            f"E = {_num(cfg.material.youngs_modulus)} Pa, "
            f"nu = {_num(cfg.material.poisson_ratio)}, density = {_num(cfg.material.density)} kg/m^3)"
        )


def _check_walls(cfg: Config) -> None:
    ch = cfg.chute
    if ch.walls == "mesh" and not ch.mesh:
        raise ConfigError('chute.mesh = []: no STL file; allowed: with chute.walls = "mesh", a list of STL files')
    if ch.walls != "mesh" and ch.mesh:
        raise ConfigError(
            f"chute.mesh = {_show(list(ch.mesh))} is given but chute.walls = {_show(ch.walls)}; "
            'allowed: chute.walls = "mesh" with chute.mesh, or no chute.mesh'
        )
    if ch.walls == "mesh" and cfg.periodic.enabled:
        raise ConfigError('chute.walls = "mesh" with periodic.enabled = true; allowed: one of them')
    for section in PER_MESH:
        if getattr(cfg, section) and ch.walls != "mesh":
            raise ConfigError(
                f"[[{section}]] is given but chute.walls = {_show(ch.walls)}; "
                f'allowed: [[{section}]] only with chute.walls = "mesh"'
            )


def _check_outlet(cfg: Config) -> None:
    o = cfg.outlet
    if bool(o.point) != bool(o.normal):
        raise ConfigError(
            f"outlet.point = {_show(list(o.point))}, outlet.normal = {_show(list(o.normal))}; "
            "allowed: both [] (the chute's exit z = chute.length) or both a vector"
        )
    if o.point and (cfg.collection.enabled or cfg.periodic.enabled):
        raise ConfigError(
            f"outlet.point = {_show(list(o.point))} with the collection box or the periodic bed; "
            "allowed: [outlet] only for a chute or a vessel (the box and the bed have their own ends)"
        )


def _check_gravity(cfg: Config) -> None:
    if cfg.gravity.vector and cfg.periodic.enabled:
        raise ConfigError(
            f"gravity.vector = {_show(list(cfg.gravity.vector))} with periodic.enabled = true; "
            "allowed: the periodic bed's gravity from chute.angle_deg (gravity.vector = [])"
        )


def _check_chute_width(cfg: Config) -> None:
    if cfg.chute.walls == "mesh":  # the mesh's own width; its insertion face is checked against its facets
        return
    i, largest = max(enumerate(cfg.species), key=lambda t: sizes.diameter_range(t[1])[1])
    d = sizes.diameter_range(largest)[1]
    if not d < cfg.chute.radius:
        where = "diameter" if largest.distribution == "constant" else "bounds[1]"
        raise ConfigError(
            f"chute.radius = {_num(cfg.chute.radius)} m is too narrow for species.{i}.{where} = "
            f"{_num(d)} m ({largest.name!r}); allowed: the largest diameter "
            f"< chute.radius"
        )


def _check_insertion_z(cfg: Config) -> None:
    if not cfg.chute.insertion_z < cfg.chute.length:
        raise ConfigError(
            f"chute.insertion_z = {_num(cfg.chute.insertion_z)} m is not inside "
            f"the chute; allowed: 0 < insertion_z < chute.length = "
            f"{_num(cfg.chute.length)} m"
        )


def _check_face(cfg: Config) -> None:
    r = math.inf if cfg.chute.walls == "mesh" else cfg.chute.radius
    (x_lo, x_hi), (y_lo, _) = cfg.insertion.face_x, cfg.insertion.face_y
    if not (-r <= x_lo and x_hi <= r):
        raise ConfigError(
            f"insertion.face_x = {_show(cfg.insertion.face_x)} m is not inside the "
            f"chute's cross-section; allowed: within [-chute.radius, chute.radius]"
            f" = [{_num(-r)}, {_num(r)}]"
        )
    if not -r <= y_lo:
        raise ConfigError(
            f"insertion.face_y = {_show(cfg.insertion.face_y)} m reaches below the "
            f"chute's floor; allowed: face_y[0] >= -chute.radius = {_num(-r)}"
        )
    largest = sizes.largest(cfg.species)
    for name, (lo, hi) in (("face_x", cfg.insertion.face_x), ("face_y", cfg.insertion.face_y)):
        if not hi - lo > largest:
            raise ConfigError(
                f"insertion.{name} = {_show([lo, hi])} m is narrower than the largest "
                f"species diameter {_num(largest)} m; allowed: hi - lo > {_num(largest)}"
            )


MAX_STREAM_SOLID_FRACTION = 0.30
"""The densest stream the insertion face may need: random sequential packing of spheres jams
near a solid fraction of 0.38 (monodisperse) and needs very many tries beyond about 0.3."""


def stream_solid_fraction(cfg: Config) -> float:
    """Solid fraction the stream through the insertion face needs to carry the mass rate."""
    ins = cfg.insertion
    area = (ins.face_x[1] - ins.face_x[0]) * (ins.face_y[1] - ins.face_y[0])
    return ins.mass_rate / (cfg.material.density * ins.velocity[2] * area) if ins.velocity[2] > 0 else math.inf


def _check_stream(cfg: Config) -> None:
    ins = cfg.insertion
    if cfg.insertion.replay:
        return
    if not ins.velocity[2] > 0:
        raise ConfigError(
            f"insertion.velocity = {_show(list(ins.velocity))}: allowed: a z component > 0, "
            f"so that particles cross the insertion face"
        )
    phi = stream_solid_fraction(cfg)
    if phi > MAX_STREAM_SOLID_FRACTION:
        raise ConfigError(
            f"insertion.face_x = {_show(list(ins.face_x))}, insertion.face_y = {_show(list(ins.face_y))}: "
            f"the face is too small to carry insertion.mass_rate = {_num(ins.mass_rate)} kg/s at "
            f"{_num(ins.velocity[2])} m/s (the stream would need a solid fraction of {phi:.2f}); "
            f"allowed: at most {MAX_STREAM_SOLID_FRACTION}"
        )


def _check_extrude_length(cfg: Config) -> None:
    ins = cfg.insertion
    r_max = sizes.largest(cfg.species) / 2
    step_length = ins.velocity[2] * cfg.run.dt
    if not (ins.extrude_length >= 3 * r_max and ins.extrude_length >= step_length):
        raise ConfigError(
            f"insertion.extrude_length = {_num(ins.extrude_length)} m is too short; allowed: at least 3 "
            f"largest radii ({3 * r_max:.6g} m, LIGGGHTS's limit for insert/stream) and at least one "
            f"step's travel insertion.velocity z * run.dt = {step_length:.6g} m"
        )


def n_steps_bound(cfg: Config) -> float:
    """The most steps a run takes, run.t_end / run.dt (a float: inf where it overflows)."""
    return cfg.run.t_end / cfg.run.dt


def _check_step_count(cfg: Config) -> None:
    for name in ("record_every", "snapshot_every"):
        every = getattr(cfg.run, name)
        if every >= MAX_STEPS:
            raise ConfigError(
                f"run.{name} = {every} steps overflows the step counter (an int32); "
                f"allowed: run.{name} < 2^31 = {MAX_STEPS}"
            )
    n = n_steps_bound(cfg)
    if not n < MAX_STEPS:
        raise ConfigError(
            f"run.t_end = {_num(cfg.run.t_end)} s is {n:.4g} steps of run.dt = {_num(cfg.run.dt)} s; "
            f"allowed: fewer than 2^31 = {MAX_STEPS} steps (run.t_end < "
            f"{MAX_STEPS * cfg.run.dt:.6g} s at this dt; the step counter is an int32)"
        )


def _check_sideways(cfg: Config) -> None:
    v = cfg.insertion.velocity
    if not cfg.insertion.replay and (v[0] != 0 or v[1] != 0):
        raise ConfigError(
            f"insertion.velocity = {_show(list(v))} m/s has a sideways component; allowed: "
            f"[0, 0, vz] with vz > 0 (the stream behind the face would drift off it; "
            f"a replay file may carry one, its positions are given on the face)"
        )


def _check_snapshot_every(cfg: Config) -> None:
    every, record = cfg.run.snapshot_every, cfg.run.record_every
    if every and every % record:
        raise ConfigError(
            f"run.snapshot_every = {every} steps is not a multiple of run.record_every = "
            f"{record}; allowed: 0 (no snapshots) or a multiple of run.record_every "
            f"(snapshots are taken at series samples)"
        )


def refuse_angles(cfg: Config, command: str) -> None:
    """ConfigError where `command` moves the chute angle of a config whose gravity is its own
    vector ([gravity]): the angle would change nothing."""
    if cfg.gravity.vector:
        raise ConfigError(
            f"gravity.vector = {_show(list(cfg.gravity.vector))}: {command} moves chute.angle_deg, which does "
            "not enter a case with its own gravity; allowed: gravity.vector = [] (the chute's gravity)"
        )


def refuse_periodic(cfg: Config, command: str) -> None:
    """ConfigError where `command` (sweep, optimise, calibrate: the chute's cases) is given a
    periodic config, whose [periodic] section it would ignore (its model has the periodic bed's
    particles, its inflow the chute's: a traceback after jax started, before)."""
    if cfg.periodic.enabled:
        raise ConfigError(
            f"periodic.enabled = true: {command} runs cases of the chute with its inflow and would ignore "
            "[periodic]; allowed: jaxchute run (or export-lammps) for a periodic chute, or periodic.enabled = false"
        )


def refuse_fill(cfg: Config, command: str) -> None:
    """ConfigError where `command` (optimise, calibrate) is given a config
    with [fill], which it does not fill yet (its model has the fill's particles, its inflow the
    chute's)."""
    if cfg.fill.enabled:
        raise ConfigError(
            f"fill.enabled = true: {command} does not fill yet (it would run [insertion]'s inflow); allowed: "
            "jaxchute run or jaxchute fill for a config with [fill], or fill.enabled = false"
        )


def distinct(flag: str, values):
    """(the distinct `values` in their first order, a line saying which were given more than once,
    or None): a repeated angle or seed is one case, and counted twice it would narrow a spread
    over seeds. `flag` names the option in the line (e.g. "--seeds")."""
    if values is None:
        return None, None
    kept = list(dict.fromkeys(values))
    if len(kept) == len(values):
        return list(values), None
    repeated = [v for v in kept if list(values).count(v) > 1]
    return kept, (
        f"{flag} {','.join(f'{v:g}' for v in values)}: {', '.join(f'{v:g}' for v in repeated)} given more "
        f"than once; each is run once ({flag} {','.join(f'{v:g}' for v in kept)})"
    )


def large_species_index(cfg: Config) -> int:
    """The index of the species counted as "large" for phi, S and S_w: analysis.large_species,
    or the last species listed where it is "" (analysis.large_diameter, where set, overrides
    it: see :func:`is_large`)."""
    name = cfg.analysis.large_species
    names = [s.name for s in cfg.species]
    return names.index(name) if name else len(names) - 1


def is_large(cfg: Config, species, diameter):
    """(n,) bool: which of the particles of species index `species` (n,) and `diameter` (n,) m
    are "large" in phi, S and S_w: those at least analysis.large_diameter big where it is set,
    else those of the species :func:`large_species_index`."""
    import numpy as np

    if cfg.analysis.large_diameter > 0:
        return np.asarray(diameter) >= cfg.analysis.large_diameter
    return np.asarray(species) == large_species_index(cfg)


def _check_large_species(cfg: Config) -> None:
    a = cfg.analysis
    name, names = a.large_species, [s.name for s in cfg.species]
    if name and a.large_diameter > 0:
        raise ConfigError(
            f"analysis.large_species = {_show(name)} and analysis.large_diameter = {_num(a.large_diameter)} m "
            f'are both set; allowed: one of them (large_species = "" or large_diameter = 0)'
        )
    if name and name not in names:
        raise ConfigError(
            f'analysis.large_species = {_show(name)} is not a species; allowed: "" '
            f"(the last species listed, {names[-1]!r}) or one of " + ", ".join(repr(n) for n in names)
        )
    lo, hi = sizes.smallest(cfg.species), sizes.largest(cfg.species)
    if a.large_diameter > 0 and not lo < a.large_diameter <= hi:
        raise ConfigError(
            f"analysis.large_diameter = {_num(a.large_diameter)} m leaves no particle small or none large; "
            f"allowed: 0 (unset) or smallest < large_diameter <= largest possible diameter, "
            f"{_num(lo)} < large_diameter <= {_num(hi)} m"
        )


def _check_rolling_model(cfg: Config) -> None:
    if cfg.material.rolling_model != "none":
        return
    for section in ("material", "wall"):
        mu_r = getattr(cfg, section).rolling_friction
        if mu_r > 0:
            raise ConfigError(
                f"{section}.rolling_friction = {_num(mu_r)} needs a rolling model, but "
                f'material.rolling_model = "none"; allowed: material.rolling_model = "epsd2" or "cdt", '
                f"or {section}.rolling_friction = 0"
            )


def _check_collection(cfg: Config) -> None:
    box = cfg.collection
    if not box.enabled:
        return
    largest = max(s.diameter for s in cfg.species)
    if not box.start + box.length > 0:
        raise ConfigError(
            f"collection.start = {_num(box.start)} m, collection.length = {_num(box.length)} m: the box "
            f"ends before the chute's exit; allowed: start + length > 0"
        )
    if not box.wall_height <= box.drop:
        raise ConfigError(
            f"collection.wall_height = {_num(box.wall_height)} m rises above the chute's exit "
            f"(collection.drop = {_num(box.drop)} m) and would cut the chute; allowed: wall_height <= drop"
        )
    if not box.divider_height <= box.wall_height:
        raise ConfigError(
            f"collection.divider_height = {_num(box.divider_height)} m is taller than the box; "
            f"allowed: 0 <= divider_height <= collection.wall_height = {_num(box.wall_height)} m"
        )
    side = box.length if box.direction == "along" else box.width
    if not side / box.n_partitions > largest:
        raise ConfigError(
            f"collection.n_partitions = {box.n_partitions}: partitions of {side / box.n_partitions:.4g} m "
            f"({box.direction} the flow) are narrower than the largest diameter {_num(largest)} m; allowed: "
            f"n_partitions < {side / largest:.4g}"
        )
    if not box.width > largest:
        raise ConfigError(
            f"collection.width = {_num(box.width)} m is narrower than the largest diameter {_num(largest)} m; "
            f"allowed: width > {_num(largest)}"
        )


def list_cutoff(cfg: Config) -> float:
    """The neighbour lists' cutoff (m): two of the largest radii plus the skin, one smallest radius
    (domain.SKIN_PER_RADIUS)."""
    return sizes.largest(cfg.species) + sizes.smallest(cfg.species) / 2


def _check_periodic(cfg: Config) -> None:
    box = cfg.periodic
    if not box.enabled:
        return
    if cfg.collection.enabled:
        raise ConfigError(
            "periodic.enabled = true with collection.enabled = true: the periodic chute has no exit "
            "and no collection box; allowed: one of them"
        )
    cutoff = max(list_cutoff(cfg), box.base_diameter / 2 + sizes.largest(cfg.species) / 2)
    for name in ("length", "width"):
        if not getattr(box, name) >= 3 * cutoff:
            raise ConfigError(
                f"periodic.{name} = {_num(getattr(box, name))} m is shorter than three neighbour-list "
                f"cutoffs; allowed: at least {3 * cutoff:.6g} m (the cutoff is the largest diameter "
                f"plus the smallest radius, {cutoff:.6g} m)"
            )
    if not box.profile_bin < 10 * sizes.largest(cfg.species):
        raise ConfigError(
            f"periodic.profile_bin = {_num(box.profile_bin)} m is coarser than ten largest diameters; "
            f"allowed: profile_bin < {_num(10 * sizes.largest(cfg.species))} m"
        )


def _check_fill(cfg: Config) -> None:
    f = cfg.fill
    if not f.enabled:
        return
    for other, why in (
        (cfg.periodic.enabled and "periodic.enabled = true", "the periodic bed is filled by its own lattice"),
        (cfg.insertion.replay and f"insertion.replay = {_show(cfg.insertion.replay)}", "a fill replaces the inflow"),
    ):
        if other:
            raise ConfigError(f"fill.enabled = true with {other}: {why}; allowed: one of them")
    if (f.solid_fraction > 0) == (f.n_particles > 0):
        raise ConfigError(
            f"fill.solid_fraction = {_num(f.solid_fraction)}, fill.n_particles = {f.n_particles}: the packing "
            "needs one target; allowed: exactly one of them > 0"
        )
    largest = sizes.largest(cfg.species)
    if f.region == "box":
        sides = [hi - lo for lo, hi in zip(f.lower, f.upper)]
        if not min(sides) > largest:
            raise ConfigError(
                f"fill.lower = {_show(list(f.lower))}, fill.upper = {_show(list(f.upper))} m: a side of "
                f"{min(sides):.6g} m; allowed: upper - lower > the largest diameter {_num(largest)} m on every axis"
            )
    else:
        for name, size in (("radius", 2 * f.radius), ("length", f.length)):
            if not size > largest:
                raise ConfigError(
                    f"fill.{name} = {_num(getattr(f, name))} m: the cylinder is too small for the largest "
                    f"diameter {_num(largest)} m; allowed: 2 radius and length > {_num(largest)} m"
                )
    if not f.settle_max_time / cfg.run.dt < MAX_STEPS:
        raise ConfigError(
            f"fill.settle_max_time = {_num(f.settle_max_time)} s is {f.settle_max_time / cfg.run.dt:.4g} steps of "
            f"run.dt; allowed: fewer than {MAX_STEPS} steps"
        )


def _check_objective(cfg: Config) -> None:
    o = cfg.optimise
    if o.objective not in BED_OBJECTIVES:
        return
    if not any(m.rpm != 0 for m in cfg.mesh_motion):
        raise ConfigError(
            f'optimise.objective = "{o.objective}" is a turning drum\'s bed, but no [[mesh_motion]] turns; '
            "allowed: a config with a turning mesh (rpm != 0), or one of " + ", ".join(OBJECTIVES)
        )
    if o.estimator != "smoothed":
        raise ConfigError(
            f'optimise.objective = "{o.objective}" with optimise.estimator = "{o.estimator}": the bed\'s index has '
            'no derivative along a path; allowed: optimise.estimator = "smoothed"'
        )


_CROSS_CHECKS = (
    _check_objective,
    _check_walls,
    _check_rolling_model,
    _check_large_species,
    _check_mass_fractions,
    _check_chute_width,
    _check_time_step,
    _check_step_count,
    _check_insertion_z,
    _check_face,
    _check_sideways,
    _check_stream,
    _check_extrude_length,
    _check_snapshot_every,
    _check_collection,
    _check_periodic,
    _check_outlet,
    _check_gravity,
    _check_fill,
)


# --------------------------------------------------------------------------------------------
# Overrides ("section.key=value") and files.
# --------------------------------------------------------------------------------------------


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"section.key=value"`` -> (["section", "key"], value).

    The value is TOML (``2e-5``, ``"float64"``, ``[0, 0, 0.2]``); a value that is not TOML
    and does not start with a quote or bracket is taken as a bare string (``float64``).
    """
    key, eq, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not eq or not key:
        raise ConfigError(
            f"--set {text!r} is not an override; allowed: section.key=value, "
            f'e.g. run.dt=2e-5 or run.precision="float64"'
        )
    try:
        parsed = tomllib.loads(f"v = {raw}")
        if set(parsed) != {"v"}:
            raise tomllib.TOMLDecodeError("more than one value")
        value = parsed["v"]
    except tomllib.TOMLDecodeError as e:
        if raw and raw[0] in "\"'[{" or "\n" in raw:
            raise ConfigError(
                f"--set {key}={raw} is not a valid TOML value ({e}); allowed: "
                f'TOML values such as 2e-5, "float64", [0.0, 0.0, 0.2]'
            ) from None
        value = raw  # a bare word: a string
    return [p.strip() for p in key.split(".")], value


def apply_overrides(d: Mapping[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """A copy of the raw dict ``d`` with ``"section.key=value"`` overrides applied.

    Tables: ``section.key=v``.  Species: ``species.N.key=v`` (N an index or a species name)
    or ``species=[{name = "a", diameter = 0.002, mass_fraction = 1.0}]`` to replace them all;
    meshes' materials alike: ``mesh_material.N.key=v`` or ``mesh_material=[{file = "end.stl"}]``.
    A relative ``insertion.replay`` is taken relative to the current directory.
    """
    import copy

    if isinstance(overrides, str):
        overrides = (overrides,)
    out = copy.deepcopy(dict(d))
    for text in overrides:
        path, value = parse_override(text)
        section, where = path[0], ".".join(path)
        if section not in SCHEMA:
            raise ConfigError(f"unknown section {where} (in --set {text}); allowed sections: " + ", ".join(SECTIONS))
        if section == "species":
            _override_species(out, path, value, text)
            continue
        if section in PER_MESH:
            _override_per_mesh(out, section, path, value, text)
            continue
        if len(path) == 1 and isinstance(value, Mapping):
            items = dict(value)
        elif len(path) == 2:
            items = {path[1]: value}
        else:
            raise ConfigError(
                f"--set {text}: {where} is not a key; allowed: {section}.KEY=value "
                f"with KEY one of " + ", ".join(SCHEMA[section])
            )
        if section == "insertion" and isinstance(items.get("replay"), str) and items["replay"]:
            items["replay"] = os.path.abspath(os.path.expanduser(items["replay"]))
        meshes = items.get("mesh") if section == "chute" else None
        if isinstance(meshes, list) and all(isinstance(m, str) for m in meshes):
            items["mesh"] = [os.path.abspath(os.path.expanduser(m)) for m in meshes]
        table = out.setdefault(section, {})
        _table(section, table, section)
        table.update(items)
    return out


def _override_per_mesh(out: dict, section: str, path: list[str], value: Any, text: str) -> None:
    """`SECTION=[...]` (every table) or `SECTION.N.KEY=value` (N the index of a [[SECTION]]
    table; one past the last adds a table), SECTION one of PER_MESH; a relative `file` given
    here taken from the current directory (the file's own tables keep theirs)."""
    tables = out.get(section, [])
    if len(path) == 1:
        tables = [_from_here(t) for t in value] if isinstance(value, list) else value
    elif len(path) == 3 and path[1].isdigit() and int(path[1]) <= len(tables) and path[2] in SCHEMA[section]:
        if not isinstance(tables, list) or not all(isinstance(t, Mapping) for t in tables):
            raise ConfigError(f"--set {text}: {section} = {_show(tables)} is not an array of tables")
        tables = [dict(t) for t in tables] + ([{}] if int(path[1]) == len(tables) else [])
        tables[int(path[1])][path[2]] = value
        if path[2] == "file":
            tables[int(path[1])] = _from_here(tables[int(path[1])])
    else:
        raise ConfigError(
            f"--set {text}: {'.'.join(path)} is not a key; allowed: {section}.N.KEY=value (N the index of "
            f"a [[{section}]] table, one past the last for a new one; KEY one of "
            f"{', '.join(SCHEMA[section])}) or {section}=[...]"
        )
    out[section] = tables


def _from_here(table):
    """A [[mesh_...]] table given on the command line, its relative `file` taken from the current directory."""
    if isinstance(table, Mapping) and isinstance(table.get("file"), str) and table["file"]:
        return {**table, "file": os.path.abspath(os.path.expanduser(table["file"]))}
    return table


def _override_species(out: dict, path: list[str], value: Any, text: str) -> None:
    if len(path) == 1:
        out["species"] = value
        return
    if len(path) != 3:
        raise ConfigError(
            f"--set {text}: allowed: species.N.KEY=value (N an index or a name, "
            f"KEY one of {', '.join(SCHEMA['species'])}) or species=[...]"
        )
    species = out.get("species")
    if species is None:
        species = out["species"] = [species_table(s) for s in DEFAULT_SPECIES]
    if not isinstance(species, list) or not all(isinstance(s, Mapping) for s in species):
        _load_species(species)  # raises the type error
    names = [s.get("name") for s in species]
    selector = path[1]
    if selector.isdigit() and int(selector) < len(species):
        index = int(selector)
    elif selector in names:
        index = names.index(selector)
    else:
        listing = ", ".join(f"{i} ({n})" for i, n in enumerate(names))
        raise ConfigError(f"--set {text}: no species {selector!r}; allowed: an index or a name of {listing}")
    species[index][path[2]] = value


def _read_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None


def _packaged_default() -> str:
    """The text of jaxchute/data/paper.toml, from the installed package."""
    try:
        return resources.files("jaxchute").joinpath("data/paper.toml").read_text(encoding="utf-8")
    except (NotADirectoryError, TypeError, ModuleNotFoundError):
        # importlib.resources cannot read a namespace package through some editable-install
        # finders (no jaxchute/__init__.py yet); the file sits beside this module anyway.
        return (Path(__file__).parent / "data" / "paper.toml").read_text(encoding="utf-8")


def load_config(path: str | os.PathLike | None = None, overrides: Iterable[str] = ()) -> Config:
    """Load a config file (None: the packaged paper case) and apply ``--set`` overrides.

    A relative ``insertion.replay`` in the file is resolved against the file's directory.
    """
    if path is None:
        text = _packaged_default()
        source, base_dir = "jaxchute/data/paper.toml", None
    else:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
            raise ConfigError(
                f"config file {os.fspath(path)}: cannot read it ({reason}); allowed: a readable TOML file"
            ) from None
        source, base_dir = os.fspath(path), p.resolve().parent
    raw = apply_overrides(_read_toml(text, source), overrides)
    return config_from_dict(raw, base_dir=base_dir)


# --------------------------------------------------------------------------------------------
# Writing, and small conveniences.
# --------------------------------------------------------------------------------------------


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """A plain dict (tables, lists, str, int, float) that ``config_from_dict`` turns back into cfg."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if (f.name, value) in (
            ("collection", Collection()),
            ("periodic", Periodic()),
            ("gravity", Gravity()),
            ("outlet", Outlet()),
            ("fill", Fill()),
        ):
            continue  # no experiment, no periodic chute: the config text of the study's case is unchanged
        if f.name == "species":
            out["species"] = [species_table(s) for s in value]
        elif f.name in PER_MESH:
            if value:  # none: the config text of a case without them is unchanged
                out[f.name] = [dataclasses.asdict(m) for m in value]
        else:
            out[f.name] = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(value).items()}
    return out


def config_to_toml(cfg: Config) -> str:
    """The fully resolved config as TOML text, with units as comments.

    ``config_from_dict(tomllib.loads(config_to_toml(cfg))) == cfg``.
    """
    d = config_to_dict(cfg)
    lines = ["# jaxchute config, fully resolved"]

    def table(header: str, section: str, values: Mapping[str, Any]) -> None:
        lines.extend(["", header])
        width = max(len(k) for k in values)
        for key, value in values.items():
            unit = SCHEMA[section][key].unit
            line = f"{key.ljust(width)} = {_toml_value(value)}"
            lines.append(f"{line}  # {unit}" if unit else line)

    for section, values in d.items():
        if section in ("species", *PER_MESH):
            for entry in values:
                table(f"[[{section}]]", section, entry)
        else:
            table(f"[{section}]", section, values)
    return "\n".join(lines) + "\n"


def validate(cfg: Config, *, check_files: bool = True) -> Config:
    """Check a Config built by hand (the dataclasses themselves do not validate)."""
    return config_from_dict(config_to_dict(cfg), check_files=check_files)


def replace(cfg: Config, **section_updates: Mapping[str, Any]) -> Config:
    """A validated copy of cfg with some keys changed: ``replace(cfg, run={"dt": 2e-5})``.

    ``species=`` takes a list of tables (or Species) and replaces them all.
    """
    d = config_to_dict(cfg)
    for section, updates in section_updates.items():
        if section not in SCHEMA:
            raise ConfigError(f"unknown section {section}; allowed sections: " + ", ".join(SECTIONS))
        if section == "species":
            d["species"] = [species_table(s) if isinstance(s, Species) else dict(s) for s in updates]
        elif section in PER_MESH:
            d[section] = [m if isinstance(m, Mapping) else dataclasses.asdict(m) for m in updates]
        else:
            d[section] = {**d.get(section, {}), **_table(section, updates, section)}
    return config_from_dict(d)
