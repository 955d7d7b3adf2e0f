"""Triangle-mesh walls from STL files, with the sphere-facet contact of LIGGGHTS 3.8.

    mesh = load_meshes(["walls.stl", "end.stl"])       # Mesh: facets of every file, welded
    wall = MeshWall.of(mesh, reach)                     # the model's mesh wall (Model.mesh)

The contact of a sphere (centre p, radius r) with a facet is its nearest point q on the
triangle, classified as on the face, on an edge or at a corner (`nearest`); the overlap is
r - |p - q| and the normal (p - q) / |p - q| (facets are two-sided). The rules that decide
which facet contacts count are LIGGGHTS 3.8's (tri_mesh_I.h `resolveTriSphereContactBary`,
surface_mesh_I.h `buildNeighbours` / `handleSharedEdge` / `handleCorner`,
fix_contact_history_mesh_I.h `handleContact`), precomputed per facet here:

- an edge shared by facets that are not coplanar (|n_a . n_b| <= COPLANAR) is active on the
  facet of the highest index only, a shared edge between coplanar facets on neither, a
  boundary edge on its facet; a corner is active on the facet of the highest index among
  those around it, unless two of its edges are colinear or none of them is active. A contact
  on an inactive edge or corner does not count (another facet holds it, or the surface is
  smooth there);
- face contacts always count, except a new face contact next to a coplanar facet that
  already touches the sphere (the contact just moved across the flat seam: one contact);
- a new face contact takes the history of the sphere's open contact with a coplanar facet
  sharing a node (the contact slid onto the next facet of a flat region); a contact that
  moves across a fold starts afresh, as in LIGGGHTS.

"Coplanar facets sharing a node" is taken here as "facets of one flat region" (`flat_groups`,
joined through such neighbours): among the few facets within one sphere's reach the two differ
only where one step carries a contact across a whole facet of a flat region.

LIGGGHTS classifies a corner region by its vertex unless the angle there is obtuse (and its
test keeps only the last vertex's obtuseness); here the nearest point is always exact, which
differs only where the nearest point lies on an edge next to a corner region.

A mesh may move (`Motion`, config [[mesh_motion]], LIGGGHTS's `fix move/mesh`): it turns about
an axis and translates, rigidly, and from `remove_at` it is gone (a hopper's plug). Each such
mesh is a "group" of facets welded among themselves only. A moving group's facets are kept in
their rest frame (where they are at t = 0): a particle is carried into each group's rest frame
(`rest_positions`), found its facets there and touches them there, so the facet table, the
nearest points and the LIGGGHTS rules are those of a mesh at rest; the contact's normal and gap
are turned back into the chute frame, and the wall's velocity at the contact point,
Omega x (q - c(t)) + v, is taken from the particle's (step.wall_forces). The tangential history
is kept in the chute frame and projected onto the current tangent plane each step, as LIGGGHTS's
surface model does for a moving mesh. The bodies' rates (Omega, v) may be a case's own
(`Rates`, traced in model.CaseInputs): one program runs a drum at several speeds.

Each particle carries the facets within its radius plus the wall's skin (`MeshWall.skin`, a
fraction of the list skin: chute.FACET_SKIN_PER_SKIN), `facets` (N, K), built
from a table of the facets near each cell of a grid over the mesh (`FacetCells`): a rebuild
tests every particle against the facets of its cell only, never every facet; a step tests
its K candidates. The candidates stay valid while no particle has moved more than the skin
since their build (`needs_rebuild`), in the rest frame of every group.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxchute import neighbors
from jaxchute.config import ConfigError

COPLANAR = 1.0 - 1e-5  # |n_a . n_b| above this: coplanar facets (LIGGGHTS's default curvature, ~0.26 deg)
WELD = 1e-9  # m: vertices closer than this are one node
FACE_EPS = 1e-8  # barycentric tolerance of a face contact, as LIGGGHTS's mesh precision (1e-8)
MAX_CELLS = 2_000_000  # the facet table's grid: cells grow until there are at most this many
MAX_FACETS = 2_000_000  # facets of all meshes together
# the facet table's width: the facets listed by all but this share of its cells that list any
# (the wider cells' surplus in a spill table, tested by the few particles in such cells only)
WIDE_SHARE = 0.01
# the facet table's cells grown by the reach and this fraction of the mesh's extent: a float32
# distance (rounded to ~1e-7 of the positions) never finds a facet the table left out
TABLE_SLACK = 1e-6


@dataclass(frozen=True, eq=False)
class Mesh:
    """Facets of one or more STL files in the chute frame (m).

    triangles (T, 3, 3); nodes (T, 3): the welded vertex index of each corner; part (T,): the
    file each facet came from; files: their paths; sha256, counts, lower, upper: per file."""

    triangles: np.ndarray
    nodes: np.ndarray
    part: np.ndarray
    files: tuple
    sha256: tuple
    counts: tuple
    lower: tuple
    upper: tuple

    @property
    def n(self) -> int:
        return len(self.triangles)

    def bounds(self):
        return self.triangles.reshape(-1, 3).min(axis=0), self.triangles.reshape(-1, 3).max(axis=0)

    def provenance(self) -> list[dict]:
        """Per file: path, sha256, facet count and bounds (m), for the results file."""
        return [
            {"file": str(f), "sha256": s, "n_triangles": int(c), "lower": [*map(float, lo)], "upper": [*map(float, hi)]}
            for f, s, c, lo, hi in zip(self.files, self.sha256, self.counts, self.lower, self.upper)
        ]


@dataclass(frozen=True)
class Motion:
    """A rigid motion of a mesh (config.MeshMotion): from `start` (s) a turn at `omega` (rad/s)
    about the unit `axis` through `point` (m), the axis carried at `velocity` (m/s); at rest
    before `start`; gone from `remove_at` (s; inf: never)."""

    axis: tuple = (0.0, 0.0, 1.0)
    point: tuple = (0.0, 0.0, 0.0)
    omega: float = 0.0
    velocity: tuple = (0.0, 0.0, 0.0)
    start: float = 0.0
    remove_at: float = math.inf

    @classmethod
    def of(cls, m) -> Motion:
        axis = np.asarray(m.axis, np.float64)
        return cls(
            tuple(axis / np.linalg.norm(axis)),
            tuple(m.point),
            2.0 * math.pi * m.rpm / 60.0,
            tuple(m.velocity),
            m.start,
            m.remove_at if m.remove_at > 0 else math.inf,
        )

    @property
    def moves(self) -> bool:
        return self.omega != 0.0 or any(v != 0.0 for v in self.velocity)

    @property
    def path(self) -> Motion:
        """The motion without its rates (omega, velocity) and removal: what a compiled program
        fixes; those are a case's (`Rates`)."""
        return dataclasses.replace(self, omega=0.0, velocity=(0.0, 0.0, 0.0), remove_at=math.inf)

    def placement(self, time, dtype, omega=None, velocity=None):
        """(rotation (3, 3), centre (3,)) at `time` (s, traced): a rest point x0 is at
        rotation (x0 - point) + centre, centre = point + velocity (t - start); `omega` (rad/s)
        and `velocity` (3,) m/s: a case's rates (traced; default the motion's own)."""
        omega = self.omega if omega is None else omega
        velocity = jnp.asarray(self.velocity if velocity is None else velocity, dtype)
        tau = jnp.maximum(jnp.asarray(time, dtype) - self.start, 0.0)
        return turned(jnp.asarray(self.axis, dtype), omega * tau), jnp.asarray(self.point, dtype) + tau * velocity

    def rates(self, time, dtype, omega=None, velocity=None):
        """(angular velocity (3,) rad/s, velocity (3,) m/s) of the mesh at `time` (zero before
        start); `omega`, `velocity`: as `placement`."""
        omega = self.omega if omega is None else omega
        velocity = jnp.asarray(self.velocity if velocity is None else velocity, dtype)
        going = (jnp.asarray(time, dtype) >= self.start).astype(dtype)
        return going * omega * jnp.asarray(self.axis, dtype), going * velocity

    def swept(self, lower, upper, points, duration: float):
        """(lower, upper) m: a box holding `points` (n, 3) wherever the motion takes them within
        `duration` (s) of `start`: each point's circle about the axis (its exact box), moved along
        the translation."""
        lower, upper = np.array(lower, np.float64), np.array(upper, np.float64)
        if self.omega != 0.0:
            a, p = np.asarray(self.axis), np.asarray(self.point)
            along = (points - p) @ a
            centre = p + along[:, None] * a
            radius = np.linalg.norm(points - centre, axis=1)
            spread = radius[:, None] * np.sqrt(np.maximum(1.0 - a * a, 0.0))
            lower, upper = (
                np.minimum(lower, (centre - spread).min(axis=0)),
                np.maximum(upper, (centre + spread).max(axis=0)),
            )
        shift = np.asarray(self.velocity) * duration
        return np.minimum(lower, lower + shift), np.maximum(upper, upper + shift)


