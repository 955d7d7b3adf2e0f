"""A run: the scan of steps in chunks, neighbour-list overflow recovery, recording, `simulate()`.

    engine = Engine(config)                        # static: compiled once per case shape
    particles, state, nbrs = engine.init(inflow)   # per seed
    state, nbrs, part_nbrs, reached, samples = engine.chunk(state, nbrs, particles, angle_deg, last_step)

Each chunk runs on the particles in play (in_play.py), gathered with their open contacts
into the smallest of a few compiled sizes; a `lax.scan` of `record_every`-step loops ends with
one series sample per record, and the subset is put back. Python only sees the chunk boundaries
(to choose the subset, check overflow and faults, show progress and stop once every particle
has left).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # float64 on request; float32 arrays stay float32


def _keep_compiled_programs():
    """Keep compiled programs on disk (JAX's persistent compilation cache), so that a later
    process loads a chunk instead of compiling it again (4.5 s to compile one chunk of the
    paper case on this 2-core CPU, 0.9 s to load it; a run compiles one per subset size).
    The folder is $JAXCHUTE_CACHE_DIR (set it empty to turn this off), by default
    ~/.cache/jaxchute/xla; a cache set through JAX's own JAX_COMPILATION_CACHE_DIR is kept."""
    folder = os.environ.get("JAXCHUTE_CACHE_DIR", str(Path.home() / ".cache" / "jaxchute" / "xla"))
    if folder and not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", folder)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


_keep_compiled_programs()

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402
from jax_md import partition  # noqa: E402

from jaxchute import chute, contact, in_play, neighbors, observables  # noqa: E402
from jaxchute.config import Optimise, config_to_toml  # noqa: E402
from jaxchute.results import Results  # noqa: E402
from jaxchute.insertion import make_inflow  # noqa: E402
from jaxchute.state import EXITED, FLOWING, LOST, WAITING, Particles, State  # noqa: E402
from jaxchute.step import Model, advance, interact  # noqa: E402

STEPS_PER_CHUNK = 2000      # about; a chunk is a whole number of records
SKIN_PER_RADIUS = 1.0       # neighbour-list skin, in units of the smallest radius
PARKING_SPACING = 1.05      # parking lattice spacing, in units of the list cutoff
GROWTH = 1.5                # capacity factor after an overflow
CONTACTS_PER_PARTICLE = 0.25  # initial room of the contact lists (touching pairs, particles on the half-pipe), grown on overflow
PAIRS_PER_PARTICLE = 4.0    # initial room of the neighbour lists (pairs closer than the cutoff), grown on overflow


class SimulationFault(RuntimeError):
    """A NaN or a runaway particle: the message names step, time and particle."""


def max_speed(config):
    """Speed (m/s) above which a particle has blown up.

    No particle can gain more than the potential energy of a fall over the chute's length and
    height, v_fall = sqrt(2 g (L + 2 Rc)), plus its insertion speed. Collisions can concentrate
    energy, so allow three times that; an unstable contact (dt too large, a deep overlap) throws
    particles out at speeds of overlap/dt, orders of magnitude beyond it.
    """
    fall = math.sqrt(2 * chute.GRAVITY * (config.chute.length + 2 * config.chute.radius))
    return 3.0 * (fall + float(np.linalg.norm(config.insertion.velocity)))


def _materials(config, dtype):
    """Effective contact properties by species pair (S, S) and by species against the wall (S,)."""
    m, w = config.material, config.wall
    n_species = len(config.species)
    E_pp = contact.effective_youngs_modulus(m.youngs_modulus, m.poisson_ratio, m.youngs_modulus, m.poisson_ratio)
    G_pp = contact.effective_shear_modulus(m.youngs_modulus, m.poisson_ratio, m.youngs_modulus, m.poisson_ratio)
    E_pw = contact.effective_youngs_modulus(m.youngs_modulus, m.poisson_ratio, w.youngs_modulus, w.poisson_ratio)
    G_pw = contact.effective_shear_modulus(m.youngs_modulus, m.poisson_ratio, w.youngs_modulus, w.poisson_ratio)

    def table(value, shape):
        return jnp.full(shape, value, dtype=dtype)

    pair = contact.Material(table(E_pp, (n_species,) * 2), table(G_pp, (n_species,) * 2),
                            table(contact.damping_beta(m.restitution), (n_species,) * 2),
                            table(m.friction, (n_species,) * 2))
    wall = contact.Material(table(E_pw, n_species), table(G_pw, n_species),
                            table(contact.damping_beta(w.restitution), n_species),
                            table(w.friction, n_species))
    return pair, wall


def _layout(config, n_particles, column_depth):
    """The grid box (covering chute, waiting column and parking) and the parking places.

    Particles that have left are parked on a lattice past the exit, one list cutoff apart,
    where they have no neighbours and fill no cell of the flow; the box's top is 3 cm above
    the insertion face, as the reference deck's domain (a particle thrown higher is lost).
    """
    radii = np.array([s.diameter / 2 for s in config.species])
    skin = SKIN_PER_RADIUS * radii.min()
    cutoff = 2 * radii.max() + skin
    rc, length = config.chute.radius, config.chute.length
    margin = 2 * cutoff
    top = max(config.insertion.face_y[1], 0.0) + 0.03
    lo = np.array([-rc - margin, -rc - margin, min(0.0, config.chute.insertion_z - column_depth) - margin])
    spacing = PARKING_SPACING * cutoff
    xs = np.arange(lo[0] + spacing / 2, rc + margin - spacing / 2, spacing)
    ys = np.arange(lo[1] + spacing / 2, top - spacing / 2, spacing)
    layers = math.ceil(n_particles / (len(xs) * len(ys)))
    zs = length + margin + spacing * np.arange(layers)
    x, y, z = np.meshgrid(xs, ys, zs, indexing="ij")
    parking = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)[:n_particles]
    hi = np.array([rc + margin, top, zs[-1] + margin])
    return neighbors.Grid(lo, hi - lo, float(cutoff), float(skin)), parking


