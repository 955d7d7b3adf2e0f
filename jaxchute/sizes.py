"""Particle diameters of a species: its size distribution by mass, its bounds, its moments and
seeded draws (numpy only, so that the config can use it before jax loads).

A species has one diameter (``distribution = "constant"``) or a continuous distribution of
diameters *by mass*: q3(d) dd is the fraction of the species' mass in particles of diameter
d .. d + dd (m), as a sieve analysis measures it.

- ``"normal"``: q3 is a normal density of mean ``diameter`` and standard deviation ``sigma`` (m);
- ``"lognormal"``: q3 is a log-normal density whose mean is ``diameter`` and standard deviation
  ``sigma`` (m): ln d has the standard deviation s = sqrt(ln(1 + (sigma/diameter)^2)) and the
  mean ln(diameter) - s^2/2;
- ``"uniform"``: q3 is constant on ``bounds`` (mean by mass (lo + hi)/2);

each truncated to ``bounds = [lo, hi]`` (default: the mean +- 3 sigma, in ln d for the
log-normal, as LIGGGHTS's `radius gaussian`/`lognormal` bound theirs). ``diameter`` and
``sigma`` are the parameters of the untruncated density; with symmetric bounds (the default) the
normal's mean by mass is ``diameter``.

Particles are drawn by number: the number density is q0(d) ~ q3(d) / d^3, sampled exactly by
rejection (a draw of q3, kept with probability (lo/d)^3). LIGGGHTS's `probability_distribution.h`
draws its `gaussian` and `lognormal` radii by number instead (mu, sigma of the radius of a
particle, mu +- 3 sigma by rejection); its `uniform` is uniform by mass, as here.
"""

from __future__ import annotations

import math

import numpy as np

DISTRIBUTIONS = ("constant", "uniform", "normal", "lognormal")
"""The values of a species' ``distribution``."""

BOUND_SIGMAS = 3.0
"""Default bounds of a normal or log-normal species: its mean +- this many sigma (in ln d for
the log-normal), as LIGGGHTS bounds its radius distributions."""

QUADRATURE_NODES = 256
"""Gauss-Legendre nodes of the moments over [lo, hi]: exact to round-off for the smooth densities
of bounds within a few sigma (the normal's 6 sigma span has 256 nodes > 16 per sigma)."""


def lognormal_parameters(mean: float, sigma: float) -> tuple[float, float]:
    """(mu, s) of ln d for a log-normal of mean `mean` and standard deviation `sigma` (m)."""
    s2 = math.log1p((sigma / mean) ** 2)
    return math.log(mean) - s2 / 2, math.sqrt(s2)


def default_bounds(distribution: str, diameter: float, sigma: float) -> tuple[float, float]:
    """The bounds (m) of a normal or log-normal species without `bounds`: BOUND_SIGMAS sigma."""
    if distribution == "lognormal":
        mu, s = lognormal_parameters(diameter, sigma)
        return math.exp(mu - BOUND_SIGMAS * s), math.exp(mu + BOUND_SIGMAS * s)
    return diameter - BOUND_SIGMAS * sigma, diameter + BOUND_SIGMAS * sigma


def diameter_range(species) -> tuple[float, float]:
    """(smallest, largest) diameter (m) a particle of `species` (config.Species) can have."""
    if species.distribution == "constant":
        return species.diameter, species.diameter
    return species.bounds


def smallest(all_species) -> float:
    """The smallest diameter (m) any particle of these species can have."""
    return min(diameter_range(s)[0] for s in all_species)


def largest(all_species) -> float:
    """The largest diameter (m) any particle of these species can have."""
    return max(diameter_range(s)[1] for s in all_species)


def mass_density(species, d):
    """q3(d) of `species` (not normalised; 0 outside its bounds) at diameters d (m)."""
    d = np.asarray(d, np.float64)
    lo, hi = diameter_range(species)
    inside = (d >= lo) & (d <= hi)
    if species.distribution == "uniform":
        q = np.ones_like(d)
    elif species.distribution == "normal":
        q = np.exp(-0.5 * ((d - species.diameter) / species.sigma) ** 2)
    elif species.distribution == "lognormal":
        mu, s = lognormal_parameters(species.diameter, species.sigma)
        q = np.exp(-0.5 * ((np.log(np.where(inside, d, 1.0)) - mu) / s) ** 2) / d
    else:
        raise ValueError(f"no density for distribution {species.distribution!r}")
    return np.where(inside, q, 0.0)


def mean_by_mass(species, f) -> float:
    """The mass-weighted mean of f(d) over `species` (truncated q3; f of diameters in m)."""
    if species.distribution == "constant":
        return float(f(np.float64(species.diameter)))
    lo, hi = species.bounds
    x, w = np.polynomial.legendre.leggauss(QUADRATURE_NODES)
    d = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
    q = w * mass_density(species, d)
    return float(np.sum(q * f(d)) / np.sum(q))


def mean_cube(species) -> float:
    """The mean of d^3 (m^3) over the particles of `species` (by number): 1 / mean_by_mass(d^-3).
    A particle's mean mass is density * pi/6 * mean_cube."""
    if species.distribution == "constant":
        return species.diameter**3
    return 1.0 / mean_by_mass(species, lambda d: d**-3.0)


def draw_diameters(species, rng: np.random.Generator, n: int) -> np.ndarray:
    """`n` diameters (m) of particles of `species`, drawn by number from its truncated q3."""
    if species.distribution == "constant":
        return np.full(n, species.diameter)
    lo, hi = species.bounds
    out = np.empty(0)
    batch = max(n, 16)
    while out.size < n:
        if species.distribution == "uniform":
            d = rng.uniform(lo, hi, batch)
        elif species.distribution == "normal":
            d = rng.normal(species.diameter, species.sigma, batch)
        else:
            d = rng.lognormal(*lognormal_parameters(species.diameter, species.sigma), batch)
        d = d[(d >= lo) & (d <= hi)]
        d = d[rng.uniform(size=d.size) < (lo / d) ** 3]  # q3 -> q0 ~ q3 / d^3 (d >= lo)
        rate = max(d.size / batch, 1e-6)
        out = np.concatenate([out, d])
        batch = int(min(1.2 * (n - out.size) / rate, 1e7)) + 16
    return out[:n]


def size_classes(species, n_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """`species` as discrete sizes: (diameters (k,) m, mass shares (k,) summing to 1) of `n_classes`
    equal-width classes over its bounds (classes without mass left out). Each class's diameter
    keeps its number of particles per mass, d_j = (mean by mass of d^-3 over the class)^(-1/3),
    so that the classes have the species' mass and particle count (LIGGGHTS 3.8's templates have
    one radius each: its way to a distribution is many templates). One diameter: itself."""
    if species.distribution == "constant":
        return np.array([species.diameter]), np.array([1.0])
    lo, hi = species.bounds
    edges = np.linspace(lo, hi, n_classes + 1)
    x, w = np.polynomial.legendre.leggauss(QUADRATURE_NODES // n_classes + 8)
    mass, inverse_cube = np.empty(n_classes), np.empty(n_classes)
    for j, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        d = 0.5 * (b - a) * x + 0.5 * (b + a)
        q = 0.5 * (b - a) * w * mass_density(species, d)
        mass[j], inverse_cube[j] = np.sum(q), np.sum(q * d**-3.0)
    keep = mass > 0
    return (mass[keep] / inverse_cube[keep]) ** (1 / 3), mass[keep] / mass[keep].sum()
