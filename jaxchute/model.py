"""A case as values: `config -> Model` (static, pure: its domain, contact law and materials),
the per-case inputs of a run and the state at t = 0.

    model = build(config)                         # cached: one Model per case shape
    inputs = case_inputs(model, angle_deg)        # traced per case: angle, materials
    capacities = room.Capacities.initial(model)   # the lists' room (room.py)
    particles, state, nbrs = initial_state(model, inflow, capacities)

A Model depends on the case only, not on its angle, its inflow's seed or `[optimise]`: those
change no compiled program.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxchute import chute, collection, contact, in_play, mesh, neighbors, packing, periodic_bed
from jaxchute.config import Config, Fill, Optimise
from jaxchute.domain import Domain
from jaxchute.insertion import make_inflow
from jaxchute.state import FROZEN, WAITING, Particles, State

STEPS_PER_CHUNK = 2000  # about; a chunk is a whole number of records
FROZEN_MASS = 1e20  # a frozen particle's mass, in units of its own


@dataclass(frozen=True, eq=False)
class Model:
    """The static description of a case: everything but its angle, materials' values and inflow.

    case: the config with angle 0, seed 0 and default [optimise]; n: particles (one parking place each); dt (s);
    domain: its walls, the lists' box, parking, exits and what ends a run (domain.py); law
    (contact.py); pair_material (S, S), wall_material (S,), with the collection box
    box_material (S,), and with [[mesh_material]] mesh_material (M, S) for the meshes of
    chute.mesh whose `mesh_own` (M,) is true: the config's effective contact properties;
    record_every: steps per series sample; records_per_chunk.
    """

    case: Config
    dtype: object
    n: int
    dt: float
    domain: Domain
    law: contact.HertzHistory
    pair_material: contact.Material
    wall_material: contact.Material
    record_every: int
    records_per_chunk: int
    n_species: int
    snapshot_every: int
    box_material: contact.Material | None = None
    mesh_own: np.ndarray | None = None
    mesh_material: contact.Material | None = None

    @functools.cached_property
    def neighbor_fn(self):
        return neighbors.neighbor_fn(self.domain.grid)


class CaseInputs(NamedTuple):
    """What a run takes per case as traced values: the chute angle (deg), gravity in the chute
    frame (3,) m/s^2 (`chute.gravity` of the angle), the effective contact properties by
    species pair (S, S) and by species against the walls (S,), and on a moving or removable
    mesh its bodies' rates and removal times (mesh.Rates: rad/s, m/s, s; None without one)."""

    angle_deg: jnp.ndarray
    gravity: jnp.ndarray
    pair_material: contact.Material
    wall_material: contact.Material
    mesh_rates: object = None


def materials(config, dtype):
    """Effective contact properties by species pair (S, S) and by species against the wall (S,),
    each value rounded once to `dtype` on the host and put on the device (nothing compiled)."""
    m, w = config.material, config.wall
    n_species = len(config.species)

    def table(value, shape):
        return jax.device_put(np.full(shape, np.asarray(value, np.dtype(dtype))))

    E_pp = contact.effective_youngs_modulus(m.youngs_modulus, m.poisson_ratio, m.youngs_modulus, m.poisson_ratio)
    G_pp = contact.effective_shear_modulus(m.youngs_modulus, m.poisson_ratio, m.youngs_modulus, m.poisson_ratio)
    pair = contact.Material(
        table(E_pp, (n_species,) * 2),
        table(G_pp, (n_species,) * 2),
        table(contact.damping_beta(m.restitution), (n_species,) * 2),
        table(m.friction, (n_species,) * 2),
        table(m.rolling_friction, (n_species,) * 2),
    )
    return pair, against(m, w, n_species, dtype)


def against(particle, wall, n_species: int, dtype) -> contact.Material:
    """Effective contact properties (S,) of the particles ([material]) against a wall of
    `wall`'s keys ([wall], or one [[mesh_material]]), made as `materials`' are."""

    def table(value):
        return jax.device_put(np.full(n_species, np.asarray(value, np.dtype(dtype))))

    E = contact.effective_youngs_modulus(
        particle.youngs_modulus, particle.poisson_ratio, wall.youngs_modulus, wall.poisson_ratio
    )
    G = contact.effective_shear_modulus(
        particle.youngs_modulus, particle.poisson_ratio, wall.youngs_modulus, wall.poisson_ratio
    )
    return contact.Material(
        table(E),
        table(G),
        table(contact.damping_beta(wall.restitution)),
        table(wall.friction),
        table(wall.rolling_friction),
    )


