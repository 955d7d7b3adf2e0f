"""Walls behind one interface: the half-pipe and the closed top end of the chute, the
rectangles of the experiment's collection box, which stands level in the lab, and the periodic
chute's floor.

A wall is a surface; a sphere of radius r centred at p touches it when the distance d from p to
the nearest point q of the surface is below r. The contact's overlap is r - d and its normal
(from the wall to the particle) is (p - q) / d. This is what LIGGGHTS's mesh walls compute
facet by facet (its 64-facet STL half-pipe differs from the exact cylinder by a sagitta of
1.5e-5 m); the rim of the half-pipe (the lines x = +-Rc, y = 0) acts as an edge, like the
mesh's boundary edges.

Every wall gives

    contact(position, radius, up) -> (overlap (...,) m, normal (..., 3))
                              -- up (3,): the unit vector against gravity in the chute frame,
                                 (0, cos theta, -sin theta); a wall fixed in the lab (LabRectangle)
                                 turns with it, the chute's walls ignore it
    listed: bool              -- few particles touch it at a time: evaluate it on a contact
                                 list of the touching particles (room grown on overflow)
    near(position, radius, flowing) -> scalar bool, or None
                              -- a cheap test whether any particle can touch it this step
                                 (the wall is skipped otherwise); None: always evaluated
    triangles(segments, up) -> (T, 3, 3) m  -- a mesh of the surface, for STL export
    bounds() -> (lower (3,), upper (3,)) m -- the box the surface lies in at any angle of
                                 0-90 degrees (the lists' box covers it)
    material: "wall" ([wall]'s contact properties) or "box" ([collection]'s restitution and
                                 friction, [wall]'s E and nu)
    surfaces: int             -- contacts a particle may have with it at once (LabBox: one per
                                 rectangle); with more than one, `contact` gives (..., K) and
                                 (..., K, 3) and the wall keeps K histories per particle

Frame (docs/physics.md): x cross-stream, y normal to the floor (up = +y), z downstream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from jaxchute.contact import dot


def _contact(position, radius, nearest):
    gap = position - nearest
    distance = jnp.sqrt(jnp.maximum(dot(gap, gap), 1e-30))
    return radius - distance, gap / distance[..., None]


PIPE_PIECE = 0.05  # m, the longest triangle side along z in the half-pipe's mesh (straight along z: no error)
# The smallest angle of a triangle of the half-pipe's mesh (deg): LIGGGHTS 3.8 warns below 0.5 deg
# ("N elements have high aspect ratio", src/surface_mesh_I.h) and refuses a mesh below 0.057 deg.
MIN_TRIANGLE_ANGLE = 1.0


def semicircle(radius: float, n: int) -> np.ndarray:
    """(n+1, 2) points of the lower semicircle (y <= 0) from (-R, 0) to (R, 0), exact at the ends
    and at the bottom (0, -R)."""
    phi = np.linspace(np.pi, 2 * np.pi, n + 1)
    xy = radius * np.column_stack([np.cos(phi), np.sin(phi)])
    xy[[0, -1], 1] = 0.0
    xy[n // 2] = (0.0, -radius)
    return xy


def half_disc(radius: float, z: float, n: int) -> np.ndarray:
    """A fan of n triangles from the axis: the half-disc y <= 0, rho <= R in the plane z (normal +z)."""
    xy = semicircle(radius, n)
    return np.array(
        [((0.0, 0.0, z), (x0, y0, z), (x1, y1, z)) for (x0, y0), (x1, y1) in zip(xy[:-1], xy[1:])], dtype=float
    )


@dataclass(frozen=True)
class HalfPipe:
    """The half-pipe {x^2 + y^2 = Rc^2, y <= 0, 0 <= z <= L} (m)."""

    radius: float
    length: float
    name: str = "half_pipe"
    listed: bool = True
    material: str = "wall"
    surfaces: int = 1

    def contact(self, position, radius, up=None):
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

    def bounds(self):
        return np.array([-self.radius, -self.radius, 0.0]), np.array([self.radius, 0.0, self.length])

    def triangles(self, segments: int, up=None) -> np.ndarray:
        """The half-pipe as `segments` flat facets around the semicircle (normals towards the
        axis). A facet, a strip of chord w along z, is cut into isosceles triangles of base
        b <= PIPE_PIECE alternately on its two long sides (half-triangles at the ends), whose
        smallest angle atan(2 w / b) is at least MIN_TRIANGLE_ANGLE: half as many triangles as
        cutting rectangles of length b/2 along their diagonals. The vertices along every other
        edge between facets are offset by b/2, so that both facets meeting there share them."""
        xy = semicircle(self.radius, segments)
        width = 2 * self.radius * math.sin(math.pi / (2 * segments))  # m, a facet's chord
        base = min(PIPE_PIECE, 2 * width / math.tan(math.radians(MIN_TRIANGLE_ANGLE)))
        whole = np.linspace(0.0, self.length, max(1, math.ceil(self.length / base)) + 1)
        halves = np.concatenate([[0.0], (whole[:-1] + whole[1:]) / 2, [self.length]])
        tris = []
        for k, ((x0, y0), (x1, y1)) in enumerate(zip(xy[:-1], xy[1:])):
            za, zb = (whole, halves) if k % 2 == 0 else (halves, whole)
            # the last vertex reached along each side; the next triangle takes the lower next one
            # (at the end, where both are z = L, that of the side that lags behind)
            i = j = 0
            while i < len(za) - 1 or j < len(zb) - 1:
                a, b = (x0, y0, za[i]), (x1, y1, zb[j])
                if j == len(zb) - 1 or (i < len(za) - 1 and (za[i + 1], za[i]) <= (zb[j + 1], zb[j])):
                    tris.append((a, (x0, y0, za[i + 1]), b))
                    i += 1
                else:
                    tris.append((a, (x1, y1, zb[j + 1]), b))
                    j += 1
        return np.array(tris, dtype=float)


@dataclass(frozen=True)
class EndWall:
    """The closed top end of the chute: the half-disc z = 0, y <= 0, rho <= Rc (m)."""

    radius: float
    name: str = "end_wall"
    listed: bool = False
    material: str = "wall"
    surfaces: int = 1

    def contact(self, position, radius, up=None):
        x, y = position[..., 0], jnp.minimum(position[..., 1], 0.0)
        rho = jnp.sqrt(jnp.maximum(x * x + y * y, 1e-30))
        shrink = jnp.minimum(1.0, self.radius / rho)
        nearest = jnp.stack([x * shrink, y * shrink, jnp.zeros_like(x)], axis=-1)
        return _contact(position, radius, nearest)

    def near(self, position, radius, flowing):
        """Only a flowing particle within its radius of z = 0 can touch it."""
        return jnp.any(flowing & (position[:, 2] < radius))

    def bounds(self):
        return np.array([-self.radius, -self.radius, 0.0]), np.array([self.radius, 0.0, 0.0])

    def triangles(self, segments: int, up=None) -> np.ndarray:
        """`segments` triangles fanning out from the axis (normal +z)."""
        return half_disc(self.radius, 0.0, segments)


@dataclass(frozen=True)
class Floor:
    """The periodic chute's flat floor y = `height` (m), unbounded in x and z: it holds up any
    particle that slips between the frozen spheres of the rough base. Listed: a few such
    particles touch it, but in most steps one does (its law on every particle, when one was
    near, was ~12 % of a step of the dense bed)."""

    height: float
    extent: tuple  # (x_lo, x_hi, z_lo, z_hi) m: the periodic box, for bounds and triangles
    name: str = "floor"
    listed: bool = True
    material: str = "wall"
    surfaces: int = 1

    def contact(self, position, radius, up=None):
        nearest = position.at[..., 1].set(self.height)
        return _contact(position, radius, nearest)

    def near(self, position, radius, flowing):
        return None

    def bounds(self):
        x_lo, x_hi, z_lo, z_hi = self.extent
        return np.array([x_lo, self.height, z_lo]), np.array([x_hi, self.height, z_hi])

    def triangles(self, segments: int = 1, up=None) -> np.ndarray:
        """Two triangles over the periodic box (normal +y)."""
        x_lo, x_hi, z_lo, z_hi = self.extent
        y = self.height
        a, b, c, d = (x_lo, y, z_lo), (x_hi, y, z_lo), (x_hi, y, z_hi), (x_lo, y, z_hi)
        return np.array([(a, c, b), (a, d, c)], dtype=float)


def lab_axes(up):
    """The lab's axes in the chute frame, (3, 3) rows e_x (across), e_h (horizontal,
    downstream), e_v (vertical, up), from up = (0, cos theta, -sin theta)."""
    up = jnp.asarray(up)
    zero, one = jnp.zeros_like(up[1]), jnp.ones_like(up[1])
    return jnp.stack([jnp.stack([one, zero, zero]), jnp.stack([zero, -up[2], up[1]]), jnp.stack([zero, up[1], up[2]])])


def up_of(angle_deg: float) -> np.ndarray:
    """up (3,) of a chute inclined by angle_deg: the unit vector against gravity, chute frame."""
    theta = math.radians(angle_deg)
    return np.array([0.0, math.cos(theta), -math.sin(theta)])


@dataclass(frozen=True)
class LabRectangle:
    """A rectangle fixed in the lab, given in lab coordinates (X across, H horizontal downstream,
    V vertical up; m) about `pivot`, a point of the chute frame (the exit's lowest point
    (0, -Rc, L): the lab frame turns about it with the angle). It is perpendicular to the lab
    axis `normal_axis` (0: X, 1: H, 2: V) at centre[normal_axis] and spans centre +- half along
    the other two axes (in their order). Two-sided, zero thickness; its edges act as edges."""

    pivot: tuple
    centre: tuple
    normal_axis: int
    half: tuple
    name: str = "box"
    listed: bool = True
    material: str = "box"
    surfaces: int = 1

    def _in_plane(self):
        return [a for a in range(3) if a != self.normal_axis]

    def contact(self, position, radius, up):
        axes = lab_axes(up).astype(position.dtype)  # (3, 3): rows e_x, e_h, e_v
        offset = position - jnp.asarray(self.pivot, position.dtype)
        lab = [sum(offset[..., k] * axes[a, k] for k in range(3)) for a in range(3)]
        nearest_lab = [None, None, None]
        nearest_lab[self.normal_axis] = jnp.full_like(lab[0], self.centre[self.normal_axis])
        for a, h in zip(self._in_plane(), self.half):
            nearest_lab[a] = jnp.clip(lab[a], self.centre[a] - h, self.centre[a] + h)
        nearest = jnp.asarray(self.pivot, position.dtype) + sum(nearest_lab[a][..., None] * axes[a] for a in range(3))
        return _contact(position, radius, nearest)

    def near(self, position, radius, flowing):
        return None

    def corners(self, up) -> np.ndarray:
        """(4, 3) m: the corners in the chute frame, in order around the rectangle."""
        (a, b), (ha, hb) = self._in_plane(), self.half
        axes = np.asarray(lab_axes(np.asarray(up, float)))
        out = []
        for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            lab = np.array(self.centre, float)
            lab[a] += sa * ha
            lab[b] += sb * hb
            out.append(np.asarray(self.pivot, float) + lab @ axes)
        return np.array(out)

    def bounds(self):
        """Over every angle of 0-90 degrees (sampled every 0.25 degree, within 1e-5 of exact
        for sides below 1 m; the lists' box has a margin of cutoffs around it)."""
        points = np.concatenate([self.corners(up_of(a)) for a in np.linspace(0.0, 90.0, 361)])
        return points.min(axis=0), points.max(axis=0)

    def triangles(self, segments: int, up) -> np.ndarray:
        """Two triangles at the angle of `up`."""
        c = self.corners(up)
        return np.array([(c[0], c[1], c[2]), (c[0], c[2], c[3])], dtype=float)


@dataclass(frozen=True)
class LabBox:
    """Several LabRectangles as one wall (the collection box: floor, sides, dividers): their
    contacts are found together, (..., K), and evaluated on one contact list, where K walls of
    their own would each gather, evaluate and scatter a list per step."""

    rectangles: tuple
    name: str = "box"
    listed: bool = True
    material: str = "box"

    @property
    def surfaces(self) -> int:
        return len(self.rectangles)

    def contact(self, position, radius, up):
        parts = [r.contact(position, radius, up) for r in self.rectangles]
        return jnp.stack([o for o, _ in parts], axis=-1), jnp.stack([n for _, n in parts], axis=-2)

    def near(self, position, radius, flowing):
        return None

    def bounds(self):
        lo, hi = zip(*(r.bounds() for r in self.rectangles))
        return np.min(lo, axis=0), np.max(hi, axis=0)

    def triangles(self, segments: int, up) -> np.ndarray:
        return np.concatenate([r.triangles(segments, up) for r in self.rectangles])
