"""Estimators of the angle derivative of a whole run's objective (S_w by default), which a
chaotic flow makes hard (docs/design.md).

    est = smoothed(config, 30.0, seeds=[0, 1, 2])                 # an Estimate
    est = pathwise(config, 30.0, seeds=[0, 1, 2], damping=300.0)  # damped forward mode
    est.value["objective"], est.gradient["objective"], est.error["objective"]   # per degree

- `pathwise`: forward mode (jax.jvp) through the whole run from t = 0, the seeds as one vmapped
  batch, carrying d state / d angle; the derivative of each particle's exit time and velocity
  gives the objective's by the chain rule (objective.py). With `damping` = 0 it is the exact
  derivative of each simulated path, which grows like exp(t / Lyapunov time) and is useless
  past a few thousand steps. With `damping` = r > 0 every step multiplies the carried tangent by
  exp(-r dt) (the state itself is unchanged): what the angle did more than ~1/r ago is forgotten,
  so the tangent stays bounded, at the price of a bias (the slow, mean-flow response that builds
  up over the whole run is damped too); the exit records are not damped. [optimise]
  tangent_damping_mode = "fluctuation" damps only each particle's deviation from the mean tangent
  of the flowing particles in its bin along the chute (tangent_damping_bin), keeping that mean
  (the mean-flow response); "species_fluctuation" keeps one mean per bin and species.
- `smoothed`: the slope of the objective smoothed over Gaussian angle perturbations,
  d/d theta E[f(theta + sigma eps)], from antithetic pairs theta +- sigma eps of plain runs with
  the same seed (common random numbers), all of them one vmapped sweep (sweep.run_cases), read
  as the least-squares line through the pairs (`secant_slope`). It is the slope of the smoothed
  curve (which differs from the curve's by O(sigma^2 f3)); it needs only values, so chaos
  costs it variance, never a blow-up.

Both report the value and derivative of the config's objective ([optimise] objective), of the
mean exit speed (for the optimiser's speed cap) and of the throughput (for its floor), with the
standard error over seeds (pairs).

- `smoothed_design`: the smoothed estimator in several config keys at once (parameters.py), in
  the normalised coordinates u = (x - lo) / (hi - lo) of their bounds: per seed `n_pairs`
  antithetic pairs u +- sigma eps, eps ~ N(0, I) (one random direction each, the same seed for
  both: common random numbers), every run of every pair ONE vmapped program
  (sweep.run_variants); the gradient is the least-squares fit of (f+ - f-) / 2 = h . g over the
  pairs (`secant_gradient`), determined once pairs x seeds >= the keys. The perturbed points
  are clipped into the bounds (h is what is left after the clip). Forward mode is angle-only.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxchute import driver, parameters
from jaxchute import objective as obj
from jaxchute import sweep as sw
from jaxchute.chunk import TangentDamping
from jaxchute.config import BED_OBJECTIVES, OBJECTIVES, is_large
from jaxchute.driver import SimulationFault
from jaxchute.engine import collect
from jaxchute.model import build, case_inputs
from jaxchute.state import EXITED

SCALARS = ("objective", "mean_exit_speed", "throughput")


class Estimate(NamedTuple):
    """At `angle_deg`: per scalar of SCALARS its mean `value` over the simulations, its angle
    derivative `gradient` (per deg) and the standard error of that derivative over the seeds (or
    pairs); `n_simulations` runs were used; `results` holds them (jaxchute Results)."""

    angle_deg: float
    value: dict
    gradient: dict
    error: dict
    n_simulations: int
    results: list


def exits_of_results(results, config) -> obj.Exits:
    """objective.Exits of a finished run's Results (float64): its exited particles only."""
    species = np.asarray(results.exit_species)
    diameter = np.asarray(results.exit_diameter, np.float64)
    return obj.Exits(
        time=jnp.asarray(results.exit_time, jnp.float64),
        velocity=jnp.asarray(results.exit_velocity, jnp.float64),
        exited=jnp.ones(len(species), bool),
        volume=jnp.asarray(np.pi / 6 * diameter**3, jnp.float64),
        large=jnp.asarray(is_large(config, species, diameter)),
        phi_bar=jnp.asarray(results.extra_attrs["phi_bar"], jnp.float64),
    )