def mesh_materials(config, dtype) -> tuple:
    """(own (M,) bool, material (M, S)) of the meshes of chute.mesh: which have a [[mesh_material]]
    and its effective contact properties (the others' rows [wall]'s, not used: a run takes
    [wall]'s from its CaseInputs); (None, None) when none has one."""
    if not config.mesh_material:
        return None, None
    own = {m.file: m for m in config.mesh_material}
    rows = [against(config.material, own.get(f, config.wall), len(config.species), dtype) for f in config.chute.mesh]
    table = contact.Material(*(jnp.stack(field) for field in zip(*rows)))
    return np.array([f in own for f in config.chute.mesh]), table


def law_of(config) -> contact.HertzHistory:
    """The contact law of a config: Hertz with history and `material.rolling_model`'s rolling
    resistance (none, epsd2 or cdt)."""
    name = config.material.rolling_model
    return contact.HertzHistory(None if name == "none" else contact.ROLLING_MODELS[name]())


def box_material(config, wall: contact.Material) -> contact.Material:
    """Effective contact properties of the beads against the collection box by species (S,):
    the walls' (`wall`, from `materials`: [wall]'s E, nu and rolling friction) with
    [collection]'s restitution and friction."""
    box = config.collection
    return wall._replace(
        beta=jnp.full_like(wall.beta, contact.damping_beta(box.restitution)),
        friction=jnp.full_like(wall.friction, box.friction),
    )


def case_config(config, angle, seed) -> Config:
    """`config` with chute.angle_deg and insertion.seed of one case."""
    return dataclasses.replace(
        config,
        chute=dataclasses.replace(config.chute, angle_deg=float(angle)),
        insertion=dataclasses.replace(config.insertion, seed=int(seed)),
    )


def case_key(config) -> Config:
    """The part of a config that a compiled program depends on: angle, seed, checkpoints,
    [optimise] and the fill's settle (when it ends, its file) reset."""
    fill = Fill()
    return dataclasses.replace(
        config,
        insertion=dataclasses.replace(config.insertion, seed=0),
        chute=dataclasses.replace(config.chute, angle_deg=0.0),
        run=dataclasses.replace(config.run, checkpoint_every=0.0),
        optimise=Optimise(),
        fill=dataclasses.replace(
            config.fill, settle_ke=fill.settle_ke, settle_max_time=fill.settle_max_time, state=fill.state
        ),
    )


def build(config, column_depth=None) -> Model:
    """The Model of a config (cached per `case_key`: the same case gives the same Model).
    `column_depth` (m): the waiting column its domain makes room for (default: its own inflow's,
    `column_depth_of`); cases whose inflows differ (insertion.velocity, mass_rate) share one
    Model of the deepest of their columns."""
    return _build(case_key(config), None if column_depth is None else float(column_depth))


@functools.lru_cache(maxsize=16)
def _build(case, column_depth=None) -> Model:
    if case.run.precision == "float64" and not jax.config.jax_enable_x64:
        raise RuntimeError(
            'run.precision = "float64" needs 64-bit JAX: call jaxchute.configure() first (the command line does)'
        )
    dtype = jnp.float64 if case.run.precision == "float64" else jnp.float32
    domain = domain_of(case, dtype, column_depth)
    pair, wall = materials(case, dtype)
    mesh_own, mesh_material = mesh_materials(case, dtype)
    return Model(
        case=case,
        dtype=dtype,
        n=len(domain.parking),
        dt=case.run.dt,
        domain=domain,
        law=law_of(case),
        pair_material=pair,
        wall_material=wall,
        record_every=case.run.record_every,
        records_per_chunk=max(1, round(STEPS_PER_CHUNK / case.run.record_every)),
        n_species=len(case.species),
        snapshot_every=case.run.snapshot_every,
        box_material=box_material(case, wall) if case.collection.enabled else None,
        mesh_own=mesh_own,
        mesh_material=mesh_material,
    )


def column_depth_of(config, inflow) -> float:
    """How deep (m) behind the insertion face an inflow's last particle waits at t = 0."""
    return float(np.max(inflow.release_time) * config.insertion.velocity[2])


def domain_of(case, dtype, column_depth=None) -> Domain:
    """The Domain of a config (domain.py): the periodic bed, a chute with the collection box, or
    a chute (the half-pipe or meshes). The inflow of seed 0 sizes a chute's waiting column (every
    seed's is as long: the same mass rate and particles), unless `column_depth` (m) is given; a
    fill (packing.py) has none."""
    if case.periodic.enabled:
        return periodic_bed.domain(case, dtype)
    build_domain = collection.domain if case.collection.enabled else chute.domain
    if case.fill.enabled:  # the fill's particles, none waiting behind the face
        return build_domain(case, dtype, packing.count(case), 0.0)
    inflow = make_inflow(case, seed=0)
    depth = column_depth_of(case, inflow) if column_depth is None else column_depth
    return build_domain(case, dtype, len(inflow), depth)


