"""The packing of a fill (`[fill]`): a region (box or cylinder) filled with the mixture at
random without overlap, as LIGGGHTS's `fix insert/pack` fills one (numpy, no jax).

    inflow = packed_inflow(config, seed)   # count(config) particles, at rest, released at t = 0

Random sequential addition (`pack`): spheres, largest first, each at a uniform place wholly
inside the region, drawn again while it overlaps one placed before (the overlap test looks only
at the 27 cells around it, insertion's cells: O(N)). insert/pack also places spheres one by one
at random with an overlap check until the region's volume fraction (or count) is reached, and
warns when it places fewer. Random sequential addition of equal spheres jams at a solid
fraction of 0.384 (Widom 1966; Torquato, Uche & Stillinger 2006), and fewer fit near walls: a
target the packing cannot reach is a ConfigError naming the key and how far it got. The settle
that follows: filling.py.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxchute.config import AXES, ConfigError, Fill
from jaxchute.insertion import CELL_MARGIN, Inflow, _Cells, draw_particles, number_fractions

MAX_TRIES_PER_PARTICLE = 1000
"""Candidates drawn for one sphere before the packing gives up (jammed)."""


class Region(NamedTuple):
    """Where the fill goes, in the domain's frame (m): a box [lower, upper], or a cylinder of
    `radius` and `length` about the `axis` (0 x, 1 y, 2 z) through `centre`."""

    kind: str
    lower: np.ndarray
    upper: np.ndarray
    centre: np.ndarray
    axis: int
    radius: float
    length: float

    @property
    def volume(self) -> float:
        """m^3."""
        if self.kind == "box":
            return float(np.prod(self.upper - self.lower))
        return math.pi * self.radius**2 * self.length

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lowest corner, highest corner) (3,) m of the box around the region."""
        if self.kind == "box":
            return self.lower, self.upper
        half = np.full(3, self.radius)
        half[self.axis] = self.length / 2
        return self.centre - half, self.centre + half

    def draw(self, rng: np.random.Generator, r: float) -> np.ndarray:
        """A centre (3,) uniform over the places where a sphere of radius r lies wholly inside."""
        if self.kind == "box":
            return rng.uniform(self.lower + r, self.upper - r)
        rho, phi = (self.radius - r) * math.sqrt(rng.uniform()), 2 * math.pi * rng.uniform()
        along = (self.length / 2 - r) * (2 * rng.uniform() - 1)
        c = self.centre.copy()
        across = [a for a in range(3) if a != self.axis]
        c[across[0]] += rho * math.cos(phi)
        c[across[1]] += rho * math.sin(phi)
        c[self.axis] += along
        return c


def region_of(fill: Fill) -> Region:
    """The Region of a config's [fill]."""
    return Region(
        fill.region,
        np.asarray(fill.lower, float),
        np.asarray(fill.upper, float),
        np.asarray(fill.centre, float),
        AXES.index(fill.axis),
        float(fill.radius),
        float(fill.length),
    )


def count(config) -> int:
    """Particles of the fill: fill.n_particles, or as many as make fill.solid_fraction of the
    region's volume with the mixture's expected particle volume (its number fractions times each
    species' mean cube): one count per case, whatever the seed draws."""
    f = config.fill
    if f.n_particles > 0:
        return f.n_particles
    _, mean_mass = number_fractions(config)
    mean_volume = mean_mass / config.material.density
    return max(1, round(f.solid_fraction * region_of(f).volume / mean_volume))


def pack(region: Region, radius, rng: np.random.Generator, key: str = "fill.solid_fraction") -> np.ndarray:
    """Centres (N, 3) m of spheres of `radius` (N,) m, placed in this order at random inside
    `region` without overlap (random sequential addition; place the largest first). A sphere
    that finds no free place in MAX_TRIES_PER_PARTICLE candidates jams the packing: ConfigError
    naming `key`, the fraction reached and what is allowed."""
    radius = np.asarray(radius, float)
    centres = np.empty((len(radius), 3))
    cells = _Cells(CELL_MARGIN * 2 * float(radius.max()))
    for i, r in enumerate(radius):
        for _ in range(MAX_TRIES_PER_PARTICLE):
            c = region.draw(rng, r)
            near = cells.around(c)
            if near and np.any(np.sum((centres[near] - c) ** 2, axis=1) < (radius[near] + r) ** 2):
                continue
            centres[i] = c
            cells.add(i, c)
            break
        else:
            reached = 4 / 3 * math.pi * float(np.sum(radius[:i] ** 3)) / region.volume
            wanted = 4 / 3 * math.pi * float(np.sum(radius**3)) / region.volume
            raise ConfigError(
                f"{key}: random sequential addition jammed after {i} of {len(radius)} spheres, at a solid "
                f"fraction {reached:.3f} of the target {wanted:.3f} ({MAX_TRIES_PER_PARTICLE} tries for the next); "
                "allowed: a lower target or a larger region (equal spheres jam near 0.38, less near walls)"
            )
    return centres


def solid_fraction(region: Region, radius) -> float:
    """The spheres' volume over the region's."""
    return 4 / 3 * math.pi * float(np.sum(np.asarray(radius, float) ** 3)) / region.volume


def packed_inflow(config, seed: int | None = None) -> Inflow:
    """The packed fill of `seed` (default insertion.seed) as an Inflow released at t = 0 at rest:
    `count` particles of the mixture (insertion.draw_particles: species by mass fraction,
    diameters from their distributions), placed largest first by `pack`."""
    rng = np.random.default_rng(config.insertion.seed if seed is None else seed)
    species, diameter = draw_particles(config, rng, count(config))
    order = np.argsort(-diameter, kind="stable")
    species, diameter = species[order], diameter[order]
    key = "fill.n_particles" if config.fill.n_particles > 0 else "fill.solid_fraction"
    position = pack(region_of(config.fill), diameter / 2, rng, key)
    return Inflow.at_once(species, diameter, position, np.zeros((len(species), 3)))
