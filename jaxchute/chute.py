"""The chute: a half-pipe of radius Rc about the z axis from z = 0 to z = L, closed at z = 0.

Frame (physics.md): x cross-stream, y normal to the floor (up = +y), z downstream. The angle
enters only through gravity, so the walls never move.

Each wall is a surface; a sphere of radius r centred at p touches it when the distance d from p
to the nearest point q of the surface is below r. The contact's overlap is r - d and its normal
(from the wall to the particle) is (p - q) / d. This is what LIGGGHTS's mesh walls compute
facet by facet (its 64-facet STL half-pipe differs from the exact cylinder by a sagitta of
1.5e-5 m); the rim of the half-pipe (the lines x = +-Rc, y = 0) acts as an edge, like the
mesh's boundary edges.
"""
from __future__ import annotations

import jax.numpy as jnp

GRAVITY = 9.81  # m/s^2, as in the reference decks


def gravity(angle_deg):
    """Gravity (m/s^2) in the chute frame for a chute inclined by angle_deg to the horizontal."""
    theta = jnp.deg2rad(angle_deg)
    return GRAVITY * jnp.stack([jnp.zeros_like(theta), -jnp.cos(theta), jnp.sin(theta)])


def _contact(position, radius, nearest):
    gap = position - nearest
    distance = jnp.sqrt(jnp.maximum(jnp.sum(gap * gap, axis=-1), 1e-30))
    return radius - distance, gap / distance[..., None]


def pipe_contact(position, radius, pipe_radius, length):
    """Overlap (m) and normal of spheres (position (..., 3), radius (...)) with the half-pipe.

    The nearest point of the half-pipe surface {x^2 + y^2 = Rc^2, y <= 0, 0 <= z <= L}: for
    y <= 0 the point on the circle below the centre, for y > 0 the nearer rim edge (+-Rc, 0).
    """
    x, y, z = position[..., 0], position[..., 1], position[..., 2]
    rho = jnp.sqrt(jnp.maximum(x * x + y * y, 1e-30))
    below = y <= 0
    side = jnp.where(x >= 0, 1.0, -1.0)
    qx = jnp.where(below, pipe_radius * x / rho, side * pipe_radius)
    qy = jnp.where(below, pipe_radius * y / rho, 0.0)
    qz = jnp.clip(z, 0.0, length)
    return _contact(position, radius, jnp.stack([qx, qy, qz], axis=-1))


def end_wall_contact(position, radius, pipe_radius):
    """Overlap (m) and normal of spheres with the closed top end, the half-disc z = 0, y <= 0, rho <= Rc."""
    x, y = position[..., 0], jnp.minimum(position[..., 1], 0.0)
    rho = jnp.sqrt(jnp.maximum(x * x + y * y, 1e-30))
    shrink = jnp.minimum(1.0, pipe_radius / rho)
    nearest = jnp.stack([x * shrink, y * shrink, jnp.zeros_like(x)], axis=-1)
    return _contact(position, radius, nearest)


def over_the_rim(position, pipe_radius):
    """True for particles knocked over the open rim (y > 0 and |x| > Rc): lost to the chute."""
    return (position[..., 1] > 0) & (jnp.abs(position[..., 0]) > pipe_radius)