def scalar_fns(config, exit_time):
    """{name: f(exits)} for SCALARS: the config's objective (soft bins wide enough for these
    host-side exit times), the mean exit speed and the throughput (objective.throughput)."""
    a = config.analysis
    n_bins = obj.bins_needed(exit_time, a.bin_width) + 2 if len(exit_time) else 1
    fns = {
        "mean_exit_speed": obj.mean_exit_speed,
        "throughput": lambda exits: obj.throughput(exits, config.material.density),
    }
    if config.optimise.objective in OBJECTIVES:  # (a bed's objective is not of the exits)
        fns["objective"] = obj.objective(config.optimise.objective, a.bin_width, a.smoothing, n_bins)
    return fns


def scalars_of(results, config) -> dict:
    """The SCALARS of one finished run (NaN where nothing exited); a bed's objective
    (config.BED_OBJECTIVES) is the size |index| of the run's own (engine.collect: its
    extra_attrs), whether the fines gather in the core (> 0) or outside (< 0)."""
    if results.n_exited == 0:
        out = {k: math.nan for k in SCALARS}
    else:
        exits = exits_of_results(results, config)
        out = {k: math.nan for k in SCALARS}
        out.update({k: float(f(exits)) for k, f in scalar_fns(config, results.exit_time).items()})
    if config.optimise.objective in BED_OBJECTIVES:  # its size: a bed mixed is 0, either way of segregating above
        out["objective"] = abs(float(results.extra_attrs.get(config.optimise.objective, math.nan)))
    return out


# ------------------------------------------------------------------------------------------
# Smoothed: antithetic Gaussian perturbations of the angle, one vmapped sweep.
# ------------------------------------------------------------------------------------------


def secant_slope(differences, offsets):
    """(slope, standard error) of antithetic pairs, `differences` f(theta + h_j) - f(theta - h_j)
    at `offsets` h_j: the least-squares line through the origin of differences / 2 against h,
    i.e. the h^2-weighted mean of the pairs' secant slopes.

    The plain Gaussian-smoothing estimator, the mean of (f+ - f-) eps / (2 sigma), has the same
    expectation but adds the scatter of the eps^2 draws: for a linear f it is f' mean(eps^2), off
    by a relative sqrt(2 / n) (on the study's case the exit speed's slope came out at half the
    swept one from 8 pairs); dividing by sum(h^2) removes that. For a cubic f it tends to
    f' + sigma^2 f3 / 2 (f3: the third derivative), the slope of the Gaussian-smoothed curve."""
    d, h = np.asarray(differences, float) / 2, np.asarray(offsets, float)
    keep = np.isfinite(d) & (h != 0)
    d, h = d[keep], h[keep]
    if len(d) == 0:
        return math.nan, math.nan
    slope = float(np.sum(d * h) / np.sum(h * h))
    if len(d) < 2:
        return slope, math.nan
    residual = d - slope * h
    return slope, float(math.sqrt(np.sum(residual**2) / (len(d) - 1) / np.sum(h * h)))