def case_inputs(model: Model, angle_deg, config=None) -> CaseInputs:
    """The CaseInputs at `angle_deg` of the model's own materials and mesh rates, or of
    `config`'s ([material], [wall] and [[mesh_motion]]'s rpm and velocity: a case of the
    model's shape with other contact properties and rates). Gravity is computed
    here, in float64 on the host, and rounded once to the run's precision: the same bits however
    the case is then batched (and put on the device: nothing compiled)."""
    gravity = chute.gravity_of(model.case, angle_deg)  # a vessel's own gravity: the angle does not enter
    pair, wall = (model.pair_material, model.wall_material) if config is None else materials(config, model.dtype)
    dtype = np.dtype(model.dtype)
    angle, gravity = jax.device_put((np.asarray(angle_deg, dtype), np.asarray(gravity, dtype)))
    return CaseInputs(angle, gravity, pair, wall, mesh_rates(model, config))


def mesh_rates(model: Model, config=None):
    """The rates and removals of the model's moving or removable mesh (mesh.Rates) as `config`
    moves its meshes (default the model's own); None without one. ConfigError where `config`'s
    motions are not the model's but for their rpm, velocity and removal."""
    wall = model.domain.mesh
    if wall is None or (config is None and not (wall.moves or wall.removable)):
        return None
    rates = wall.rates(chute.motions(model.case if config is None else config), model.dtype)  # (checked)
    return rates if wall.moves or wall.removable else None


def make_particles(model: Model, inflow, host: bool = False) -> Particles:
    """The Particles of an inflow (insertion.Inflow) in the model's precision: rounded on the host
    (numpy), then put on the default device, or with `host` left there (nothing compiled)."""
    cfg, dt = model.case, model.dt
    radius = inflow.diameter / 2
    mass = cfg.material.density * 4.0 / 3.0 * np.pi * radius**3
    # a frozen sphere's mass: infinite in a contact's reduced mass m_i m_j / (m_i + m_j) to the
    # last bit (as a frozen atom's in LAMMPS), finite in float32
    mass[: model.domain.n_frozen] *= FROZEN_MASS
    f = functools.partial(np.asarray, dtype=np.dtype(model.dtype))
    particles = Particles(
        radius=f(radius),
        mass=f(mass),
        inertia=f(0.4 * mass * radius**2),
        species=np.asarray(inflow.species, np.int32),
        release_step=np.asarray(np.ceil(inflow.release_time / dt - 1e-9), np.int32),
        release_time=f(inflow.release_time),
        origin=f(inflow.position - inflow.release_time[:, None] * inflow.velocity),
        parking=f(model.domain.parking),
    )
    return particles if host else jax.device_put(particles)


def contact_fields(law, rows: int, dtype, walls: int | None = None, xp=jnp) -> dict:
    """Zero contact state of `law` for `rows` pairs, or (with `walls`) rows x walls; `xp`:
    jax.numpy, or numpy (on the host)."""
    lead = (rows,) if walls is None else (rows, walls)
    return {name: xp.zeros((*lead, size), dtype) for name, size in law.state_sizes.items()}


def initial_state(model: Model, inflow, capacities, host: bool = False):
    """Particles, the state at t = 0 (every particle waiting behind the face, the frozen ones
    in place) and its list, of no pair yet (in_play.no_pairs: host arrays). Built on the host
    (numpy: no program to compile for each of its arrays), the particles and state then put on
    the default device, or with `host` left there (a driver gathers a batch on the host before
    it places it)."""
    if len(inflow) != model.n:
        raise ValueError(f"inflow has {len(inflow)} particles, the model was built for {model.n}")
    particles = make_particles(model, inflow, host=True)
    n, dtype = model.n, np.dtype(model.dtype)
    pairs, cells = capacities.list_sizes(n)
    nbrs = in_play.no_pairs(model.neighbor_fn.update, n, pairs, cells, dtype)
    i32 = functools.partial(np.array, dtype=np.int32)
    state = State(
        position=particles.origin,
        velocity=np.asarray(inflow.velocity, dtype),
        spin=np.zeros((n, 3), dtype),
        force=np.zeros((n, 3), dtype),
        torque=np.zeros((n, 3), dtype),
        pair=contact_fields(model.law, nbrs.idx.shape[1], dtype, xp=np),
        wall=contact_fields(model.law, n, dtype, model.domain.wall_slots + capacities.facets, xp=np),
        facets=np.full((n, capacities.facets), model.domain.mesh.mesh.n if model.domain.mesh else 0, np.int32),
        facet_reference=np.asarray(in_play.stale(n, dtype, np, mesh.reference_width(model.domain.mesh))),
        facet_peak=i32(0),
        facet_pair_peak=i32(0),
        facet_spill_peak=i32(0),
        status=np.where(np.arange(n) < model.domain.n_frozen, FROZEN, WAITING).astype(np.int32),
        exit_time=np.full((n,), np.nan, dtype),
        exit_velocity=np.full((n, 3), np.nan, dtype),
        exit_position=np.full((n, 3), np.nan, dtype),
        step=i32(0),
        n_rebuilds=i32(0),
        fault_step=i32(-1),
        fault_particle=i32(-1),
        fault_speed=np.zeros((), dtype),
        contact_peak=i32(0),
        wall_peak=i32(0),
        list_peak=i32(0),
    )
    return (particles, state, nbrs) if host else (*jax.device_put((particles, state)), nbrs)


