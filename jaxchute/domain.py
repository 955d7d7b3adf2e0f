"""Where a case's particles flow (`Domain`): its walls, the box of its lists, where they wait and
enter, how they leave, and what ends a run.

    domain = chute.domain(config, dtype, n, depth)        # the study's half-pipe, or a mesh chute
    domain = collection.domain(config, dtype, n, depth)   # a chute and the experiment's box below it
    domain = periodic_bed.domain(config, dtype)           # the periodic bed

A domain is static (no traced values). The model holds one (model.Model.domain); the step asks
it what becomes of each particle (`leaving`), the driver whether a case has ended (`ended`). A new
device (a drum, a hopper) is a module that builds a Domain, and a line in model.build's choice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxchute import neighbors, sizes
from jaxchute.state import FLOWING, WAITING

SKIN_PER_RADIUS = 1.0  # neighbour-list skin, in units of the smallest radius
PARKING_SPACING = 1.05  # parking lattice spacing, in units of the list cutoff
ALL_PAIRS_MAX = 64  # up to this many particles around a collection box share one list of all pairs


@dataclass(frozen=True, eq=False)
class Domain:
    """The static geometry of a case, in the chute frame (x across, y up from the floor, z
    downstream; m).

    kind: what it is ("half-pipe", "mesh", "collection", "periodic bed"); walls: the analytic
    walls (walls.py), each with `surfaces` contact-state slots per particle; mesh: the facets
    (mesh.MeshWall), whose K slots come after the walls', or None; grid: the lists' box
    (neighbors.Grid; a
    particle outside it is lost; periodic along its periodic axes); parking (N, 3): where a
    particle goes once it has left, one list cutoff from any other; face_z: the insertion face,
    behind which particles wait; exit_normal (3,), a unit vector, and exit_at (m): the exit plane (the outlet),
    exit_normal . x = exit_at, crossed along exit_normal (exit_at inf: none; a chute's is
    z = L); rim_radius: a particle
    farther than this from the axis above the floor's level is lost (the half-pipe's open rim;
    inf: no rim); n_frozen: the first n_frozen particles are fixed (the periodic bed's base);
    rest_speed (m/s): None when a particle that exits leaves the flow and a run ends once none
    is waiting or flowing; else an exit is the first crossing of the exit plane, the particle flies on,
    and a run ends once all in play rest past the exit slower than this (the collection box);
    max_speed (m/s): faster is a blow-up; row_capacity: the particles per row of three cells
    the lists first make room for.
    """

    kind: str
    walls: tuple
    mesh: object
    grid: neighbors.Grid
    parking: np.ndarray
    face_z: float
    max_speed: float
    row_capacity: int
    exit_at: float = math.inf
    exit_normal: tuple = (0.0, 0.0, 1.0)
    rim_radius: float = math.inf
    n_frozen: int = 0
    rest_speed: float | None = None

    @property
    def all_pairs(self) -> bool:
        """The lists' box is one cell: every pair listed, no rebuild ever needed."""
        return self.grid.cutoff >= float(np.max(self.grid.size))

    def along(self, position, xp=jnp):
        """(...,) m: the coordinate of `position` (..., 3) along the exit plane's normal (the
        plane is along = exit_at); along an axis, that coordinate itself (no rounding)."""
        n = np.asarray(self.exit_normal, np.float64)
        axis = np.flatnonzero(n)
        if len(axis) == 1 and abs(n[axis[0]]) == 1.0:
            return position[..., axis[0]] if n[axis[0]] > 0 else -position[..., axis[0]]
        return xp.sum(position * xp.asarray(n, position.dtype), axis=-1)  # exit_normal is a unit vector

    def beyond(self, position, xp=jnp):
        """(...,) m: how far past the exit plane `position` (..., 3) lies (negative: short of it)."""
        return self.along(position, xp) - self.exit_at

    @property
    def wall_slots(self) -> int:
        """Contact-state slots per particle of the analytic walls (the mesh's come after)."""
        return sum(w.surfaces for w in self.walls)


def list_reach(species) -> tuple[float, float]:
    """(cutoff, skin) m of the neighbour lists: two of the largest radii a particle can have plus
    the skin, SKIN_PER_RADIUS of the smallest radius."""
    skin = SKIN_PER_RADIUS * sizes.smallest(species) / 2
    return 2 * (sizes.largest(species) / 2) + skin, skin


def chute_layout(config, walls, n_particles, column_depth, all_pairs=False):
    """(grid, parking (N, 3)) of a chute: the grid covers `walls` (each with `bounds()`), the
    column of particles waiting behind the insertion face (`column_depth` m upstream) and
    parking, a lattice past the exit one list cutoff apart, where parked particles have no
    neighbours and fill no cell of the flow. The box's top is 3 cm above the insertion face, as
    the reference deck's domain (a particle thrown higher is lost). With `all_pairs` (a few
    dozen beads over a collection box, whose grid would be ~1e6 cells) the cutoff is the grid's
    diagonal instead: one cell, a list of all N (N-1)/2 pairs that never needs a rebuild."""
    cutoff, skin = list_reach(config.species)
    wall_lo = np.min([w.bounds()[0] for w in walls], axis=0)
    wall_hi = np.max([w.bounds()[1] for w in walls], axis=0)
    if config.outlet.point:  # the outlet plane's point lies in the box
        wall_lo = np.minimum(wall_lo, config.outlet.point)
        wall_hi = np.maximum(wall_hi, config.outlet.point)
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
    if all_pairs:
        cutoff = 1.01 * float(np.linalg.norm(hi - lo))
        skin = cutoff - sizes.largest(config.species)
    return neighbors.Grid(lo, hi - lo, float(cutoff), float(skin)), parking


def over_the_rim(position, rim_radius):
    """True for particles knocked over the open rim (y > 0 and |x| > rim_radius): lost."""
    return (position[..., 1] > 0) & (jnp.abs(position[..., 0]) > rim_radius)


class Leaving(NamedTuple):
    """What becomes of the particles in a step (N,): `exits`, crossed the exit plane, at
    `fraction` of the step; `lost`, left the domain elsewhere; `gone`, leave the flow now."""

    exits: jnp.ndarray
    fraction: jnp.ndarray
    lost: jnp.ndarray
    gone: jnp.ndarray


def leaving(domain: Domain, old, position, flowing, exit_time) -> Leaving:
    """Exits and losses of the flowing particles that moved from `old` to `position` (N, 3)
    (m); `exit_time` (N,) NaN where a particle has not exited yet. Lost: outside the grid's box,
    or over the rim short of the exit plane (past it there is no rim)."""
    c_old, c_new = domain.along(old), domain.along(position)
    exits = flowing & (c_new >= domain.exit_at)
    if domain.rest_speed is not None:  # the first crossing is the exit; the particle flies on
        exits = exits & (c_old < domain.exit_at) & jnp.isnan(exit_time)
    fraction = (domain.exit_at - c_old) / jnp.where(exits, c_new - c_old, 1.0)
    lo = domain.grid.origin
    hi = domain.grid.origin + domain.grid.size
    outside = jnp.any((position < lo) | (position >= hi), axis=-1)
    rim = over_the_rim(position, domain.rim_radius) & (c_new < domain.exit_at)
    lost = flowing & ~exits & (rim | outside)
    gone = lost if domain.rest_speed is not None else exits | lost
    return Leaving(exits, fraction, lost, gone)


def at_rest(status, past, velocity, rest_speed: float) -> bool:
    """True when no particle waits and every one still in play (FLOWING) is `past` the exit
    plane (N,) and slower than rest_speed (m/s). Host arrays (N, ...)."""
    status = np.asarray(status)
    flowing = status == FLOWING
    speed2 = np.sum(np.asarray(velocity, np.float64) ** 2, axis=-1)
    return bool(not np.any(status == WAITING) and np.all(~flowing | (past & (speed2 < rest_speed**2))))


def ended(domain: Domain, status, position, velocity) -> bool:
    """Whether a case's run is over (host arrays of one case): no particle waiting or flowing,
    or with `rest_speed`, all at rest past the exit (`at_rest`)."""
    if not np.any(np.asarray(status) <= FLOWING):
        return True
    if domain.rest_speed is None:
        return False
    return at_rest(status, domain.beyond(np.asarray(position), np) > 0, velocity, domain.rest_speed)