def smoothed_many(config, angles, seeds, sigma, n_pairs, rng, progress=False, batch_size=None):
    """`smoothed` at several angles as ONE sweep (one vmapped program, in batches as memory
    needs): the optimiser's several tracks share it. Returns one Estimate per angle."""
    eps = rng.standard_normal((len(angles), len(seeds), n_pairs))
    cases = []
    for i, a in enumerate(angles):
        for j, s in enumerate(seeds):
            for k in range(n_pairs):
                for sign in (1.0, -1.0):
                    # a perturbed angle stays inside the config's range (clipped: never near 15-60 deg)
                    cases.append((float(np.clip(a + sign * sigma * eps[i, j, k], 0.0, 90.0)), int(s)))
    results = sw.run_cases(config, cases, progress=progress, batch_size=batch_size)
    values = [scalars_of(r, config) for r in results]
    out, per_angle = [], len(seeds) * n_pairs * 2
    for i, a in enumerate(angles):
        block = values[i * per_angle : (i + 1) * per_angle]
        plus, minus = block[0::2], block[1::2]
        value, gradient, error = {}, {}, {}
        offsets = (
            np.array([cases[i * per_angle + 2 * m][0] - cases[i * per_angle + 2 * m + 1][0] for m in range(len(plus))])
            / 2
        )  # sigma eps of each pair (deg)
        for name in SCALARS:
            fp = np.array([v[name] for v in plus])
            fm = np.array([v[name] for v in minus])
            value[name] = float(np.nanmean(np.concatenate([fp, fm])))
            gradient[name], error[name] = secant_slope(fp - fm, offsets)
        out.append(Estimate(float(a), value, gradient, error, per_angle, results[i * per_angle : (i + 1) * per_angle]))
    return out


def smoothed(config, angle, seeds, sigma=None, n_pairs=None, rng=None, progress=False, batch_size=None):
    """The smoothed estimator at one angle (deg): `n_pairs` antithetic pairs theta +- sigma eps
    per seed (defaults: [optimise] perturbation_deg, n_perturbations)."""
    o = config.optimise
    return smoothed_many(
        config,
        [angle],
        seeds,
        o.perturbation_deg if sigma is None else sigma,
        o.n_perturbations if n_pairs is None else n_pairs,
        rng if rng is not None else np.random.default_rng(0),
        progress,
        batch_size,
    )[0]


class DesignEstimate(NamedTuple):
    """At the normalised point `u` (P,): per scalar of SCALARS its mean `value` over the runs,
    its `gradient` (P,) in u (per unit of each key's bound width) and that gradient's standard
    error (P,); `n_simulations` runs were used; `results` holds them (Results, pairs in order:
    plus then minus)."""

    u: np.ndarray
    value: dict
    gradient: dict
    error: dict
    n_simulations: int
    results: list


def secant_gradient(differences, offsets):
    """(gradient (P,), standard error (P,)) of antithetic pairs in P dimensions: `differences`
    f(u + h_j) - f(u - h_j) at half-offsets `offsets` h_j (J, P), the least-squares solution of
    differences / 2 = h . g (`secant_slope` in one dimension). Pairs with a NaN difference are
    dropped; with fewer pairs than P the least-norm solution (the gradient's projection on the
    directions drawn); with no more pairs than P NaN errors (no residual to measure them by);
    NaN where no pair is left."""
    d, h = np.asarray(differences, float) / 2, np.atleast_2d(np.asarray(offsets, float))
    keep = np.isfinite(d) & np.any(h != 0, axis=1)
    d, h = d[keep], h[keep]
    p = h.shape[1]
    if len(d) == 0:
        return np.full(p, math.nan), np.full(p, math.nan)
    g, *_ = np.linalg.lstsq(h, d, rcond=None)
    if len(d) <= p:
        return g, np.full(p, math.nan)
    s2 = float(np.sum((d - h @ g) ** 2) / (len(d) - p))
    return g, np.sqrt(np.diag(s2 * np.linalg.pinv(h.T @ h)))


def antithetic_points(u, n_seeds, sigma, n_pairs, rng):
    """(points (n_seeds, n_pairs, 2, P), half-offsets (n_seeds * n_pairs, P)) of the antithetic
    pairs u +- sigma eps about the normalised point `u` (P,), eps ~ N(0, I) drawn from `rng`,
    each point clipped into [0, 1] (the half-offset (plus - minus) / 2 is what is left)."""
    u = np.asarray(u, float)
    eps = rng.standard_normal((n_seeds, n_pairs, len(u)))
    points = np.stack([np.clip(u + sigma * eps, 0, 1), np.clip(u - sigma * eps, 0, 1)], axis=2)
    return points, ((points[:, :, 0] - points[:, :, 1]) / 2).reshape(-1, len(u))