class Rates(NamedTuple):
    """A case's rates of the mesh's bodies (traced, model.CaseInputs.mesh_rates): each body's
    turning rate omega (B,) rad/s about its axis and its velocity (B, 3) m/s once it has
    started, and the time it is removed, remove_at (B,) s (inf: never). The rest of a motion
    (axis, point, start) is the compiled program's."""

    omega: jnp.ndarray
    velocity: jnp.ndarray
    remove_at: jnp.ndarray

    def still(self) -> Rates:
        """The bodies held where they are at rest and never removed (a fill's settle)."""
        return Rates(jnp.zeros_like(self.omega), jnp.zeros_like(self.velocity), jnp.full_like(self.remove_at, jnp.inf))


def turned(axis, angle):
    """The rotation matrix (3, 3) by `angle` (rad) about the unit `axis` (Rodrigues' formula)."""
    x, y, z = axis[0], axis[1], axis[2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])])
    return jnp.eye(3, dtype=k.dtype) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def read_stl(path, key: str = "chute.mesh") -> np.ndarray:
    """(T, 3, 3) float64 facets of an ASCII or binary STL file (numpy-stl's reader). Bad files
    raise ConfigError naming `key` and the path: missing, not STL, no facets, non-finite or
    degenerate (zero-area) triangles."""
    from stl import mesh as stl_mesh  # numpy-stl: reads both ASCII and binary STL

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{key}: {str(path)!r} is not a file; allowed: paths of STL files")
    try:
        triangles = np.asarray(stl_mesh.Mesh.from_file(str(path)).vectors, dtype=np.float64)
    except Exception as error:  # numpy-stl raises several kinds on a file that is not STL
        raise ConfigError(f"{key}: {str(path)!r} is not an STL file ({type(error).__name__}: {error})") from None
    if triangles.size == 0:
        raise ConfigError(f"{key}: {str(path)!r} has no facets; allowed: an STL file of at least one triangle")
    if not np.all(np.isfinite(triangles)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(triangles), axis=(1, 2)))[0])
        raise ConfigError(f"{key}: {str(path)!r} facet {bad} has a non-finite vertex; allowed: finite coordinates (m)")
    area2 = np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)
    longest = np.max(np.linalg.norm(triangles - np.roll(triangles, 1, axis=1), axis=2), axis=1)
    degenerate = area2 <= 1e-12 * np.maximum(longest, 1e-300) ** 2
    if np.any(degenerate):
        bad = int(np.flatnonzero(degenerate)[0])
        raise ConfigError(
            f"{key}: {str(path)!r} facet {bad} is degenerate (its corners are colinear or coincide); "
            "allowed: triangles of non-zero area"
        )
    return triangles