@functools.lru_cache(maxsize=16)
def _engine_for(config_key):
    return Engine(config_key)


def engine_for(config):
    """The (cached) engine of a config: seed, angle and [optimise] do not change its compiled program."""
    key = dataclasses.replace(config, insertion=dataclasses.replace(config.insertion, seed=0),
                              chute=dataclasses.replace(config.chute, angle_deg=0.0), optimise=Optimise())
    return _engine_for(key)


class Engine:
    """Static description and compiled chunk function of one case shape."""

    def __init__(self, config):
        self.config = config
        self.dtype = jnp.float64 if config.run.precision == "float64" else jnp.float32
        inflow = make_inflow(config, seed=0)
        self.n = len(inflow)
        depth = float(np.max(inflow.release_time) * config.insertion.velocity[2])
        grid, self.parking = _layout(config, self.n, depth)
        self.grid = grid._replace(origin=grid.origin.astype(self.dtype), size=grid.size.astype(self.dtype))
        pair, wall = _materials(config, self.dtype)
        self.model = Model(dt=config.run.dt, pipe_radius=config.chute.radius, length=config.chute.length,
                           grid=self.grid, pair_material=pair, wall_material=wall,
                           max_speed=max_speed(config), dtype=self.dtype)
        self.neighbor_fn = neighbors.neighbor_fn(self.grid)
        radii = np.array([s.diameter / 2 for s in config.species])
        self.row_capacity = neighbors.row_capacity_estimate(self.grid, radii.min())
        self.pair_rooms = {}        # subset size -> room of its neighbour lists, once grown
        self.contact_rooms = {}     # subset size -> room of its contact lists, once grown
        self.record_every = config.run.record_every
        self.records_per_chunk = max(1, round(STEPS_PER_CHUNK / self.record_every))
        self.face_z = config.chute.insertion_z
        self.compiled = {}          # (subset size, contact room, list sizes) -> jitted chunk

    def list_sizes(self, n_held):
        """(room for pairs, particles per row of cells) of the neighbour lists of a step holding
        `n_held` particles: PAIRS_PER_PARTICLE per particle at first, more once it overflowed
        (each size on its own). The list of every particle has room for the pairs of any size,
        since a chunk puts its subset's pairs back into it (`in_play.scatter`)."""
        room = self.pair_rooms.get(n_held, math.ceil(PAIRS_PER_PARTICLE * n_held))
        if n_held == self.n:
            room = max([room, *self.pair_rooms.values()])
        row = neighbors.COMPACT_ROW            # whole rows for `neighbors.compact`: no padding per step
        return row * math.ceil(room / row), self.row_capacity

    @property
    def capacity(self):
        """(room for pairs, particles per row of cells) of the list of every particle."""
        return self.list_sizes(self.n)

    def contact_room(self, n_held):
        """Room of the contact lists of a step holding `n_held` particles: CONTACTS_PER_PARTICLE
        of them at first, more once it overflowed (each size on its own: a subset near the
        insertion face is denser than the whole flow)."""
        return self.contact_rooms.get(n_held, math.ceil(CONTACTS_PER_PARTICLE * n_held))

    @property
    def contact_capacity(self):
        """Room of the contact lists of a step holding every particle."""
        return self.contact_room(self.n)

    def grow_contacts(self, n_held=None, factor=GROWTH):
        """More room in the contact lists of steps holding `n_held` particles (default all; a
        new compiled chunk): for overflow recovery."""
        n_held = self.n if n_held is None else n_held
        self.contact_rooms[n_held] = int(self.contact_room(n_held) * factor) + 1

    def particles(self, inflow) -> Particles:
        cfg, dt = self.config, self.config.run.dt
        radius = inflow.diameter / 2
        mass = cfg.material.density * 4.0 / 3.0 * np.pi * radius**3
        f = functools.partial(jnp.asarray, dtype=self.dtype)
        return Particles(
            radius=f(radius), mass=f(mass), inertia=f(0.4 * mass * radius**2),
            species=jnp.asarray(inflow.species, jnp.int32),
            release_step=jnp.asarray(np.ceil(inflow.release_time / dt - 1e-9), jnp.int32),
            release_time=f(inflow.release_time), parking=f(self.parking))

    def init(self, inflow, capacity=None):
        """Particles, the state at t = 0 (every particle waiting behind the face) and its list."""
        if len(inflow) != self.n:
            raise ValueError(f"inflow has {len(inflow)} particles, the engine was built for {self.n}")
        particles = self.particles(inflow)
        position = inflow.position - inflow.release_time[:, None] * inflow.velocity
        n, f = self.n, functools.partial(jnp.asarray, dtype=self.dtype)
        pairs, cells = capacity or self.capacity
        nbrs = neighbors.allocate(self.neighbor_fn, self.grid, f(position), pairs, cells)
        zeros = jnp.zeros((n, 3), self.dtype)
        state = State(
            position=f(position), velocity=f(inflow.velocity), spin=zeros, force=zeros, torque=zeros,
            pair_history=jnp.zeros((nbrs.idx.shape[1], 3), self.dtype),
            wall_history=jnp.zeros((n, 2, 3), self.dtype),
            status=jnp.full((n,), WAITING, jnp.int32), exit_time=jnp.full((n,), jnp.nan, self.dtype),
            exit_velocity=jnp.full((n, 3), jnp.nan, self.dtype), step=jnp.zeros((), jnp.int32),
            n_rebuilds=jnp.zeros((), jnp.int32), fault_step=jnp.full((), -1, jnp.int32),
            fault_particle=jnp.full((), -1, jnp.int32),
            fault_speed=jnp.zeros((), self.dtype), contact_overflow=jnp.zeros((), bool))
        return particles, state, nbrs

    def grow_lists(self, overflowed_nbrs, factor=GROWTH):
        """More room where `overflowed_nbrs` ran out (pairs, for lists of its size, or places in
        a row of cells; a batch of lists counts as one); the engine keeps it for its later runs.
        Returns the new `list_sizes` of that size. For overflow recovery."""
        n_held = overflowed_nbrs.reference_position.shape[-2]
        code = int(np.bitwise_or.reduce(np.ravel(jax.device_get(overflowed_nbrs.error.code))))
        if code & partition.PEC.NEIGHBOR_LIST_OVERFLOW:
            self.pair_rooms[n_held] = int(overflowed_nbrs.max_occupancy * factor) + 1
        if code & partition.PEC.CELL_LIST_OVERFLOW:
            self.row_capacity = int(overflowed_nbrs.cell_list_capacity * factor) + 1
        return self.list_sizes(n_held)

    def fit(self, state, nbrs):
        """`state` and the list of every particle `nbrs` (a batch: leading axes) with the sizes of
        `capacity` once a list grew: its pairs padded to the room of every size (the history with
        zeros), and the room per row of cells. For overflow recovery."""
        pairs, cells = self.capacity
        more = pairs - nbrs.idx.shape[-1]
        if more > 0:
            lead = nbrs.idx.ndim - 2
            nbrs = nbrs.set(idx=jnp.pad(nbrs.idx, ((0, 0),) * (lead + 1) + ((0, more),), constant_values=self.n),
                            max_occupancy=pairs)
            state = state.set(pair_history=jnp.pad(state.pair_history, ((0, 0),) * lead + ((0, more), (0, 0))))
        return state, nbrs.set(cell_list_capacity=cells)

    def step_parts(self, particles, gravity, model=None, contact_capacity=None, play=None):
        """advance(state), needs_rebuild(state, nbrs), rebuild(state, nbrs), interact(state, nbrs)
        of one case, for `step_with_rebuild` (a batch vmaps them); `model` and `contact_capacity`
        default to the engine's (gradients.py passes materials traced from parameters); `play`
        (N,) marks the particles in play (in_play.py; default all): only those count for a rebuild."""
        model = self.model if model is None else model
        capacity = self.contact_capacity if contact_capacity is None else contact_capacity
        grid = self.grid

        def movable(state):
            moving = state.status <= FLOWING
            return moving if play is None else moving & (play | (state.status == FLOWING))

        return (
            lambda state: advance(state, particles, model),
            lambda state, nbrs: neighbors.needs_rebuild(state.position, nbrs.reference_position,
                                                       movable(state), grid),
            lambda state, nbrs: neighbors.rebuild(self.neighbor_fn.update, nbrs, state.pair_history,
                                                  state.position, grid, capacity),
            lambda state, nbrs: interact(state, particles, nbrs.idx, gravity, model, capacity))

    def step(self, state, nbrs, particles, gravity):
        """One full step, with the list rebuilt in between when it must be."""
        state, nbrs, _ = step_with_rebuild(state, nbrs, *self.step_parts(particles, gravity))
        return state, nbrs

    def subsets(self, state, particles, horizon, everyone=False, active=None):
        """The `in_play.Subset`s of a chunk of `horizon` s from `state` and `particles`, batched
        along a leading axis (host work on the (C, N) arrays); `active` as in_play.subsets."""
        status, z, velocity_z, radius = jax.device_get((state.status, state.position[..., 2],
                                                        state.velocity[..., 2], particles.radius))
        return in_play.subsets(status, z, velocity_z, radius, horizon, self.face_z, everyone, active)

    def chunk(self, state, nbrs, particles, angle_deg, last_step, everyone=False):
        """Up to records_per_chunk records of record_every steps (none past `last_step`) on the
        particles in play (`everyone`: every waiting particle in play); `nbrs` is the list of
        the whole state. Returns the whole state and its list, the subset's list (for its
        overflow codes), whether a particle out of play came within reach (`in_play.reached`:
        rerun with `everyone`) and the samples."""
        steps = min(self.records_per_chunk * self.record_every, int(last_step) - int(state.step))
        batch = self.subsets(*jax.tree_util.tree_map(lambda x: x[None], (state, particles)), steps * self.model.dt,
                             everyone)
        subset = in_play.Subset(*(field[0] for field in batch))
        return self.compiled_chunk(len(subset.index))(state, nbrs, particles, subset, angle_deg, last_step)

    def compiled_chunk(self, size):
        """The jitted chunk on subsets of `size` particles (one compilation per size, contact
        room and list sizes)."""
        key = (size, self.contact_room(size), self.list_sizes(size))
        if key not in self.compiled:
            self.compiled[key] = jax.jit(functools.partial(self._chunk, contact_room=key[1], list_sizes=key[2]))
        return self.compiled[key]

    def _chunk(self, state, nbrs, particles, subset, angle_deg, last_step, contact_room, list_sizes):
        gravity = chute.gravity(jnp.asarray(angle_deg, self.dtype))
        part, part_particles, part_nbrs = in_play.gather(state, particles, nbrs, subset.index, *list_sizes)
        parts = self.step_parts(part_particles, gravity, contact_capacity=contact_room, play=subset.in_play)

        def step(carry):
            part, part_nbrs, reached = carry
            part, part_nbrs, _ = step_with_rebuild(part, part_nbrs, *parts)
            return part, part_nbrs, reached | in_play.reached(part, part_particles, subset.limit)

        def one_record(carry, _):
            carry = steps_until(step, lambda c: c[0].step, carry, self.record_every, last_step)
            return carry, sample(carry[0], part_particles, len(self.config.species), self.model.dt,
                                 self.config.run.snapshot_every > 0, subset)

        (part, part_nbrs, reached), samples = lax.scan(one_record, (part, part_nbrs, jnp.zeros((), bool)), None,
                                                       length=self.records_per_chunk)
        state, nbrs = in_play.scatter(state, nbrs, part, part_nbrs, subset.index, self.model.dt)
        return state, nbrs, part_nbrs, reached, samples