def start_room(start: dict) -> tuple[int, int]:
    """(open pair contacts, candidate facets per particle) of a saved start (`resumed_state`):
    the room its lists must have."""
    return int(np.shape(start["pairs"])[1]), int(np.shape(start["facets"])[1])


def resumed_state(model: Model, inflow, capacities, start: dict, host: bool = False):
    """Particles, state and list of every particle at t = 0 going on from `start`, a state a run
    ended with at a chunk boundary (filling.Settled.start, host arrays): its positions,
    velocities, spins, forces, torques and status; its open pair contacts `pairs` (2, C) with
    their state `pair`, put first in a list of the room of `capacities`; its wall contact state
    and candidate facets, padded to the room's facets with empty slots. `capacities` must hold
    `start_room(start)`. Built on the host, as `initial_state` (`host`: left there)."""
    particles, state, nbrs = initial_state(model, inflow, capacities, host=True)
    n, dtype = model.n, model.dtype
    pairs, facets = start_room(start)
    room, slots = nbrs.idx.shape[1], capacities.facets
    if pairs > room or facets > slots:
        raise ValueError(f"a start of {pairs} open contacts and {facets} facets per particle; room for {room}, {slots}")
    idx = np.full((2, room), n, np.int32)
    idx[:, :pairs] = np.asarray(start["pairs"])
    pair = {k: np.zeros(v.shape, v.dtype) for k, v in state.pair.items()}
    for k in pair:
        pair[k][:pairs] = np.asarray(start["pair"][k])
    slots_saved = model.domain.wall_slots + facets  # the analytic walls', then the saved facets'
    wall = {k: np.zeros(v.shape, v.dtype) for k, v in state.wall.items()}
    for k in wall:
        wall[k][:, :slots_saved] = np.asarray(start["wall"][k])
    facet_ids = np.array(state.facets)
    facet_ids[:, :facets] = np.asarray(start["facets"])
    f = functools.partial(np.array, dtype=np.dtype(dtype))  # copies: the start is the caller's
    state = state.set(
        **{k: f(start[k]) for k in ("position", "velocity", "spin", "force", "torque")},
        status=np.asarray(start["status"], np.int32),
        pair={k: f(v) for k, v in pair.items()},
        wall={k: f(v) for k, v in wall.items()},
        facets=np.asarray(facet_ids, np.int32),
    )
    nbrs = nbrs.set(idx=idx)
    return (particles, state, nbrs) if host else (*jax.device_put((particles, state)), nbrs)


def fit(capacities, state: State, nbrs, *tangents, n_facets: int = 0):
    """`state` (and `tangents` of it) and the list of every particle `nbrs` (a batch: leading
    axes) with the sizes of `capacities`: its pairs padded to the room of every size (the
    contact state with zeros), the room per row of cells and the candidate facets per particle
    (padded with `n_facets`, the mesh's facet count: none). For overflow recovery."""
    pairs, cells = capacities.list_sizes(capacities.n)
    more = pairs - nbrs.idx.shape[-1]
    lead = nbrs.idx.ndim - 2
    facets_more = capacities.facets - state.facets.shape[-1]
    if more > 0:
        nbrs = nbrs.set(
            idx=jnp.pad(nbrs.idx, ((0, 0),) * (lead + 1) + ((0, more),), constant_values=capacities.n),
            max_occupancy=pairs,
        )

    def pad(s):
        if facets_more > 0:  # more candidate slots per particle: empty ones (facet T, zero state) at the end
            slots = lambda x: ((0, 0),) * (lead + 1) + ((0, facets_more),) + ((0, 0),) * (x.ndim - lead - 2)  # noqa: E731
            s = s.set(wall=jax.tree_util.tree_map(lambda x: jnp.pad(x, slots(x)), s.wall))
            if s.facets.dtype != jax.dtypes.float0:  # a tangent's integer fields have no values
                s = s.set(facets=jnp.pad(s.facets, slots(s.facets), constant_values=n_facets))
        if more <= 0:
            return s
        return s.set(
            pair=jax.tree_util.tree_map(
                lambda x: jnp.pad(x, ((0, 0),) * lead + ((0, more),) + ((0, 0),) * (x.ndim - lead - 1)), s.pair
            )
        )

    return (pad(state), nbrs.set(cell_list_capacity=cells), *(pad(t) for t in tangents))