def load_meshes(paths, key: str = "chute.mesh") -> Mesh:
    """The facets of every STL file in `paths`, their nodes welded across files."""
    parts, digests, counts, lowers, uppers = [], [], [], [], []
    for path in paths:
        triangles = read_stl(path, key)
        parts.append(triangles)
        digests.append(hashlib.sha256(Path(path).read_bytes()).hexdigest())
        counts.append(len(triangles))
        lowers.append(triangles.reshape(-1, 3).min(axis=0))
        uppers.append(triangles.reshape(-1, 3).max(axis=0))
    triangles = np.concatenate(parts)
    if len(triangles) > MAX_FACETS:
        raise ConfigError(f"{key}: {len(triangles)} facets in all; allowed: at most {MAX_FACETS}")
    return Mesh(
        triangles=triangles,
        nodes=weld(triangles),
        part=np.repeat(np.arange(len(parts)), counts).astype(np.int32),
        files=tuple(str(p) for p in paths),
        sha256=tuple(digests),
        counts=tuple(counts),
        lower=tuple(lowers),
        upper=tuple(uppers),
    )


def weld(triangles: np.ndarray) -> np.ndarray:
    """(T, 3) node index of each corner: corners within WELD (m) of each other are one node
    (rounded to a lattice of WELD, then matched)."""
    keys = np.round(triangles.reshape(-1, 3) / WELD).astype(np.int64)
    _, nodes = np.unique(keys, axis=0, return_inverse=True)
    return nodes.reshape(-1, 3).astype(np.int32)


def unit_normals(triangles: np.ndarray) -> np.ndarray:
    n = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def active_features(triangles: np.ndarray, nodes: np.ndarray):
    """(edge_active (T, 3), corner_active (T, 3)) bool by LIGGGHTS 3.8's rules (module doc).
    Edge k of a facet runs from its corner k to corner k+1."""
    t = len(triangles)
    normal = unit_normals(triangles)
    edge_active = np.ones((t, 3), bool)
    a, b = nodes, np.roll(nodes, -1, axis=1)
    lo, hi = np.minimum(a, b).ravel(), np.maximum(a, b).ravel()
    facet = np.repeat(np.arange(t), 3)
    order = np.lexsort((facet, hi, lo))
    lo, hi, facet_sorted, flat = lo[order], hi[order], facet[order], order
    start = np.flatnonzero(np.r_[True, (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])])
    end = np.r_[start[1:], len(lo)]
    for s, e in zip(start, end):
        if e - s < 2:
            continue  # a boundary edge: active on its facet
        members = facet_sorted[s:e]
        cosines = np.abs(normal[members] @ normal[members].T)
        np.fill_diagonal(cosines, 0.0)
        coplanar = np.any(cosines > COPLANAR)
        keep = None if coplanar else members.max()
        for m, f in zip(members, flat[s:e]):
            edge_active[m, f % 3] = m == keep
    corner_active = np.zeros((t, 3), bool)
    node_facets: dict[int, list] = {}
    for f in range(t):
        for k in range(3):
            node_facets.setdefault(int(nodes[f, k]), []).append((f, k))
    for around in node_facets.values():
        directions, any_active = [], False
        for f, k in around:
            tri = triangles[f]
            for other, edge in ((k + 1) % 3, k), ((k + 2) % 3, (k + 2) % 3):  # the two edges at corner k
                d = tri[other] - tri[k]
                directions.append(d / np.linalg.norm(d))
                any_active |= bool(edge_active[f, edge])
        d = np.array(directions)
        cos = d @ d.T
        np.fill_diagonal(cos, 0.0)
        colinear = np.any(cos < -COPLANAR)  # two edges along one line, opposite ways: a flat node
        if any_active and not colinear:
            f_max, k_max = max(around)
            corner_active[f_max, k_max] = True
    return edge_active, corner_active