def steps_until(step_fn, step_of, carry, n, last_step):
    """`n` steps of `step_fn` on carry, or fewer if `step_of(carry)` reaches `last_step` first.
    A `lax.while_loop`: a `lax.cond` per step around the step copied the whole carry (~12 % of
    the step on CPU)."""
    stop = jnp.minimum(step_of(carry) + n, last_step)
    return lax.while_loop(lambda c: step_of(c) < stop, step_fn, carry)


def step_with_rebuild(state, nbrs, advance_fn, needs_rebuild_fn, rebuild_fn, interact_fn):
    """advance; rebuild the list (and carry the history) if `needs_rebuild_fn` says so, in one
    `lax.cond` on a scalar; interact. Returns (state, nbrs, whether it rebuilt)."""
    state = advance_fn(state)
    need = needs_rebuild_fn(state, nbrs)
    nbrs, history = lax.cond(need, lambda: rebuild_fn(state, nbrs), lambda: (nbrs, state.pair_history))
    state = state.set(pair_history=history, n_rebuilds=state.n_rebuilds + need.astype(jnp.int32))
    return interact_fn(state, nbrs), nbrs, need


def sample(state: State, particles: Particles, n_species, dt, snapshot=False, subset=None):
    """One series sample: time, counts, mean velocity of the particles in the chute (total and per
    species; NaN where none); with `snapshot`, also every particle's status, position (m),
    velocity (m/s) and spin (rad/s) under "snapshot" (`snapshot_frames` keeps those asked for).
    On a chunk's `subset` (in_play.Subset) the counts include the particles not held, and the
    snapshot their indices `id`."""
    flowing = state.status == FLOWING
    by_species = (particles.species[:, None] == jnp.arange(n_species)[None, :]) & flowing[:, None]
    count = jnp.sum(by_species, axis=0)
    v_sum = jnp.einsum("ns,nd->sd", by_species.astype(state.velocity.dtype), state.velocity)
    n_flowing = jnp.sum(flowing)
    total = jnp.sum(jnp.where(flowing[:, None], state.velocity, 0.0), axis=0)
    ids = jnp.arange(state.status.shape[0], dtype=jnp.int32) if subset is None else subset.index
    outside = jnp.zeros(4, jnp.int32) if subset is None else jnp.asarray(subset.outside, jnp.int32)
    extra = ({"snapshot": {"status": state.status, "position": state.position, "velocity": state.velocity,
                           "spin": state.spin, "id": ids}} if snapshot else {})
    return extra | {
        "time": state.step * dt,
        "step": state.step,
        "n_in_chute": n_flowing,
        "n_inserted": jnp.sum(state.status != WAITING) + outside[1] + outside[2] + outside[3],
        "n_exited": jnp.sum(state.status == EXITED) + outside[2],
        "n_lost": jnp.sum(state.status == LOST) + outside[3],
        "velocity_mean": jnp.where(n_flowing > 0, total / jnp.maximum(n_flowing, 1), jnp.nan),
        "velocity_mean_by_species": jnp.where(count[:, None] > 0, v_sum / jnp.maximum(count, 1)[:, None], jnp.nan),
    }


