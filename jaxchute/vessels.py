"""What the vessels' users measure (numpy, on the host): a hopper's discharge and a rotating
drum's bed, from a run's exits or its particle snapshots (jaxchute's or LIGGGHTS's dumps).

    rate = discharge_rate(exit_time, exit_mass)               # kg/s, the steady part of a discharge
    w = beverloo(1500.0, 0.02, 0.0027)                        # kg/s, Beverloo's correlation
    angle = repose_angle(position[:, :2], radius)             # deg, a drum's free surface
    s_r = radial_segregation(position[:, :2], small)          # a drum's core of fines

A drum's cross-section is the plane of its axis's normal: positions (n, 2) m, x across and y up
(gravity -y), the drum turning about z.
"""

from __future__ import annotations

import numpy as np

GRAVITY = 9.81  # m/s^2
BEVERLOO_C = 0.58  # Beverloo et al. (1961), Chem. Eng. Sci. 15, 260: C = 0.58 for a flat-bottomed bin
BEVERLOO_K = 1.4  # the empty annulus, k d: k = 1.4 for spheres (Nedderman et al. 1982's review: 1.2-1.6)


def discharge_rate(exit_time, exit_mass, window=(0.2, 0.8)) -> float:
    """The steady discharge rate (kg/s): the least-squares slope of the mass that has left
    against time, over the exits between the `window` fractions of the total mass (the start
    and the end of a discharge are not steady). NaN with fewer than 3 exits in the window."""
    order = np.argsort(exit_time)
    t, m = np.asarray(exit_time, float)[order], np.cumsum(np.asarray(exit_mass, float)[order])
    if len(t) == 0:
        return float("nan")
    share = m / m[-1]
    inside = (share >= window[0]) & (share <= window[1])
    if np.sum(inside) < 3:
        return float("nan")
    return float(np.polyfit(t[inside], m[inside], 1)[0])


def beverloo(bulk_density: float, orifice: float, diameter: float, c=BEVERLOO_C, k=BEVERLOO_K, g=GRAVITY) -> float:
    """Beverloo's mass discharge rate (kg/s) through a circular orifice of diameter `orifice`
    (m): W = C rho_b sqrt(g) (D0 - k d)^(5/2), rho_b the bulk density (kg/m^3), d the beads'
    diameter (m; of a mixture, its mean)."""
    return float(c * bulk_density * np.sqrt(g) * max(orifice - k * diameter, 0.0) ** 2.5)


def fines_share(exit_time, exit_mass, small, edges) -> np.ndarray:
    """The small species' share of the mass leaving in each time bin (edges (B + 1,) s); NaN in
    a bin where nothing leaves."""
    t, m, small = np.asarray(exit_time, float), np.asarray(exit_mass, float), np.asarray(small, bool)
    total, _ = np.histogram(t, edges, weights=m)
    fines, _ = np.histogram(t[small], edges, weights=m[small])
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, fines / total, np.nan)


def surface(position, radius, width: float | None = None) -> np.ndarray:
    """The indices of a bed's free-surface particles in a drum's cross-section (position (n, 2)
    m, radius (n,) m): the highest top (y + r) in each column of `width` (default: two largest
    diameters) across x."""
    position, radius = np.asarray(position, float), np.asarray(radius, float)
    width = 4 * float(np.max(radius)) if width is None else width
    column = np.floor(position[:, 0] / width).astype(int)
    top = position[:, 1] + radius
    out = []
    for c in np.unique(column):
        members = np.flatnonzero(column == c)
        out.append(members[np.argmax(top[members])])
    return np.array(out, int)


def repose_angle(position, radius, middle: float = 0.6) -> float:
    """The dynamic angle of repose (deg) of a drum's bed: the slope of a line fitted to its
    free surface (`surface`) over the `middle` share of its width across x, positive where the
    surface rises along +x (a drum turning anticlockwise about +z lifts its bed at +x)."""
    top = surface(position, radius)
    x, y = np.asarray(position, float)[top, 0], (np.asarray(position, float)[top, 1] + np.asarray(radius)[top])
    lo, hi = np.quantile(x, [(1 - middle) / 2, (1 + middle) / 2])
    keep = (x >= lo) & (x <= hi)
    if np.sum(keep) < 3:
        return float("nan")
    return float(np.degrees(np.arctan(np.polyfit(x[keep], y[keep], 1)[0])))


def surface_speed(position, velocity, radius) -> float:
    """The mean speed (m/s) in the cross-section's plane of a drum's free-surface particles."""
    top = surface(position, radius)
    return float(np.mean(np.linalg.norm(np.asarray(velocity, float)[top, :2], axis=1)))


def cross_section(position, axis, point, up) -> np.ndarray:
    """Positions (n, 3) m carried into a drum's cross-section (n, 2) m about its `axis` through
    `point`: y along `up`'s part normal to the axis, x along y x axis (x across, y up, the drum
    turning about z for a positive rpm)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    y = np.asarray(up, float) - (np.asarray(up, float) @ axis) * axis
    y /= np.linalg.norm(y)
    x = np.cross(y, axis)
    offset = np.asarray(position, float) - np.asarray(point, float)
    return np.stack([offset @ x, offset @ y], axis=1)


def bed(config, position, radius, small, in_bed) -> dict:
    """A turning drum's bed at the end of a run ({} without a turning [[mesh_motion]]): its
    radial segregation index and dynamic angle of repose (deg) in the cross-section of the
    first turning mesh, of the particles `in_bed` (n,) bool (position (n, 3) m, radius (n,) m,
    small (n,) bool)."""
    turning = [m for m in config.mesh_motion if m.rpm != 0]
    if not turning or not np.any(in_bed):
        return {}
    from jaxchute.chute import gravity_of

    m = turning[0]
    section = cross_section(np.asarray(position)[in_bed], m.axis, m.point, -gravity_of(config))
    return {
        "radial_segregation": radial_segregation(section, np.asarray(small)[in_bed]),
        "repose_angle_deg": repose_angle(section, np.asarray(radius)[in_bed]),
    }


def radial_segregation(position, small) -> float:
    """A drum's radial segregation index: (mean distance of the large beads from the bed's
    centroid - that of the small ones) / the mean distance of all, in the cross-section
    (position (n, 2) m). 0 for a mixed bed, > 0 when the fines gather in a core."""
    position, small = np.asarray(position, float), np.asarray(small, bool)
    distance = np.linalg.norm(position - position.mean(axis=0), axis=1)
    if small.all() or not small.any():
        return float("nan")
    return float((distance[~small].mean() - distance[small].mean()) / distance.mean())