def fit_pairs(values, offsets):
    """(value, gradient (P,), standard error (P,)), dicts over SCALARS, of the runs' scalars
    `values` (dicts, pairs in order: plus then minus) at half-offsets `offsets` (J, P): the mean
    over every run and `secant_gradient`."""
    value, gradient, error = {}, {}, {}
    for name in SCALARS:
        fp = np.array([v[name] for v in values[0::2]], float)
        fm = np.array([v[name] for v in values[1::2]], float)
        both = np.concatenate([fp, fm])
        value[name] = float(np.mean(both[np.isfinite(both)])) if np.isfinite(both).any() else math.nan
        gradient[name], error[name] = secant_gradient(fp - fm, offsets)
    return value, gradient, error


def smoothed_design(
    config, keys, bounds, u, seeds, sigma, n_pairs, rng, progress=False, batch_size=None, column_depth=None
):
    """The smoothed estimator at the normalised point `u` (P,) of the design `keys` within their
    `bounds` ({key: (lo, hi)}, parameters.check_design): per seed `n_pairs` antithetic pairs
    (`antithetic_points`), ONE vmapped sweep (module docstring), fitted by `fit_pairs`;
    `column_depth`: as sweep.run_variants'."""
    lo, hi = (np.array([bounds[k][i] for k in keys], float) for i in (0, 1))
    points, offsets = antithetic_points(u, len(seeds), sigma, n_pairs, rng)
    variants = [
        (parameters.config_at(config, dict(zip(keys, lo + point * (hi - lo)))), int(s))
        for s, per_seed in zip(seeds, points)
        for pair in per_seed
        for point in pair
    ]
    results = sw.run_variants(config, variants, progress, batch_size, "smoothed", column_depth)
    values = [scalars_of(r, cfg) for r, (cfg, _) in zip(results, variants)]
    return DesignEstimate(np.asarray(u, float), *fit_pairs(values, offsets), len(results), results)


# ------------------------------------------------------------------------------------------
# Pathwise: forward mode through the whole run, tangents optionally damped.
# ------------------------------------------------------------------------------------------


class TangentRun(NamedTuple):
    """A run with its angle derivative (per deg): `results` (Results), the derivative of each
    exited particle's exit time (s/deg) and exit velocity (m/s/deg), in the order of
    results.exit_time, and `series`: at each chunk boundary the time (s), the mean v_z of the
    particles in the chute (m/s), its derivative along the path (m/s/deg) and the largest
    |d position / d angle| among them (m/deg)."""

    results: object
    d_exit_time: np.ndarray
    d_exit_velocity: np.ndarray
    series: dict


def tangent_run(config, cases, damping=0.0, progress=False, batch_size=None):
    """Run the (angle, seed) `cases` from t = 0 to the end (every particle gone, or t_end) in
    forward mode, through the driver (a batch of slots, as a sweep): one TangentRun per case.
    `damping` (1/s): the tangents' decay rate (0: the exact pathwise derivative), one for all
    cases or one per case, applied as [optimise] tangent_damping_mode and tangent_damping_bin
    say (chunk.TangentDamping). A fault (NaN, blow-up) raises SimulationFault."""
    cases = [(float(a), int(s)) for a, s in cases]
    model = build(config)
    rates = np.broadcast_to(np.asarray(damping, np.float64), (len(cases),))
    inflows = sw.inflows_of(config, cases)
    n_slots = len(cases) if batch_size is None else min(batch_size, len(cases))
    runs, capacities = driver.run(
        model,
        [
            driver.Case(case_inputs(model, a), inflows[s], f"{a:g} deg seed {s}", float(np.exp(-r * model.dt)))
            for (a, s), r in zip(cases, rates)
        ],
        n_slots=n_slots,
        transform="tangent",
        tangent_damping=TangentDamping(config.optimise.tangent_damping_mode, config.optimise.tangent_damping_bin),
        progress=progress,
        label=f"forward mode, {len(cases)} cases",
    )
    out = []
    for (a, s), run in zip(cases, runs):
        if run.fault:
            raise SimulationFault(f"forward-mode run of {a:g} deg seed {s}: {run.fault}")
        final = run.state
        results = collect(sw.case_config(config, a, s), run, capacities)
        exited = np.flatnonzero(np.asarray(final.status) == EXITED)
        exited = exited[np.argsort(np.asarray(final.exit_time)[exited], kind="stable")]  # as collect orders them
        out.append(
            TangentRun(
                results,
                np.asarray(run.d_state.exit_time, np.float64)[exited],
                np.asarray(run.d_state.exit_velocity, np.float64)[exited],
                run.boundary,
            )
        )
    return out