def snapshot_frames(snapshot, steps, every, particles, dt):
    """The particle snapshots among one chunk's records: those at a multiple of `every` steps,
    each with only the particles in the chute. `snapshot` holds (records, N, ...) arrays (host),
    `steps` the records' steps, `particles` every particle's. Returns a list of frames: time (s),
    step, and per particle in the chute its index `id`, position (m), velocity (m/s), spin (rad/s),
    species and radius (m), in the order of `id`."""
    frames = []
    for r in np.flatnonzero(np.asarray(steps) % every == 0):
        flowing = np.flatnonzero(snapshot["status"][r] == FLOWING)
        ids = np.asarray(snapshot["id"][r])[flowing]
        frames.append({"time": int(steps[r]) * dt, "step": int(steps[r]), "id": ids.astype(np.int32),
                       **{k: np.asarray(snapshot[k][r])[flowing] for k in ("position", "velocity", "spin")},
                       "species": np.asarray(particles.species)[ids],
                       "radius": np.asarray(particles.radius)[ids]})
    return frames


def run_case(engine: Engine, inflow, angle_deg, progress=False, label=""):
    """Run one case to the end (or t_end, or a fault); returns (final state, particles, series,
    info); info["snapshots"] holds the particle snapshots (`snapshot_frames`) when asked for, and
    info["chunks"] each kept chunk's last step, wall seconds and rebuilds so far."""
    cfg = engine.config
    n_steps = math.ceil(cfg.run.t_end / cfg.run.dt - 1e-9)
    particles, state, nbrs = engine.init(inflow)
    records = []
    info = {"n_overflows": 0, "n_reach_reruns": 0, "fault": None, "compile_s": 0.0, "snapshots": [], "chunks": []}
    bar = _progress(progress, n_steps, label)
    t0 = time.perf_counter()
    everyone = False           # after a chunk that `reached` out of play: rerun it with every waiting particle
    try:
        while int(state.step) < n_steps:
            t_chunk = time.perf_counter()
            state_new, nbrs_new, part_nbrs, reached, samples = engine.chunk(state, nbrs, particles, angle_deg,
                                                                            n_steps, everyone)
            if neighbors.overflowed(part_nbrs):
                info["n_overflows"] += 1
                engine.grow_lists(part_nbrs)
                state, nbrs = engine.fit(state, nbrs)
                continue
            if bool(state_new.contact_overflow):
                info["n_overflows"] += 1
                engine.grow_contacts(part_nbrs.reference_position.shape[0])
                continue
            if bool(reached):
                info["n_reach_reruns"] += 1
                everyone = True
                continue
            everyone = False
            samples = jax.device_get(samples)
            if int(state_new.fault_step) >= 0:
                info["fault"] = _fault_message(state_new, state, cfg.run.dt, engine.model.max_speed)
                break  # keep the state and records of the last good chunk boundary
            fresh = np.diff(np.concatenate([[int(state.step)], samples["step"]])) > 0  # none past the end
            info["chunks"].append({"step": int(state_new.step), "wall_s": time.perf_counter() - t_chunk,
                                   "n_rebuilds": int(state_new.n_rebuilds)})
            state, nbrs = state_new, nbrs_new
            snapshot = samples.pop("snapshot", None)
            if snapshot is not None:
                info["snapshots"] += snapshot_frames({k: v[fresh] for k, v in snapshot.items()},
                                                     samples["step"][fresh], cfg.run.snapshot_every,
                                                     particles, cfg.run.dt)
            records.append({k: v[fresh] for k, v in samples.items()})
            if bar is not None:
                bar.update(int(state.step) - bar.n)
                bar.set_postfix_str(f"t={float(samples['time'][-1]):.3f}s in_chute={int(samples['n_in_chute'][-1])}")
            if not np.any(np.asarray(state.status) <= FLOWING):
                break
    finally:
        if bar is not None:
            bar.total = bar.n  # the run may end before t_end: show it as done
            bar.refresh()
            bar.close()
    info["wall_time_s"] = time.perf_counter() - t0
    info["capacity"] = (int(nbrs.max_occupancy), int(nbrs.cell_list_capacity))
    info["contact_capacity"] = engine.contact_capacity
    series = {k: np.concatenate([r[k] for r in records]) for k in records[0]} if records else {}
    return state, particles, series, info


