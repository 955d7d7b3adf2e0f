"""The chute as a domain: the study's half-pipe of radius Rc about the z axis from z = 0 to
z = L, closed at z = 0 (walls.py), or the meshes of `chute.mesh` (mesh.py), inclined by an angle
that enters only through gravity (the walls never move); particles enter through the insertion
face and leave through the exit plane z = L.

    domain = chute.domain(config, dtype, n, depth)

Frame (docs/physics.md): x cross-stream, y normal to the floor (up = +y), z downstream.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from jaxchute import mesh, neighbors, sizes
from jaxchute.domain import ALL_PAIRS_MAX, Domain, chute_layout, list_reach
from jaxchute.walls import EndWall, HalfPipe

GRAVITY = 9.81  # m/s^2, as in the reference decks
# a mesh's candidate facets: those within a particle's radius plus this fraction of the list skin
# (fewer candidates a step than with the whole skin, found again twice as often; docs/measurements.md)
FACET_SKIN_PER_SKIN = 0.5


def gravity_of(config, angle_deg=None):
    """Gravity (3,) m/s^2 in the chute frame of a config, in float64 on the host: [gravity]
    vector where given, else that of `angle_deg` (default chute.angle_deg)."""
    if config.gravity.vector:
        return np.asarray(config.gravity.vector, np.float64)
    theta = np.deg2rad(float(config.chute.angle_deg if angle_deg is None else angle_deg))
    return GRAVITY * np.array([0.0, -np.cos(theta), np.sin(theta)])


def gravity(angle_deg):
    """Gravity (m/s^2) in the chute frame for a chute inclined by angle_deg to the horizontal."""
    theta = jnp.deg2rad(angle_deg)
    return GRAVITY * jnp.stack([jnp.zeros_like(theta), -jnp.cos(theta), jnp.sin(theta)])


def walls(radius: float, length: float) -> tuple:
    """The chute's walls (walls.py): the half-pipe, then the closed top end."""
    return (HalfPipe(radius, length), EndWall(radius))


def max_speed(config, extent: float = 0.0, wall_speed: float = 0.0) -> float:
    """Speed (m/s) above which a particle has blown up.

    No particle can gain more than the potential energy of a fall over the chute's length and
    height, or over the meshes' `extent` (m, their box's diagonal) where larger,
    v_fall = sqrt(2 |g| h), plus its insertion speed and the fastest moving wall's `wall_speed`.
    Collisions can concentrate energy, so allow three times that; an unstable contact (dt too
    large, a deep overlap) throws particles out at speeds of overlap/dt, orders of magnitude
    beyond it.
    """
    height = max(config.chute.length + 2 * config.chute.radius, extent)
    if config.collection.enabled:  # and on into the box below the exit
        height += config.collection.drop
    g = float(np.linalg.norm(config.gravity.vector)) if config.gravity.vector else GRAVITY
    fall = math.sqrt(2 * g * height)
    return 3.0 * (fall + float(np.linalg.norm(config.insertion.velocity)) + wall_speed)


def exit_plane(config) -> tuple[tuple, float]:
    """(normal (3,), offset m) of the exit plane normal . x = offset: [outlet]'s, or z = L."""
    if not config.outlet.normal:
        return (0.0, 0.0, 1.0), config.chute.length
    normal = np.asarray(config.outlet.normal, np.float64)
    normal = normal / np.linalg.norm(normal)
    return tuple(float(c) for c in normal), float(normal @ np.asarray(config.outlet.point, np.float64))


def motions(config) -> list:
    """The mesh.Motion of each file of chute.mesh ([[mesh_motion]]; None: at rest)."""
    moving = {m.file: mesh.Motion.of(m) for m in config.mesh_motion}
    return [moving.get(f) for f in config.chute.mesh]


def chute_walls(config) -> tuple:
    """(analytic walls, mesh.MeshWall or None) of `chute.walls`: the half-pipe and its end, or
    the meshes of chute.mesh (checked against the insertion face)."""
    if config.chute.walls != "mesh":
        return walls(config.chute.radius, config.chute.length), None
    skin = FACET_SKIN_PER_SKIN * list_reach(config.species)[1]
    facets = mesh.MeshWall.of(
        mesh.load_meshes(config.chute.mesh),
        sizes.largest(config.species) / 2 + skin,
        motions(config),
        config.run.t_end,
        skin,
    )
    mesh.check_face(facets.mesh, config)
    return (), facets


def domain(config, dtype, n: int, column_depth: float, box=None) -> Domain:
    """The chute's Domain for `n` particles waiting in a column `column_depth` (m) deep behind the
    insertion face, its grid in `dtype`; `box`: the experiment's box below the exit
    (collection.Box), or None. A particle is lost over the half-pipe's rim; with a mesh, once it
    leaves the grid's box (the meshes' bounds plus two list cutoffs)."""
    pipe_walls, facets = chute_walls(config)
    all_walls = pipe_walls + (box.walls if box else ())
    all_pairs = bool(box) and n <= ALL_PAIRS_MAX
    grid, parking = chute_layout(config, all_walls + ((facets,) if facets else ()), n, column_depth, all_pairs)
    normal, offset = exit_plane(config)
    extent, wall_speed = 0.0, 0.0
    if facets:
        lo, hi = facets.bounds()
        extent = float(np.linalg.norm(hi - lo))
        wall_speed = mesh.fastest(facets)
    grid = grid._replace(origin=grid.origin.astype(dtype), size=grid.size.astype(dtype))
    row_capacity = neighbors.row_capacity_estimate(grid, sizes.smallest(config.species) / 2)
    if box:
        row_capacity = min(row_capacity, n + 2)  # a row never holds more than every particle
    return Domain(
        kind="collection" if box else "mesh" if facets else "half-pipe",
        walls=all_walls,
        mesh=facets,
        grid=grid,
        parking=parking,
        face_z=config.chute.insertion_z,
        max_speed=max_speed(config, extent, wall_speed),
        row_capacity=row_capacity,
        exit_at=offset,
        exit_normal=normal,
        rim_radius=math.inf if facets else config.chute.radius,
        rest_speed=box.rest_speed if box else None,
    )