def derivatives_of(tangent: TangentRun, config) -> tuple[dict, dict]:
    """(value, derivative per deg) of each of SCALARS of a TangentRun, by the chain rule through
    its exit times and velocities (objective.py's smooth scalars)."""
    r = tangent.results
    if r.n_exited == 0:
        return {k: math.nan for k in SCALARS}, {k: math.nan for k in SCALARS}
    exits = exits_of_results(r, config)
    value, derivative = {}, {}
    for name, f in scalar_fns(config, r.exit_time).items():
        v, d = jax.jvp(
            lambda t, u: f(exits._replace(time=t, velocity=u)),
            (exits.time, exits.velocity),
            (jnp.asarray(tangent.d_exit_time), jnp.asarray(tangent.d_exit_velocity)),
        )
        value[name], derivative[name] = float(v), float(d)
    return value, derivative


def pathwise_many(config, angles, seeds, damping=None, progress=False):
    """`pathwise` at several angles as ONE forward-mode batch (angles x seeds). One Estimate per angle."""
    damping = config.optimise.tangent_damping if damping is None else damping
    cases = [(float(a), int(s)) for a in angles for s in seeds]
    runs = tangent_run(config, cases, damping, progress=progress)
    out = []
    for i, a in enumerate(angles):
        block = runs[i * len(seeds) : (i + 1) * len(seeds)]
        pairs = [derivatives_of(t, config) for t in block]
        value, gradient, error = {}, {}, {}
        for name in SCALARS:
            v = np.array([p[0][name] for p in pairs])
            d = np.array([p[1][name] for p in pairs])
            value[name], gradient[name] = float(np.nanmean(v)), float(np.nanmean(d))
            finite = np.isfinite(d)
            error[name] = float(np.std(d[finite], ddof=1) / math.sqrt(finite.sum())) if finite.sum() > 1 else math.nan
        out.append(Estimate(float(a), value, gradient, error, len(block), [t.results for t in block]))
    return out


def pathwise(config, angle, seeds, damping=None, progress=False):
    """The (damped) pathwise estimator at one angle (deg), averaged over `seeds` (one vmapped
    batch); `damping` (1/s) defaults to [optimise] tangent_damping, 0 is the exact derivative."""
    return pathwise_many(config, [angle], seeds, damping, progress)[0]


# ------------------------------------------------------------------------------------------
# Blend: first- and zero-order estimates weighted by their measured variances.
# ------------------------------------------------------------------------------------------


def alpha_blend(first, zero, agreement=2.0):
    """(gradient, standard error, alpha) of Suh et al. (ICML 2022)'s alpha-order estimator from a
    first-order (pathwise) estimate `first` and a zero-order (smoothed) one `zero`, each
    (gradient, standard error): alpha g1 + (1 - alpha) g0 with the inverse-variance weight
    alpha = s0^2 / (s0^2 + s1^2), the least variance of independent estimates. Their bias check:
    where the two differ by more than `agreement` combined standard errors the first-order one is
    taken as biased (chaos, damping) and alpha = 0 (the zero-order estimate alone); so too where
    either error is unknown."""
    (g1, s1), (g0, s0) = first, zero
    if not np.all(np.isfinite([g1, s1, g0, s0])) or abs(g1 - g0) > agreement * math.hypot(s0, s1):
        return float(g0), float(s0), 0.0
    alpha = s0**2 / (s0**2 + s1**2) if s0**2 + s1**2 > 0 else 0.5
    return float(alpha * g1 + (1 - alpha) * g0), float(math.hypot(alpha * s1, (1 - alpha) * s0)), float(alpha)