def snapshot_tree(frames):
    """The `snapshots` group of a run (results.py writes it): `time` (T,) s, `step` (T,) and one
    subgroup per frame, 00000, 00001, ... ({} without frames)."""
    if not frames:
        return {}
    tree = {"time": np.array([f["time"] for f in frames]), "step": np.array([f["step"] for f in frames])}
    tree.update({f"{k:05d}": frame for k, frame in enumerate(frames)})
    return tree


def _fault_message(faulty, kept, dt, max_speed):
    """The message of a fault in `faulty` (a state past it); `kept` is the last good state."""
    step, i, speed = int(faulty.fault_step), int(faulty.fault_particle), float(faulty.fault_speed)
    return (f"run stopped: particle {i} blew up at step {step} (t = {step * dt:.6f} s): speed {speed:.4g} m/s "
            f"(NaN or above the bound {max_speed:.3g} m/s); results are kept up to t = {int(kept.step) * dt:.6f} s")


def _progress(progress, total, label):
    if not progress:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=label or "jaxchute", unit="step", file=sys.stderr, mininterval=1.0,
                dynamic_ncols=True)


def simulate(config, angle_deg=None, seed=None, progress=False) -> Results:
    """Run the case of `config` at `angle_deg` (default chute.angle_deg) with the inflow of
    `seed` (default insertion.seed); returns `Results`. A fault (NaN, blow-up) stops the run:
    the results up to there are returned with `completed = False` and the reason in `message`."""
    angle = config.chute.angle_deg if angle_deg is None else float(angle_deg)
    seed = config.insertion.seed if seed is None else int(seed)
    config = dataclasses.replace(config, chute=dataclasses.replace(config.chute, angle_deg=angle),
                                 insertion=dataclasses.replace(config.insertion, seed=seed))
    engine = engine_for(config)
    inflow = make_inflow(config, seed=seed)
    state, particles, series, info = run_case(engine, inflow, angle, progress, f"{angle:g} deg seed {seed}")
    return collect(config, state, particles, series, info)


