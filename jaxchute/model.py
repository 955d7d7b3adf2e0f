"""A case as values: `config -> Model` (static, pure), the per-case inputs of a run, the
lists' capacities (an immutable value that runs grow and return) and the state at t = 0.

    model = build(config)                         # cached: one Model per case shape
    inputs = case_inputs(model, angle_deg)        # traced per case: angle, materials
    capacities = Capacities.initial(model)
    particles, state, nbrs = initial_state(model, inflow, capacities)

A Model depends on the case only, not on its angle, its inflow's seed or `[optimise]`: those
change no compiled program.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxchute import chute, collection, contact, in_play, mesh, neighbors, periodic, sizes
from jaxchute._jaxmd import partition
from jaxchute.config import Config, Optimise, list_cutoff
from jaxchute.insertion import make_inflow
from jaxchute.state import FROZEN, WAITING, Particles, State
from jaxchute.walls import Floor, LabBox

STEPS_PER_CHUNK = 2000  # about; a chunk is a whole number of records
SKIN_PER_RADIUS = 1.0  # neighbour-list skin, in units of the smallest radius
PARKING_SPACING = 1.05  # parking lattice spacing, in units of the list cutoff
GROWTH = 1.5  # neighbour-list capacity factor after an overflow (its need is known: max_occupancy)
CONTACT_GROWTH = 2.0  # contact-list capacity factor after an overflow (its need past the room is not known)
CONTACT_MARGIN = 1.25  # room kept for a later run (room.py) above the most contacts a run's steps needed,
# where its room was more than CONTACT_SLACK times that (else its room: its programs are compiled).
# The contact law runs on every row of the room (~0.24 us a row a step on this project's CPU): at
# 15 degrees a room of 1001 for a need of 541 (grown 2x from the first guess) made a step 15 % slower
# than the refitted 677, far more over a run than the one compilation the refit costs.
CONTACT_SLACK = 1.5
CONTACTS_PER_PARTICLE = 0.25  # initial room of the contact lists (touching pairs, particles on a listed wall)
# ... and at least one contact per particle up to this many: a few particles in play are a dense
# packet or clump (the README's 100-particle cases need ~0.9 per particle), and cost little a step
CONTACTS_AT_LEAST = 128
# initial room of the neighbour lists (pairs within their radii plus the skin): the paper case
# holds at most 1.2-1.8 per particle at 30-60 degrees, 3.1 in the dense bed at 15
PAIRS_PER_PARTICLE = 2.5
# first room of a mesh's candidate pairs: the study's flow at 30 degrees holds ~0.6 per particle
# (those within their radius plus the skin of a facet, ~8 facets each)
FACET_PAIRS_PER_PARTICLE = 1.0
FACET_PAIRS_AT_LEAST = 512
FROZEN_MASS = 1e20  # a frozen particle's mass, in units of its own


@dataclass(frozen=True, eq=False)
class Model:
    """The static description of a case: everything but its angle, materials' values and inflow.

    case: the config with angle 0, seed 0 and default [optimise]; n: particles; dt (s);
    grid: the neighbour lists' box; parking (N, 3) m; walls (walls.py); law (contact.py);
    pair_material (S, S) and wall_material (S,): the config's effective contact properties;
    max_speed (m/s): faster means a blow-up; record_every: steps per series sample;
    records_per_chunk; face_z (m): the insertion face; row_capacity: the first room per row of cells;
    collecting: the experiment's box is there ([collection]): beads fly on past z = L and a run ends
    when they rest slower than rest_speed (m/s). n_frozen: the first n_frozen particles are
    FROZEN (the periodic chute's base; periodic.py), whose chute has no exit and no rim
    (length and pipe_radius infinite) and a grid periodic along x and z. mesh: the facets of
    chute.mesh (chute.walls = "mesh"; then `walls` holds only the collection box, if any, and
    pipe_radius is infinite: a particle is lost once it leaves the grid's box, the meshes'
    bounds plus two list cutoffs).
    """

    case: Config
    dtype: object
    n: int
    dt: float
    pipe_radius: float
    length: float
    grid: neighbors.Grid
    parking: np.ndarray
    walls: tuple
    law: contact.HertzHistory
    pair_material: contact.Material
    wall_material: contact.Material
    max_speed: float
    record_every: int
    records_per_chunk: int
    face_z: float
    row_capacity: int
    n_species: int
    snapshot_every: int
    collecting: bool = False
    rest_speed: float = 0.0
    box_material: contact.Material | None = None
    n_frozen: int = 0
    mesh: mesh.MeshWall | None = None  # chute.walls = "mesh": the facets (mesh.py), after `walls`

    @functools.cached_property
    def neighbor_fn(self):
        return neighbors.neighbor_fn(self.grid)


class CaseInputs(NamedTuple):
    """What a run takes per case as traced values: the chute angle (deg), gravity in the chute
    frame (3,) m/s^2 (`chute.gravity` of the angle) and the effective contact properties by
    species pair (S, S) and by species against the walls (S,)."""

    angle_deg: jnp.ndarray
    gravity: jnp.ndarray
    pair_material: contact.Material
    wall_material: contact.Material


def max_speed(config) -> float:
    """Speed (m/s) above which a particle has blown up.

    No particle can gain more than the potential energy of a fall over the chute's length and
    height, v_fall = sqrt(2 g (L + 2 Rc)), plus its insertion speed. Collisions can concentrate
    energy, so allow three times that; an unstable contact (dt too large, a deep overlap) throws
    particles out at speeds of overlap/dt, orders of magnitude beyond it.
    """
    height = config.chute.length + 2 * config.chute.radius
    if config.collection.enabled:  # and on into the box below the exit
        height += config.collection.drop
    fall = math.sqrt(2 * chute.GRAVITY * height)
    return 3.0 * (fall + float(np.linalg.norm(config.insertion.velocity)))


def materials(config, dtype):
    """Effective contact properties by species pair (S, S) and by species against the wall (S,)."""
    m, w = config.material, config.wall
    n_species = len(config.species)
    E_pp = contact.effective_youngs_modulus(m.youngs_modulus, m.poisson_ratio, m.youngs_modulus, m.poisson_ratio)
    G_pp = contact.effective_shear_modulus(m.youngs_modulus, m.poisson_ratio, m.youngs_modulus, m.poisson_ratio)
    E_pw = contact.effective_youngs_modulus(m.youngs_modulus, m.poisson_ratio, w.youngs_modulus, w.poisson_ratio)
    G_pw = contact.effective_shear_modulus(m.youngs_modulus, m.poisson_ratio, w.youngs_modulus, w.poisson_ratio)

    def table(value, shape):
        return jnp.full(shape, value, dtype=dtype)

    pair = contact.Material(
        table(E_pp, (n_species,) * 2),
        table(G_pp, (n_species,) * 2),
        table(contact.damping_beta(m.restitution), (n_species,) * 2),
        table(m.friction, (n_species,) * 2),
        table(m.rolling_friction, (n_species,) * 2),
    )
    wall = contact.Material(
        table(E_pw, n_species),
        table(G_pw, n_species),
        table(contact.damping_beta(w.restitution), n_species),
        table(w.friction, n_species),
        table(w.rolling_friction, n_species),
    )
    return pair, wall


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


# a settled periodic bed (configs/periodic.toml: its lists grew to 9 pairs and 1.3 touching pairs
# per particle, the base included): each growth is a compilation
BED_PAIRS = 10.0
BED_CONTACTS = 2.0
ALL_PAIRS_MAX = 64  # with the collection box, up to this many particles share one list of all pairs
CONTACTS_ALL_PAIRS = 4  # touching pairs per particle a heap of beads has room for (~3 in a random pile)


def _layout(config, walls, n_particles, column_depth):
    """The grid box (covering the walls, the waiting column and parking) and the parking places.

    Particles that have left are parked on a lattice past the exit, one list cutoff apart,
    where they have no neighbours and fill no cell of the flow; the box's top is 3 cm above
    the insertion face, as the reference deck's domain (a particle thrown higher is lost).
    The cutoff is two of the largest radii a particle can have plus the skin, SKIN_PER_RADIUS
    of the smallest.

    With the collection box the grid covers the box at every angle (chute length x box height:
    ~1e6 cells, each rebuild clearing them); for the experiment's few dozen beads
    (<= ALL_PAIRS_MAX) the cutoff is the grid's diagonal instead: one cell, a list of all
    N (N-1)/2 pairs that never needs a rebuild.
    """
    skin = SKIN_PER_RADIUS * sizes.smallest(config.species) / 2
    cutoff = 2 * (sizes.largest(config.species) / 2) + skin
    wall_lo = np.min([w.bounds()[0] for w in walls], axis=0)
    wall_hi = np.max([w.bounds()[1] for w in walls], axis=0)
    margin = 2 * cutoff
    top = max(config.insertion.face_y[1], wall_hi[1]) + 0.03
    lo = np.array(
        [wall_lo[0] - margin, wall_lo[1] - margin, min(wall_lo[2], config.chute.insertion_z - column_depth) - margin]
    )
    spacing = PARKING_SPACING * cutoff
    xs = np.arange(lo[0] + spacing / 2, wall_hi[0] + margin - spacing / 2, spacing)
    ys = np.arange(lo[1] + spacing / 2, top - spacing / 2, spacing)
    layers = math.ceil(n_particles / (len(xs) * len(ys)))
    zs = wall_hi[2] + margin + spacing * np.arange(layers)
    x, y, z = np.meshgrid(xs, ys, zs, indexing="ij")
    parking = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)[:n_particles]
    hi = np.array([wall_hi[0] + margin, top, zs[-1] + margin])
    if config.collection.enabled and n_particles <= ALL_PAIRS_MAX:
        cutoff = 1.01 * float(np.linalg.norm(hi - lo))
        skin = cutoff - sizes.largest(config.species)
    return neighbors.Grid(lo, hi - lo, float(cutoff), float(skin)), parking


def case_key(config) -> Config:
    """The part of a config that a compiled program depends on: angle, seed, checkpoints and
    [optimise] reset."""
    return dataclasses.replace(
        config,
        insertion=dataclasses.replace(config.insertion, seed=0),
        chute=dataclasses.replace(config.chute, angle_deg=0.0),
        run=dataclasses.replace(config.run, checkpoint_every=0.0),
        optimise=Optimise(),
    )


def build(config) -> Model:
    """The Model of a config (cached per `case_key`: the same case gives the same Model)."""
    return _build(case_key(config))


@functools.lru_cache(maxsize=16)
def _build(case) -> Model:
    if case.run.precision == "float64" and not jax.config.jax_enable_x64:
        raise RuntimeError(
            'run.precision = "float64" needs 64-bit JAX: call jaxchute.configure() first (the command line does)'
        )
    dtype = jnp.float64 if case.run.precision == "float64" else jnp.float32
    if case.periodic.enabled:
        return _build_periodic(case, dtype)
    inflow = make_inflow(case, seed=0)
    n = len(inflow)
    depth = float(np.max(inflow.release_time) * case.insertion.velocity[2])
    facets = None
    if case.chute.walls == "mesh":
        walls = ()
        skin = SKIN_PER_RADIUS * sizes.smallest(case.species) / 2
        facets = mesh.MeshWall.of(mesh.load_meshes(case.chute.mesh), sizes.largest(case.species) / 2 + skin)
        mesh.check_face(facets.mesh, case)
    else:
        walls = chute.walls(case.chute.radius, case.chute.length)
    if case.collection.enabled:
        walls += (LabBox(collection.walls(case)),)
    grid, parking = _layout(case, walls + ((facets,) if facets else ()), n, depth)
    grid = grid._replace(origin=grid.origin.astype(dtype), size=grid.size.astype(dtype))
    pair, wall = materials(case, dtype)
    row_capacity = neighbors.row_capacity_estimate(grid, sizes.smallest(case.species) / 2)
    if case.collection.enabled:
        row_capacity = min(row_capacity, n + 2)  # a row never holds more than every particle
    return Model(
        case=case,
        dtype=dtype,
        n=n,
        dt=case.run.dt,
        pipe_radius=math.inf if facets else case.chute.radius,
        length=case.chute.length,
        grid=grid,
        parking=parking,
        walls=walls,
        law=law_of(case),
        pair_material=pair,
        wall_material=wall,
        max_speed=max_speed(case),
        record_every=case.run.record_every,
        records_per_chunk=max(1, round(STEPS_PER_CHUNK / case.run.record_every)),
        face_z=case.chute.insertion_z,
        row_capacity=row_capacity,
        n_species=len(case.species),
        snapshot_every=case.run.snapshot_every,
        collecting=case.collection.enabled,
        rest_speed=case.collection.rest_speed,
        box_material=box_material(case, wall) if case.collection.enabled else None,
        mesh=facets,
    )


def _build_periodic(case, dtype) -> Model:
    """The Model of a periodic chute (periodic.py): a grid of one period along x and z, the
    floor, the base's spheres frozen, parking above the box."""
    n_base = periodic.n_base(case)
    n = n_base + case.periodic.n_particles
    lo, hi, floor = periodic.box(case)
    walls = (Floor(floor, (lo[0], hi[0], lo[2], hi[2])),)
    cutoff = list_cutoff(case)
    skin = SKIN_PER_RADIUS * sizes.smallest(case.species) / 2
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
    pair, wall = materials(case, dtype)
    return Model(
        case=case,
        dtype=dtype,
        n=n,
        dt=case.run.dt,
        pipe_radius=math.inf,
        length=math.inf,
        grid=grid,
        parking=parking,
        walls=walls,
        law=law_of(case),
        pair_material=pair,
        wall_material=wall,
        max_speed=3.0 * chute.GRAVITY * case.run.t_end + 1.0,  # no faster than a free fall for the whole run
        record_every=case.run.record_every,
        records_per_chunk=max(1, round(STEPS_PER_CHUNK / case.run.record_every)),
        face_z=0.0,
        row_capacity=neighbors.row_capacity_estimate(grid, sizes.smallest(case.species) / 2, solid_fraction=0.6),
        n_species=len(case.species),
        snapshot_every=case.run.snapshot_every,
        n_frozen=n_base,
    )


def case_inputs(model: Model, angle_deg) -> CaseInputs:
    """The CaseInputs of the model's own materials at `angle_deg`. Gravity is computed here, in
    float64 on the host, and rounded once to the run's precision: the same bits however the
    case is then batched."""
    theta = np.deg2rad(float(angle_deg))
    gravity = chute.GRAVITY * np.array([0.0, -np.cos(theta), np.sin(theta)])
    return CaseInputs(
        jnp.asarray(angle_deg, model.dtype), jnp.asarray(gravity, model.dtype), model.pair_material, model.wall_material
    )


@dataclass(frozen=True)
class Capacities:
    """Room of the lists, per number of particles a step holds (a subset size): learned by
    overflow, grown by `grown_*` (new values), kept by the caller for its next runs.

    pairs: ((size, room for pairs), ...) once grown (else PAIRS_PER_PARTICLE per particle);
    contacts: ((size, room for touching pairs and particles on a listed wall), ...) once grown
    (else CONTACTS_PER_PARTICLE per particle, and one per particle up to CONTACTS_AT_LEAST);
    row: particles per row of three cells; n: particles of the case; peaks: ((size, most
    contacts a step of that size needed), ...) and pair_peaks: ((size, most pairs its lists
    held), ...), seen by the runs so far (`seen_contacts`, `seen_pairs`), from which `fitted`
    sizes the lists of later runs. facets: candidate facets per particle (K) of a mesh wall
    (0: none), grown as the lists are; facet_pairs: ((size, room for candidate pairs of
    flowing particles), ...) once grown (else FACET_PAIRS_PER_PARTICLE per particle).
    """

    n: int
    row: int
    pairs: tuple = ()
    contacts: tuple = ()
    peaks: tuple = ()
    pair_peaks: tuple = ()
    facets: int = 0
    facet_pairs: tuple = ()

    @classmethod
    def initial(cls, model: Model) -> Capacities:
        """The first guess; for the experiment's list of all pairs (`_layout`) room for every
        pair and CONTACTS_ALL_PAIRS contacts per particle, so that its runs do not grow (each
        growth is a compilation of its program); for a periodic bed, a dense bed's."""
        if model.mesh is not None:
            return cls(n=model.n, row=model.row_capacity, facets=mesh.first_room(model.mesh))
        if model.n_frozen:  # a periodic bed is dense from its first steps: room for it, not for a stream
            n = model.n
            return cls(
                n=n,
                row=model.row_capacity,
                pairs=((n, math.ceil(BED_PAIRS * n)),),
                contacts=((n, math.ceil(BED_CONTACTS * n)),),
            )
        if not (model.collecting and model.n <= ALL_PAIRS_MAX):
            return cls(n=model.n, row=model.row_capacity)
        held = in_play.sizes(model.n)
        return cls(
            n=model.n,
            row=model.row_capacity,
            pairs=tuple((m, max(m * (m - 1) // 2, 1)) for m in held),
            contacts=tuple((m, CONTACTS_ALL_PAIRS * m) for m in held),
        )

    def list_sizes(self, n_held: int) -> tuple[int, int]:
        """(room for pairs, particles per row of cells) of the lists of a step holding `n_held`
        particles. The list of every particle has room for the pairs of any size, since a chunk
        puts its subset's pairs back into it (`in_play.scatter`)."""
        rooms = dict(self.pairs)
        room = rooms.get(n_held, math.ceil(PAIRS_PER_PARTICLE * n_held))
        if n_held == self.n:
            room = max([room, *rooms.values()])
        row = neighbors.COMPACT_ROW  # whole rows for `neighbors.compact`: no padding per step
        return row * math.ceil(room / row), self.row

    def contact_room(self, n_held: int) -> int:
        """Room of the contact lists of a step holding `n_held` particles (each size on its own:
        a subset near the insertion face is denser than the whole flow)."""
        first_guess = max(math.ceil(CONTACTS_PER_PARTICLE * n_held), min(n_held, CONTACTS_AT_LEAST))
        return dict(self.contacts).get(n_held, first_guess)

    def grown_lists(self, overflowed_nbrs, factor=GROWTH) -> Capacities:
        """More room where `overflowed_nbrs` ran out (pairs, for lists of its size, or places in
        a row of cells; a batch of lists counts as one)."""
        n_held = overflowed_nbrs.reference_position.shape[-2]
        code = int(np.bitwise_or.reduce(np.ravel(jax.device_get(overflowed_nbrs.error.code))))
        pairs, row = dict(self.pairs), self.row
        if code & partition.PEC.NEIGHBOR_LIST_OVERFLOW:
            pairs[n_held] = int(overflowed_nbrs.max_occupancy * factor) + 1
        if code & partition.PEC.CELL_LIST_OVERFLOW:
            row = int(overflowed_nbrs.cell_list_capacity * factor) + 1
        return dataclasses.replace(self, pairs=tuple(sorted(pairs.items())), row=row)

    def grown_contacts(self, n_held: int, factor=CONTACT_GROWTH) -> Capacities:
        """More room in the contact lists of steps holding `n_held` particles."""
        contacts = dict(self.contacts)
        contacts[n_held] = int(self.contact_room(n_held) * factor) + 1
        return dataclasses.replace(self, contacts=tuple(sorted(contacts.items())))

    def facet_pair_room(self, n_held: int) -> int:
        """Room of a mesh's candidate pairs (particle, facet) in a step holding `n_held` particles."""
        if not self.facets:
            return 0
        first_guess = max(math.ceil(FACET_PAIRS_PER_PARTICLE * n_held), min(n_held * self.facets, FACET_PAIRS_AT_LEAST))
        return dict(self.facet_pairs).get(n_held, first_guess)

    def grown_facet_pairs(self, n_held: int, peak: int, factor=GROWTH) -> Capacities:
        """Room for `peak` candidate pairs and more (`factor`), in steps holding `n_held` particles."""
        rooms = dict(self.facet_pairs)
        rooms[n_held] = max(int(peak * factor) + 1, self.facet_pair_room(n_held) + 1)
        return dataclasses.replace(self, facet_pairs=tuple(sorted(rooms.items())))

    def grown_facets(self, peak: int, factor=GROWTH) -> Capacities:
        """Room for more candidate facets per particle, where a particle had `peak` within reach."""
        return dataclasses.replace(self, facets=max(int(peak * factor) + 1, self.facets + 1))

    def seen_contacts(self, n_held: int, peak: int) -> Capacities:
        """These capacities, having seen steps holding `n_held` particles need room for `peak` contacts."""
        return dataclasses.replace(self, peaks=_raised(self.peaks, n_held, peak))

    def seen_pairs(self, n_held: int, peak: int) -> Capacities:
        """These capacities, having seen the lists of steps holding `n_held` particles hold `peak` pairs."""
        if peak <= 0:  # no rebuild: nothing seen
            return self
        return dataclasses.replace(self, pair_peaks=_raised(self.pair_peaks, n_held, peak))

    def fitted(self, margin=CONTACT_MARGIN, slack=CONTACT_SLACK) -> Capacities:
        """The capacities for a later run of the case: the room of each size's contact lists
        and neighbour lists as it is where it held the most the size needed with less than
        `slack` times that to spare (its programs are compiled: a later run loads them), else
        `margin` above that need; the sizes not seen as they are."""

        def fit(rooms, peaks, room_of):
            rooms = dict(rooms)
            for size, peak in peaks:
                room = room_of(size)
                rooms[size] = room if peak <= room <= slack * peak else max(1, math.ceil(margin * peak))
            return tuple(sorted(rooms.items()))

        return dataclasses.replace(
            self,
            contacts=fit(self.contacts, self.peaks, self.contact_room),
            pairs=fit(self.pairs, self.pair_peaks, lambda size: self.list_sizes(size)[0]),
        )


def _raised(peaks: tuple, n_held: int, peak: int) -> tuple:
    """`peaks` ((size, peak), ...) with the peak of size `n_held` raised to at least `peak`."""
    peaks = dict(peaks)
    peaks[n_held] = max(int(peak), peaks.get(n_held, 0))
    return tuple(sorted(peaks.items()))


def make_particles(model: Model, inflow) -> Particles:
    """The Particles of an inflow (insertion.Inflow) in the model's precision."""
    cfg, dt = model.case, model.dt
    radius = inflow.diameter / 2
    mass = cfg.material.density * 4.0 / 3.0 * np.pi * radius**3
    # a frozen sphere's mass: infinite in a contact's reduced mass m_i m_j / (m_i + m_j) to the
    # last bit (as a frozen atom's in LAMMPS), finite in float32
    mass[: model.n_frozen] *= FROZEN_MASS
    f = functools.partial(jnp.asarray, dtype=model.dtype)
    return Particles(
        radius=f(radius),
        mass=f(mass),
        inertia=f(0.4 * mass * radius**2),
        species=jnp.asarray(inflow.species, jnp.int32),
        release_step=jnp.asarray(np.ceil(inflow.release_time / dt - 1e-9), jnp.int32),
        release_time=f(inflow.release_time),
        origin=f(inflow.position - inflow.release_time[:, None] * inflow.velocity),
        parking=f(model.parking),
    )


def contact_fields(law, rows: int, dtype, walls: int | None = None) -> dict:
    """Zero contact state of `law` for `rows` pairs, or (with `walls`) rows x walls."""
    lead = (rows,) if walls is None else (rows, walls)
    return {name: jnp.zeros((*lead, size), dtype) for name, size in law.state_sizes.items()}


def initial_state(model: Model, inflow, capacities: Capacities):
    """Particles, the state at t = 0 (every particle waiting behind the face, the frozen ones
    in place) and its list, of no pair yet (in_play.no_pairs)."""
    if len(inflow) != model.n:
        raise ValueError(f"inflow has {len(inflow)} particles, the model was built for {model.n}")
    particles = make_particles(model, inflow)
    n, dtype = model.n, model.dtype
    pairs, cells = capacities.list_sizes(n)
    nbrs = in_play.no_pairs(model.neighbor_fn.update, n, pairs, cells, dtype)
    zeros = jnp.zeros((n, 3), dtype)
    state = State(
        position=particles.origin,
        velocity=jnp.asarray(inflow.velocity, dtype),
        spin=zeros,
        force=zeros,
        torque=zeros,
        pair=contact_fields(model.law, nbrs.idx.shape[1], dtype),
        wall=contact_fields(model.law, n, dtype, sum(w.surfaces for w in model.walls) + capacities.facets),
        facets=jnp.full((n, capacities.facets), model.mesh.mesh.n if model.mesh else 0, jnp.int32),
        facet_reference=jnp.asarray(in_play.stale(n, dtype, np)),
        facet_peak=jnp.zeros((), jnp.int32),
        facet_pair_peak=jnp.zeros((), jnp.int32),
        status=jnp.asarray(np.where(np.arange(n) < model.n_frozen, FROZEN, WAITING), jnp.int32),
        exit_time=jnp.full((n,), jnp.nan, dtype),
        exit_velocity=jnp.full((n, 3), jnp.nan, dtype),
        step=jnp.zeros((), jnp.int32),
        n_rebuilds=jnp.zeros((), jnp.int32),
        fault_step=jnp.full((), -1, jnp.int32),
        fault_particle=jnp.full((), -1, jnp.int32),
        fault_speed=jnp.zeros((), dtype),
        contact_peak=jnp.zeros((), jnp.int32),
        list_peak=jnp.zeros((), jnp.int32),
    )
    return particles, state, nbrs


def fit(capacities: Capacities, state: State, nbrs, *tangents, n_facets: int = 0):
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
