"""Walls behind one interface: the half-pipe and the closed top end of the chute.

A wall is a surface; a sphere of radius r centred at p touches it when the distance d from p to
the nearest point q of the surface is below r. The contact's overlap is r - d and its normal
(from the wall to the particle) is (p - q) / d. This is what LIGGGHTS's mesh walls compute
facet by facet (its 64-facet STL half-pipe differs from the exact cylinder by a sagitta of
1.5e-5 m); the rim of the half-pipe (the lines x = +-Rc, y = 0) acts as an edge, like the
mesh's boundary edges.

Every wall gives

    contact(position, radius) -> (overlap (...,) m, normal (..., 3))
    listed: bool              -- few particles touch it at a time: evaluate it on a contact
                                 list of the touching particles (room grown on overflow)
    near(position, radius, flowing) -> scalar bool, or None
                              -- a cheap test whether any particle can touch it this step
                                 (the wall is skipped otherwise); None: always evaluated
    triangles(segments) -> (T, 3, 3) m  -- a mesh of the surface, for STL export

Frame (docs/physics.md): x cross-stream, y normal to the floor (up = +y), z downstream.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from jaxchute.contact import dot


def _contact(position, radius, nearest):
    gap = position - nearest
    distance = jnp.sqrt(jnp.maximum(dot(gap, gap), 1e-30))
    return radius - distance, gap / distance[..., None]


def _semicircle(radius: float, n: int) -> np.ndarray:
    """n + 1 points (x, y) of the lower half circle, from (-R, 0) to (R, 0)."""
    phi = np.linspace(np.pi, 2 * np.pi, n + 1)
    return np.stack([radius * np.cos(phi), radius * np.sin(phi)], axis=1)


@dataclass(frozen=True)
class HalfPipe:
    """The half-pipe {x^2 + y^2 = Rc^2, y <= 0, 0 <= z <= L} (m)."""

    radius: float
    length: float
    name: str = "half_pipe"
    listed: bool = True

    def contact(self, position, radius):
        """The nearest point: for y <= 0 the point on the circle below the centre, for y > 0 the
        nearer rim edge (+-Rc, 0)."""
        x, y, z = position[..., 0], position[..., 1], position[..., 2]
        rho = jnp.sqrt(jnp.maximum(x * x + y * y, 1e-30))
        below = y <= 0
        side = jnp.where(x >= 0, 1.0, -1.0)
        qx = jnp.where(below, self.radius * x / rho, side * self.radius)
        qy = jnp.where(below, self.radius * y / rho, 0.0)
        qz = jnp.clip(z, 0.0, self.length)
        return _contact(position, radius, jnp.stack([qx, qy, qz], axis=-1))

    def near(self, position, radius, flowing):
        return None

    def triangles(self, segments: int) -> np.ndarray:
        """2 * segments triangles: `segments` flat facets around the half circle, along z."""
        ring = _semicircle(self.radius, segments)
        tris = []
        for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:]):
            a, b = (x0, y0, 0.0), (x1, y1, 0.0)
            c, d = (x1, y1, self.length), (x0, y0, self.length)
            tris += [(a, b, c), (a, c, d)]
        return np.asarray(tris, float)


@dataclass(frozen=True)
class EndWall:
    """The closed top end of the chute: the half-disc z = 0, y <= 0, rho <= Rc (m)."""

    radius: float
    name: str = "end_wall"
    listed: bool = False

    def contact(self, position, radius):
        x, y = position[..., 0], jnp.minimum(position[..., 1], 0.0)
        rho = jnp.sqrt(jnp.maximum(x * x + y * y, 1e-30))
        shrink = jnp.minimum(1.0, self.radius / rho)
        nearest = jnp.stack([x * shrink, y * shrink, jnp.zeros_like(x)], axis=-1)
        return _contact(position, radius, nearest)

    def near(self, position, radius, flowing):
        """Only a flowing particle within its radius of z = 0 can touch it."""
        return jnp.any(flowing & (position[:, 2] < radius))

    def triangles(self, segments: int) -> np.ndarray:
        """`segments` triangles fanning out from the centre of the half-disc."""
        ring = _semicircle(self.radius, segments)
        centre = (0.0, 0.0, 0.0)
        return np.asarray([(centre, (x0, y0, 0.0), (x1, y1, 0.0))
                           for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:])], float)