def collect(config, state, particles, series, info) -> Results:
    """Results of a finished (or stopped) run from its final state and samples."""
    status = np.asarray(state.status)
    exited = np.flatnonzero(status == EXITED)
    exited = exited[np.argsort(np.asarray(state.exit_time)[exited], kind="stable")]
    species = np.asarray(particles.species)
    diameters = np.array([s.diameter for s in config.species])
    large = len(config.species) - 1
    inserted = status != WAITING
    volume = diameters[species] ** 3
    phi_bar = float(volume[inserted & (species == large)].sum() / max(volume[inserted].sum(), 1e-300))
    exit_time = np.asarray(state.exit_time, np.float64)[exited]
    summary = observables.summarize_exits(exit_time, diameters[species[exited]], species[exited] == large,
                                          phi_bar, config.analysis.bin_width)
    n_steps = int(state.step)
    completed = info["fault"] is None and not np.any(status <= FLOWING)
    message = info["fault"] or ("completed: every particle has left the chute" if completed
                                else f"stopped at t_end = {config.run.t_end} s with particles still in the chute")
    return Results(
        angle_deg=config.chute.angle_deg, seed=config.insertion.seed, config_toml=config_to_toml(config),
        n_inserted=int(inserted.sum()), n_exited=len(exited), n_lost=int((status == LOST).sum()),
        segregation_intensity=float(summary["segregation_intensity"]),
        segregation_intensity_weighted=float(summary["segregation_intensity_weighted"]),
        segregation_noise_floor=float(summary["segregation_noise_floor"]),
        segregation_noise_floor_weighted=float(summary["segregation_noise_floor_weighted"]),
        exit_time=exit_time, exit_species=species[exited].astype(np.int32),
        exit_velocity=np.asarray(state.exit_velocity, np.float64)[exited],
        exit_release_time=np.asarray(particles.release_time, np.float64)[exited],
        series=series, bins=summary["bins"], snapshots=snapshot_tree(info.get("snapshots", [])),
        extra_attrs={"message": message, "completed": completed, "n_steps": n_steps,
                     "simulated_time_s": n_steps * config.run.dt, "wall_time_s": info["wall_time_s"],
                     "n_rebuilds": int(state.n_rebuilds), "n_overflows": info["n_overflows"],
                     "neighbor_capacity": info["capacity"][0], "cell_capacity": info["capacity"][1],
                     "contact_capacity": info["contact_capacity"],
                     "phi_bar": phi_bar, "precision": config.run.precision})