def flat_groups(triangles: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """(T,) int32: the flat region of each facet, facets joined where they share a node and are
    coplanar (|n_a . n_b| > COPLANAR), as LIGGGHTS's coplanar node-neighbours, taken transitively."""
    t = len(triangles)
    normal = unit_normals(triangles)
    parent = np.arange(t)

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    order = np.argsort(nodes.ravel(), kind="stable")
    facet = (order // 3)[None]
    node = nodes.ravel()[order]
    start = np.flatnonzero(np.r_[True, node[1:] != node[:-1]])
    for s, e in zip(start, np.r_[start[1:], len(node)]):
        around = facet[0, s:e]
        cosine = np.abs(normal[around] @ normal[around].T)
        for a, b in zip(*np.nonzero(np.triu(cosine > COPLANAR, 1))):
            ra, rb = root(around[a]), root(around[b])
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    return np.array([root(i) for i in range(t)], np.int32)


def nearest(p, a, ab, ac, face_eps=FACE_EPS, xp=jnp):
    """Nearest point q (..., 3) of the triangles (a, a + ab, a + ac) to points p (..., 3), and
    its feature (...,) int: 0 on the face, 1 + k on edge k (corner k to k+1), 4 + k at corner k.

    The face when the projection's barycentric coordinates are all >= -face_eps, else the
    nearest of the three edges' nearest points (clamped to their ends: a corner). `xp`: jax.numpy
    (traced) or numpy (on the host)."""
    _dot = lambda x, y: xp.sum(x * y, axis=-1)  # noqa: E731
    ap = p - a
    d00, d01, d11 = _dot(ab, ab), _dot(ab, ac), _dot(ac, ac)
    d20, d21 = _dot(ap, ab), _dot(ap, ac)
    denom = d00 * d11 - d01 * d01
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    u = 1.0 - v - w
    inside = (u >= -face_eps) & (v >= -face_eps) & (w >= -face_eps)
    q_face = a + v[..., None] * ab + w[..., None] * ac
    corners = (a, a + ab, a + ac)
    best_q = best_d2 = best_feature = None
    for k in range(3):
        s0, s1 = corners[k], corners[(k + 1) % 3]
        e = s1 - s0
        t = xp.clip(_dot(p - s0, e) / _dot(e, e), 0.0, 1.0)
        q = s0 + t[..., None] * e
        d2 = _dot(p - q, p - q)
        feature = xp.where(t <= 0.0, 4 + k, xp.where(t >= 1.0, 4 + (k + 1) % 3, 1 + k)).astype(xp.int32)
        if best_d2 is None:
            best_q, best_d2, best_feature = q, d2, feature
        else:
            closer = d2 < best_d2
            best_q = xp.where(closer[..., None], q, best_q)
            best_d2 = xp.where(closer, d2, best_d2)
            best_feature = xp.where(closer, feature, best_feature)
    q = xp.where(inside[..., None], q_face, best_q)
    return q, xp.where(inside, 0, best_feature)


@dataclass(frozen=True, eq=False)
class FacetCells:
    """A grid of cubic cells (m) over the mesh's box grown by `reach`, and per cell the facets
    within `reach` of some point of it (ascending): those within reach plus half the cell's
    diagonal of its centre that meet the cell grown by reach (and TABLE_SLACK).

    `table` holds the first facets of every cell's list, as many as all but WIDE_SHARE of the
    cells that list any hold (padded with T); the few wide cells that list more (around a node
    where many facets meet, as a fan's centre) hold the rest in `spill`, their row there
    `wide[cell]` (S, the padding row of T, for the others)."""

    origin: np.ndarray
    cell: float
    shape: tuple
    table: np.ndarray  # (n_cells + 1, C) int32; the last row (outside the grid) holds none
    wide: np.ndarray  # (n_cells + 1,) int32
    spill: np.ndarray  # (S + 1, C_spill) int32

    def listed(self, flat) -> np.ndarray:
        """(..., C + C_spill) the whole lists of the cells `flat` (host), padded with T."""
        return np.concatenate([self.table[flat], self.spill[self.wide[flat]]], axis=-1)


def facet_cells(triangles: np.ndarray, reach: float) -> FacetCells:
    lo, hi = triangles.reshape(-1, 3).min(axis=0) - reach, triangles.reshape(-1, 3).max(axis=0) + reach
    cell = 2.0 * reach
    while np.prod(np.ceil((hi - lo) / cell)) > MAX_CELLS:
        cell *= 1.25
    shape = tuple(int(s) for s in np.maximum(1, np.ceil((hi - lo) / cell)))
    within = reach + 0.5 * math.sqrt(3.0) * cell
    a, ab, ac = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    cells_of, facets_of = [], []
    t_lo = np.floor((triangles.min(axis=1) - within - lo) / cell).astype(int)
    t_hi = np.floor((triangles.max(axis=1) + within - lo) / cell).astype(int)
    t_lo, t_hi = np.maximum(t_lo, 0), np.minimum(t_hi, np.array(shape) - 1)
    for f in range(len(triangles)):
        ix, iy, iz = (np.arange(t_lo[f, d], t_hi[f, d] + 1) for d in range(3))
        gx, gy, gz = np.meshgrid(ix, iy, iz, indexing="ij")
        idx = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
        centre = lo + (idx + 0.5) * cell
        q, _ = nearest(centre, a[f], ab[f], ac[f], xp=np)
        near = np.linalg.norm(centre - q, axis=1) <= within
        flat = np.ravel_multi_index(tuple(idx[near].T), shape)
        cells_of.append(flat)
        facets_of.append(np.full(len(flat), f))
    cells_of, facets_of = np.concatenate(cells_of), np.concatenate(facets_of)
    corner = lo + np.stack(np.unravel_index(cells_of, shape), axis=1) * cell
    grown = reach + TABLE_SLACK * float(np.abs(triangles).max(initial=0.0))
    meets = triangles_meet_box(triangles[facets_of], corner - grown, corner + cell + grown)
    cells_of, facets_of = cells_of[meets], facets_of[meets]
    n_cells = int(np.prod(shape))
    order = np.lexsort((facets_of, cells_of))
    cells_of, facets_of = cells_of[order], facets_of[order]
    count = np.bincount(cells_of, minlength=n_cells)
    listing = count[count > 0]
    width = max(1, int(np.quantile(listing, 1.0 - WIDE_SHARE, method="higher")) if len(listing) else 1)
    start = np.cumsum(count) - count
    rank = np.arange(len(cells_of)) - start[cells_of]
    table = np.full((n_cells + 1, width), len(triangles), np.int32)
    main = rank < width
    table[cells_of[main], rank[main]] = facets_of[main]
    wide_cells = np.flatnonzero(count > width)
    wide = np.full(n_cells + 1, len(wide_cells), np.int32)
    wide[wide_cells] = np.arange(len(wide_cells))
    spill = np.full(
        (len(wide_cells) + 1, int(count.max(initial=0)) - width if len(wide_cells) else 0), len(triangles), np.int32
    )
    spill[wide[cells_of[~main]], rank[~main] - width] = facets_of[~main]
    return FacetCells(lo, float(cell), shape, table, wide, spill)


@dataclass(frozen=True, eq=False)
class MeshWall:
    """The facets of a Mesh as the model's mesh wall (Model.mesh; its contact state the last K
    slots of State.wall, K = Capacities.facets).

    Arrays on the host: the active edges and corners (T, 3) bool, group (T,): each facet's flat
    region (`flat_groups`); body (T,): the rigid body it belongs to, an index of `bodies` (the
    Motion of each: the meshes that move alike, welded among themselves only); cells: the facet
    table (of the facets at rest); skin (m): a particle's candidates are the facets within its
    radius plus the skin, found again once it has moved the skin (step.step_parts); reach (m):
    the largest radius plus the skin, what the table covers; duration (s): how long the bodies
    move (for the swept bounds); material: [wall]'s contact properties (step.wall_forces)."""

    mesh: Mesh
    cells: FacetCells
    edge_active: np.ndarray
    corner_active: np.ndarray
    group: np.ndarray
    reach: float
    body: np.ndarray
    bodies: tuple = (Motion(),)
    duration: float = 0.0
    skin: float = 0.0
    material: str = "mesh"

    @classmethod
    def of(cls, mesh: Mesh, reach: float, motions=None, duration: float = 0.0, skin: float = 0.0) -> MeshWall:
        """The wall of `mesh`; `motions`: a Motion (or None: at rest) per file of the mesh;
        `duration` (s): the run's length, over which moving bodies sweep their bounds; `skin`
        (m): the candidates' skin (reach: the largest radius plus it)."""
        motions = [m or Motion() for m in (motions or [None] * len(mesh.files))]
        bodies = tuple(dict.fromkeys(motions))
        body = np.array([bodies.index(m) for m in motions], np.int32)[mesh.part]
        nodes = mesh.nodes + body[:, None] * (int(mesh.nodes.max()) + 1)  # no node shared between bodies
        edge_active, corner_active = active_features(mesh.triangles, nodes)
        cells = facet_cells(mesh.triangles, reach)
        return cls(
            mesh,
            cells,
            edge_active,
            corner_active,
            flat_groups(mesh.triangles, nodes),
            reach,
            body,
            bodies,
            duration,
            skin,
        )

    @property
    def moves(self) -> bool:
        """Some body moves: contacts are found in the bodies' rest frames."""
        return any(b.moves for b in self.bodies)

    @property
    def removable(self) -> bool:
        """Some body is removed at a time (a plug)."""
        return any(math.isfinite(b.remove_at) for b in self.bodies)

    def rates(self, motions, dtype) -> Rates:
        """The Rates of a case whose meshes move as `motions` (a Motion or None per file of the
        mesh): the bodies' own (the wall's `bodies`), with each body's rates and removal those
        of its files. ConfigError where a case's motions do not fit the bodies: a file turning
        about another axis or point or starting at another time, moving where its body is at
        rest or removed where it never is, or at rates or a removal other than its body's other
        files'."""
        motions = [m or Motion() for m in motions]
        body_of = [int(self.body[self.mesh.part == i][0]) for i in range(len(self.mesh.files))]
        omega, velocity, remove_at = [], [], []
        for k, b in enumerate(self.bodies):
            files = [i for i, j in enumerate(body_of) if j == k]
            own = [motions[i] for i in files]
            for i, m in zip(files, own):
                removed = math.isfinite(m.remove_at)
                if m.path != b.path or (m.moves and not b.moves) or (removed and not math.isfinite(b.remove_at)):
                    raise ConfigError(
                        f"mesh_motion of {self.mesh.files[i]!r}: {_described(m)} where the compiled case has "
                        f"{_described(b)}; allowed: other rpm, velocity or remove_at only, on a mesh that moves "
                        "(or is removed)"
                    )
                if (m.omega, m.velocity, m.remove_at) != (own[0].omega, own[0].velocity, own[0].remove_at):
                    names = ", ".join(repr(self.mesh.files[j]) for j in files)
                    raise ConfigError(
                        f"mesh_motion of {self.mesh.files[i]!r}: rpm {m.omega * 30 / math.pi:g}, velocity "
                        f"{list(m.velocity)}, remove_at {m.remove_at:g} apart from its body's ({names} move as "
                        "one); allowed: the same rpm, velocity and remove_at for each of them"
                    )
            omega.append(own[0].omega)
            velocity.append(own[0].velocity)
            remove_at.append(own[0].remove_at)
        return Rates(
            jnp.asarray(omega, dtype),
            jnp.asarray(np.array(velocity, np.float64).reshape(-1, 3), dtype),
            jnp.asarray(remove_at, dtype),
        )

    def bounds(self):
        """(lower, upper) m: the facets' box, wherever their motion takes them within `duration`."""
        lower, upper = self.mesh.bounds()
        for k, b in enumerate(self.bodies):
            if b.moves:
                points = self.mesh.triangles[self.body == k].reshape(-1, 3)
                lower, upper = b.swept(lower, upper, points, max(self.duration - b.start, 0.0))
        return lower, upper

    def arrays(self, dtype):
        """The per-facet arrays a step reads (in the run's precision), padded with one far
        facet at index T (never touched): corner a, edges ab and ac (T + 1, 3) at rest, group
        and body (T + 1,), active (T + 1, 7) bool of [face, edge 0-2, corner 0-2], removed_at
        (T + 1,) s."""
        tri = self.mesh.triangles
        far = np.full((1, 3), 1e6)
        a = np.concatenate([tri[:, 0], far])
        ab = np.concatenate([tri[:, 1] - tri[:, 0], [[1.0, 0.0, 0.0]]])
        ac = np.concatenate([tri[:, 2] - tri[:, 0], [[0.0, 1.0, 0.0]]])
        active = np.concatenate([np.ones((len(tri), 1), bool), self.edge_active, self.corner_active], axis=1)
        removed_at = np.array([b.remove_at for b in self.bodies])[self.body]
        return {
            "a": jnp.asarray(a, dtype),
            "ab": jnp.asarray(ab, dtype),
            "ac": jnp.asarray(ac, dtype),
            "group": jnp.asarray(np.concatenate([self.group, [-1]]), jnp.int32),
            "body": jnp.asarray(np.concatenate([self.body, [0]]), jnp.int32),
            "active": jnp.asarray(np.concatenate([active, np.zeros((1, 7), bool)]), bool),
            "removed_at": jnp.asarray(np.concatenate([removed_at, [np.inf]]), dtype),
        }


class Frames(NamedTuple):
    """The bodies' placement at a time (B, ...): rotation (B, 3, 3), centre and point (B, 3) m
    (a rest point x0 is at rotation (x0 - point) + centre), omega (B, 3) rad/s, velocity (B, 3) m/s."""

    rotation: jnp.ndarray
    centre: jnp.ndarray
    point: jnp.ndarray
    omega: jnp.ndarray
    velocity: jnp.ndarray


def _described(m: Motion) -> str:
    """A motion in a sentence (for errors)."""
    if not m.moves:
        return "no motion" + (f", removed at {m.remove_at:g} s" if math.isfinite(m.remove_at) else "")
    return (
        f"a motion about axis {[float(x) for x in m.axis]} through {[float(x) for x in m.point]} from {m.start:g} s"
        + (f", removed at {m.remove_at:g} s" if math.isfinite(m.remove_at) else "")
    )


def frames(wall: MeshWall, time, dtype, rates: Rates | None = None) -> Frames:
    """The Frames of the wall's bodies at `time` (s, traced), in `dtype`, at a case's `rates`
    (default the bodies' own)."""

    def of(k):
        return {} if rates is None else {"omega": rates.omega[k], "velocity": rates.velocity[k]}

    placed = [b.placement(time, dtype, **of(k)) for k, b in enumerate(wall.bodies)]
    moving = [b.rates(time, dtype, **of(k)) for k, b in enumerate(wall.bodies)]
    return Frames(
        jnp.stack([r for r, _ in placed]),
        jnp.stack([c for _, c in placed]),
        jnp.asarray(np.array([b.point for b in wall.bodies]), dtype),
        jnp.stack([w for w, _ in moving]),
        jnp.stack([v for _, v in moving]),
    )


def rest_positions(wall: MeshWall, position, time, rates: Rates | None = None):
    """(N, B, 3) m: each position carried into each body's rest frame at `time` (s), the bodies
    at a case's `rates` (default their own); a body at rest leaves it as it is. (N, 1, 3), the
    positions themselves, when no body moves."""
    if not wall.moves:
        return position[:, None, :]
    f = frames(wall, time, position.dtype, rates)
    out = []
    for k, b in enumerate(wall.bodies):
        if b.moves:
            out.append((position - f.centre[k]) @ f.rotation[k] + f.point[k])  # rotation^T (x - centre) + point
        else:
            out.append(position)
    return jnp.stack(out, axis=1)


def fastest(wall: MeshWall) -> float:
    """The largest speed (m/s) of a facet's point: |omega| times its farthest distance from its
    body's axis, plus the body's translation."""
    speed = 0.0
    for k, b in enumerate(wall.bodies):
        if b.moves:
            points = wall.mesh.triangles[wall.body == k].reshape(-1, 3) - np.asarray(b.point)
            off_axis = np.linalg.norm(np.cross(points, np.asarray(b.axis)), axis=1).max()
            speed = max(speed, abs(b.omega) * off_axis + float(np.linalg.norm(b.velocity)))
    return speed


def reference_width(wall: MeshWall | None) -> int:
    """The columns of State.facet_reference: a position (3) in the rest frame of each body."""
    return 3 * len(wall.bodies) if wall is not None and wall.moves else 3


def candidates(
    wall: MeshWall, position, radius, skin, room: int, spill_room: int, time=0.0, rates: Rates | None = None
):
    """(facets (N, room) int32, the most facets one particle had within reach, the most
    particles in the table's wide cells of one body): per particle the facets within its
    radius plus `skin` (m) of `position` at `time` (s; the bodies at `rates`, default their
    own), ascending within each body, padded with T; those past `room` are left out (an
    overflow when the count exceeds `room`). Each particle tests its cell's row of the table,
    the first `spill_room` of those in a wide cell its row of the spill as well (the others
    miss their spill's facets: an overflow when the particles in wide cells exceed `spill_room`)."""
    cells, t, n = wall.cells, wall.mesh.n, position.shape[0]
    f = wall.arrays(position.dtype)
    shape = jnp.asarray(cells.shape, jnp.int32)
    rest = rest_positions(wall, position, time, rates)  # (N, B, 3)
    n_bodies, spills = rest.shape[1], cells.spill.shape[1] > 0
    rows = jnp.arange(n)

    def within_reach(body, point, near, r):
        """(near (M, C), those of `body` only, padded with T; (M, C) bool: within r (M,) m plus
        the skin of `point` (M, 3) m)."""
        if n_bodies > 1:
            near = jnp.where(f["body"][near] == body, near, t)
        p = point[:, None, :]
        q, _ = nearest(p, f["a"][near], f["ab"][near], f["ac"][near])
        gap = p - q
        reach = r[:, None] + skin
        return near, (near < t) & (jnp.sum(gap * gap, axis=-1) < reach * reach)

    pieces, before, crowd = [], jnp.zeros(n, jnp.int32), jnp.zeros((), jnp.int32)  # before: each one's facets so far
    for k in range(n_bodies):
        index = jnp.floor((rest[:, k] - jnp.asarray(cells.origin, position.dtype)) / cells.cell).astype(jnp.int32)
        inside = jnp.all((index >= 0) & (index < shape), axis=-1)
        flat = jnp.where(
            inside, (index[:, 0] * shape[1] + index[:, 1]) * shape[2] + index[:, 2], cells.table.shape[0] - 1
        )
        near, within = within_reach(k, rest[:, k], jnp.asarray(cells.table)[flat], radius)
        pieces.append((rows, near, within, before))
        found = jnp.sum(within, axis=1, dtype=jnp.int32)
        if spills:
            spill_row = jnp.asarray(cells.wide)[flat]
            in_wide = spill_row < cells.spill.shape[0] - 1
            crowd = jnp.maximum(crowd, jnp.sum(in_wide, dtype=jnp.int32))
            who = jnp.nonzero(in_wide, size=spill_room, fill_value=n)[0]  # (spill_room,); n: none
            held = jnp.minimum(who, n - 1)
            spill_row = jnp.where(who < n, spill_row[held], cells.spill.shape[0] - 1)
            far, far_within = within_reach(k, rest[held, k], jnp.asarray(cells.spill)[spill_row], radius[held])
            pieces.append((who, far, far_within, before[held] + found[held]))
            found = found.at[who].add(jnp.sum(far_within, axis=1, dtype=jnp.int32), mode="drop")
        before = before + found
    # a cell's list is ascending: the facets within reach, moved to the front of the row (its spill's
    # after its table's), stay so
    ranked = jnp.full((n, room), t, jnp.int32)
    for who, near, within, start in pieces:
        place = jnp.where(within, start[:, None] + neighbors.running_count(within, axis=1) - 1, room)
        ranked = ranked.at[jnp.broadcast_to(who[:, None], near.shape), place].set(near, mode="drop")
    return ranked, jnp.max(before, initial=0), crowd


def remap(wall_state: dict, old_facets, new_facets) -> dict:
    """The mesh slots' contact state {name: (N, K, ...)} moved from `old_facets` (N, K) to the
    slots of the same facets in `new_facets` (N, K); zero where a facet is new."""
    same = old_facets[:, None, :] == new_facets[:, :, None]  # (N, new, old); padding slots carry zeros
    old = jnp.argmax(same, axis=2)  # the old slot of each new one's facet (a padding slot, or none)
    found = jnp.any(same, axis=2)

    def move(x):
        trailing = (1,) * (x.ndim - 2)
        x = jnp.take_along_axis(x, old.reshape(*old.shape, *trailing), axis=1)
        return jnp.where(found.reshape(*found.shape, *trailing), x, 0)

    return jax.tree_util.tree_map(move, wall_state)


class Touches(NamedTuple):
    """A step's candidate pairs (particle, slot of its facets) in a flat list of `room` entries,
    row-major (by particle, then by facet): who, slot (P,) int32, live (P,) bool; overlap (P,) m
    and normal (P, 3) of each, those that do not count at overlap <= 0; carry (P,) int32, the
    slot whose history a new face contact takes (-1: none); count: the live pairs (above the
    room: an overflow); on a moving mesh, the wall's velocity (P, 3) m/s at each contact point
    and its angular velocity (P, 3) rad/s (None at rest)."""

    who: jnp.ndarray
    slot: jnp.ndarray
    live: jnp.ndarray
    overlap: jnp.ndarray
    normal: jnp.ndarray
    carry: jnp.ndarray
    count: jnp.ndarray
    wall_velocity: jnp.ndarray | None = None
    wall_spin: jnp.ndarray | None = None


def contacts(
    wall: MeshWall,
    position,
    radius,
    facets,
    slot_state,
    flowing,
    room: int,
    settle_room: int,
    time=0.0,
    rates: Rates | None = None,
) -> Touches:
    """The contacts of the flowing particles with their candidate facets (N, K) at `time` (s;
    moving bodies at `rates`, default their own, and removed bodies), on a flat list
    of the real candidates (their count follows the particles near the mesh, not N K).
    `slot_state` {name: (N, K, ...)}: the slots' contact state from the last step (a contact is
    open where any of it is non-zero).

    A contact on an inactive edge or corner does not count, nor a new face contact beside a
    coplanar facet in touch (open, or new and of a lower index); a new face contact takes the
    history of an open contact of its flat region. Those rules compare a particle's face and
    open contacts, gathered in a list of `settle_room` (twice the contact lists' room: they are
    the contacts of this step and the last; at most `room`: they are among the candidates), in
    which one particle's lie within K - 1 places."""
    from jaxchute.neighbors import compact

    n, k = facets.shape
    t = wall.mesh.n
    # a row's real candidates come first (ascending, then T): entry e of the list is slot
    # e - start[who] of the particle `who` whose entries span it, `who` the number of rows
    # that end at or before e (a count of the rows' ends, not a search)
    per_row = jnp.where(flowing, jnp.sum(facets < t, axis=1), 0).astype(jnp.int32)
    end = jnp.cumsum(per_row)
    count = end[-1]
    entry = jnp.arange(room, dtype=jnp.int32)
    live = entry < count
    ends_at = jnp.zeros(room, jnp.int32).at[end].add(1, mode="drop")
    who = jnp.where(live, jnp.minimum(jnp.cumsum(ends_at), n - 1), n - 1)  # padding last: who stays sorted
    slot = jnp.where(live, entry - (end - per_row)[who], k - 1)
    facet = jnp.where(live, facets[who, slot], t)
    f = wall.arrays(position.dtype)
    p = position[who]
    wall_velocity = wall_spin = None
    if wall.moves:  # the nearest point in the facet's body's rest frame, its gap turned back
        fr = frames(wall, time, position.dtype, rates)
        body = f["body"][facet]
        rotation, centre = fr.rotation[body], fr.centre[body]
        rest = jnp.einsum("pji,pj->pi", rotation, p - centre) + fr.point[body]
        q, feature = nearest(rest, f["a"][facet], f["ab"][facet], f["ac"][facet])
        gap = jnp.einsum("pij,pj->pi", rotation, rest - q)
        wall_spin = fr.omega[body]
        wall_velocity = jnp.cross(wall_spin, p - gap - centre) + fr.velocity[body]
    else:
        q, feature = nearest(p, f["a"][facet], f["ab"][facet], f["ac"][facet])
        gap = p - q
    distance = jnp.sqrt(jnp.maximum(jnp.sum(gap * gap, axis=-1), 1e-30))
    overlap = radius[who] - distance
    active = jnp.take_along_axis(f["active"][facet], feature[:, None], axis=-1)[:, 0]
    if wall.removable:
        active &= time < (f["removed_at"][facet] if rates is None else rates.remove_at[f["body"][facet]])
    touching = live & active & (overlap > 0)
    face = touching & (feature == 0)
    kept = jnp.zeros(room, bool)
    for x in slot_state.values():
        kept |= jnp.any((x[who, slot] != 0).reshape(room, -1), axis=1)
    opened = live & kept
    group = jnp.where(live, f["group"][facet], -1)
    new_face = face & ~opened
    # the rules compare only face contacts and open contacts (of the last step): a short list
    picked, _ = compact(face | opened, settle_room)
    held = picked < who.shape[0]
    picked = jnp.where(held, picked, who.shape[0] - 1)
    r_who, r_group, r_slot = jnp.where(held, who[picked], -1), group[picked], slot[picked]
    r_face, r_opened = held & face[picked], held & opened[picked]
    r_dropped, r_carry = _coplanar_rules(r_who, r_group, r_slot, r_face, r_opened, max(k - 1, 1))
    back = jnp.where(held, picked, who.shape[0])
    dropped = jnp.zeros_like(live).at[back].set(r_dropped, mode="drop")
    carry = jnp.full(who.shape, -1, jnp.int32).at[back].set(r_carry, mode="drop")
    counted = touching & ~dropped
    carry = jnp.where(counted & new_face, carry, -1)
    overlap = jnp.where(counted, overlap, jnp.minimum(overlap, 0.0) - 1.0)
    return Touches(who, slot, live, overlap, gap / distance[:, None], carry, count, wall_velocity, wall_spin)


def _coplanar_rules(who, group, slot, face, opened, block: int):
    """(dropped, carry) of the entries of a list (S,) sorted by particle `who` (-1: none), whose
    entries of one particle lie within `block` places: dropped, a new face contact beside a
    face contact of its particle and flat region that is open or of a lower facet (the list's
    order); carry, the highest slot of an open contact of its particle and flat region (-1: none).

    The list in blocks of `block` entries, each compared with those of its own block and of the
    blocks either side: three broadcast comparisons (blocks, B, B), whatever K."""
    size = who.shape[0]
    blocks = -(-size // block)
    kind = group * 4 + 2 * face + opened  # the flat region and the flags in one number (T < 2^29)

    def padded(x, fill):
        """x (S,) as (blocks + 2, B), a block of `fill` either side."""
        return jnp.pad(x, (block, (blocks + 1) * block - size), constant_values=fill).reshape(blocks + 2, block)

    b_who, b_kind, b_slot = padded(who, -2), padded(kind, -4), padded(slot, -1)
    e_who, e_kind = b_who[1:-1, :, None], b_kind[1:-1, :, None]
    dropped = jnp.zeros((blocks, block), bool)
    carry = jnp.full((blocks, block), -1, jnp.int32)
    place = np.arange(block)
    for side, lower in ((0, True), (1, place[None, :] < place[:, None]), (2, False)):  # before, own, after
        o_who, o_kind, o_slot = (x[side : side + blocks, None, :] for x in (b_who, b_kind, b_slot))
        beside = (o_who == e_who) & (o_who >= 0) & ((o_kind >> 2) == (e_kind >> 2))
        if side == 1:
            beside &= jnp.asarray(place[None, :] != place[:, None])  # not itself
        o_face, o_opened = (o_kind & 2) > 0, (o_kind & 1) > 0
        dropped |= jnp.any(beside & o_face & (o_opened | jnp.asarray(lower)), axis=2)
        carry = jnp.maximum(carry, jnp.max(jnp.where(beside & o_opened, o_slot, -1), axis=2))
    new_face = face & ~opened
    return new_face & dropped.ravel()[:size], carry.ravel()[:size]


def needs_rebuild(position, reference, movable, skin):
    """True once a movable particle has moved more than the skin (m) since its facets were
    found: those within r + skin of the reference cover every facet it can touch until then.
    position, reference (N, 3 B): in the rest frame of each body (`rest_positions`)."""
    moved = jnp.sum((position - reference).reshape(position.shape[0], -1, 3) ** 2, axis=-1)
    return jnp.any(movable[:, None] & (moved > skin * skin))


def first_room(wall: MeshWall) -> int:
    """A first guess of the candidate facets per particle: 1.25x the 99th percentile of the
    facets within reach of the facets' centroids and edge midpoints (a run grows it where a
    particle has more, as near a node where many facets meet)."""
    tri = wall.mesh.triangles
    points = np.concatenate([tri.mean(axis=1), 0.5 * (tri + np.roll(tri, -1, axis=1)).reshape(-1, 3)])
    cells = wall.cells
    index = np.clip(np.floor((points - cells.origin) / cells.cell).astype(int), 0, np.array(cells.shape) - 1)
    near = cells.listed(np.ravel_multi_index(tuple(index.T), cells.shape))  # (S, C)
    t = wall.mesh.n
    safe = np.minimum(near, t - 1)
    q, _ = nearest(points[:, None, :], tri[safe, 0], tri[safe, 1] - tri[safe, 0], tri[safe, 2] - tri[safe, 0], xp=np)
    within = (near < t) & (np.linalg.norm(points[:, None, :] - q, axis=-1) < wall.reach)
    return max(4, math.ceil(1.25 * np.quantile(np.sum(within, axis=1), 0.99)))


def check_face(mesh: Mesh, config) -> None:
    """ConfigError if a facet cuts the insertion face: the box of insertion.face_x x face_y
    within the largest diameter of z = chute.insertion_z, where particles are released."""
    from jaxchute import sizes

    ins, z = config.insertion, config.chute.insertion_z
    d = sizes.largest(config.species)
    lo = np.array([ins.face_x[0], ins.face_y[0], z - d])
    hi = np.array([ins.face_x[1], ins.face_y[1], z + d])
    cut = np.flatnonzero(triangles_meet_box(mesh.triangles, lo, hi))
    if len(cut):
        f = int(cut[0])
        part = int(mesh.part[f])
        raise ConfigError(
            f"insertion.face_x = {list(ins.face_x)}, face_y = {list(ins.face_y)} at chute.insertion_z = {z}: "
            f"facet {f - sum(mesh.counts[:part])} of {mesh.files[part]!r} cuts the insertion face; "
            "allowed: a face clear of every facet by the largest diameter along z"
        )


def triangles_meet_box(triangles: np.ndarray, lo, hi) -> np.ndarray:
    """(T,) bool: the triangles that meet the box [lo, hi] (3,), or each its own box (T, 3)
    (separating axes: the box's three axes, the triangle's normal and the nine cross products
    of their edges)."""
    centre, half = 0.5 * (np.asarray(lo) + np.asarray(hi)), 0.5 * (np.asarray(hi) - np.asarray(lo))
    v = triangles - centre[..., None, :]  # (T, 3, 3)
    edges = np.roll(v, -1, axis=1) - v
    axes = [np.broadcast_to(np.eye(3)[k], (len(v), 3)) for k in range(3)]
    axes.append(np.cross(edges[:, 0], edges[:, 1]))
    axes += [np.cross(np.eye(3)[k], edges[:, e]) for k in range(3) for e in range(3)]
    meets = np.ones(len(v), bool)
    for axis in axes:
        p = np.einsum("tkc,tc->tk", v, axis)
        r = np.sum(np.abs(axis) * half, axis=-1)
        meets &= ~((p.min(axis=1) > r) | (p.max(axis=1) < -r))
    return meets


def write_stl(path, triangles, name: str = "mesh", ascii: bool = True) -> None:
    """Write facets (T, 3, 3) m as an STL file (numpy-stl's writer; normals from the winding)."""
    from stl import Mode
    from stl import mesh as stl_mesh

    data = np.zeros(len(triangles), dtype=stl_mesh.Mesh.dtype)
    data["vectors"] = np.asarray(triangles, dtype=np.float64)
    out = stl_mesh.Mesh(data, remove_empty_areas=False, calculate_normals=True)
    out.name = name
    out.save(str(path), mode=Mode.ASCII if ascii else Mode.BINARY)
