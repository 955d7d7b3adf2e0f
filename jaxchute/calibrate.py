"""Fit material parameters to observed exits: projected Adam (optax) on a distance between the
simulated and the observed exit-time distributions.

    observed = read_observed(config, "exit_60.csv")                     # t_exit_s, id, diameter_m
    fit = calibrate(config, observed, ["wall.friction"], n_steps=12, seeds=[0, 1])
    fit.values, fit.errors, fit.n_simulations                          # by config key

The objective (`distance`): per species, the squared energy distance between the simulated and
the observed exit times,

    D^2 = 2 E|X - Y| - E|X - X'| - E|Y - Y'|      (s; X simulated, Y observed, X' an independent copy)

divided by the observed species' exit-time standard deviation, summed over species; with a
mean-velocity series, plus the mean over the observed times of (v_sim - v_obs)^2 / mean(v_obs^2)
(z component). D^2 is >= 0, zero only for equal distributions and defined for samples of any
sizes. For distributions it is quadratic in a shift of the simulated times near a match
(d^2 D^2 / d shift^2 = 4 f_{X-Y}(0)), so a minimum has a curvature; a finite sample's D^2 (the
V-statistic) is piecewise linear in the exit times, with kinks of slope O(1/n) where two exits
cross, which the smoothed estimator's perturbations average over. A particle still in the chute
at run.t_end counts as exiting at t_end (censored): a parameter that slows the flow is
penalised, not rewarded by losing its slow particles. A few lines of numpy or jax.numpy (to
differentiate), equal to scipy.stats.energy_distance(x, y) ** 2: POT or ott-jax would add a
dependency for what 1-D samples do not need.

The derivative: the smoothed estimator, as estimators.smoothed does for the angle. In the
normalised coordinates u = (x - lo) / (hi - lo) of the parameters within their bounds, per seed
`n_pairs` antithetic pairs u +- sigma eps (eps ~ N(0, I), the same seed: common random numbers),
every run of an iteration ONE vmapped program (driver.run over CaseInputs with the materials
traced, gradients.inputs_of). The gradient is the least-squares fit of
(f(u + h) - f(u - h)) / 2 = h . g over the pairs. Only the last iteration also runs u itself
(per seed) and more pairs, for the curvature H of f(u + h) + f(u - h) - 2 f(u) = h^T H h and
the standard errors; the steps before it need only the gradient (Adam): 2 n_pairs runs a seed
(with one pair, at the study's size of 2000 beads, one round of a CPU batch's two slots). The
whole run's exact derivative (`exact_gradients`,
reverse mode through gradients.py) is no substitute here: measured against central differences
(experiments/studies/calibration_study.py), it is wrong by orders of magnitude in the 60-particle clump
at 60 degrees, and where it is right (10 dilute beads) the objective's slope still changes at the
1e-4 scale of the parameter, so the exact slope at a point does not predict the change over an
optimiser's step; the smoothed slope does.

Standard errors of the fitted values: SE = sqrt(diag(H^-1 C H^-1)), the scatter of the minimum
of a quadratic whose gradient has covariance C: C is the covariance of the gradient estimate over
the pairs (the simulations' noise) plus its covariance over bootstrap resamples of the observed
exits (the observation's own sampling noise; no new run needed), at the last iterate.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxchute.config import ConfigError, replace
from jaxchute.insertion import REPLAY_DIAMETER_TOLERANCE, species_of_diameters

# config key -> (gradients.Params field, default bounds, physical limits)
PARAMETERS = {
    "material.friction": ("friction", (0.05, 1.0), (0.0, math.inf)),
    "material.restitution": ("restitution", (0.3, 0.99), (1e-3, 1.0)),
    "material.rolling_friction": ("rolling_friction", (0.0, 0.3), (0.0, math.inf)),
    "wall.friction": ("wall_friction", (0.05, 1.0), (0.0, math.inf)),
    "wall.restitution": ("wall_restitution", (0.3, 0.99), (1e-3, 1.0)),
    "wall.rolling_friction": ("wall_rolling_friction", (0.0, 0.3), (0.0, math.inf)),
}
EXIT_COLUMNS = ("t_exit_s", "id", "diameter_m")
SERIES_COLUMNS = ("t_s", "vz_m_s")
SERIES_SPEED_LIMIT = 1e3  # m/s: no chute flow is faster; the distance's squares stay finite
N_BOOTSTRAP = 200  # resamples of the observed exits for their part of the standard error
# Adam's b1 in a fit: a first moment remembered for ~2 steps, not optax's ~10 (b1 0.9), a fit's
# whole budget: from 0.125 below LIGGGHTS's wall friction at 45 degrees (2000 beads) b1 0.9 carried
# the iterate 0.03 past it in 10 steps (experiments/results/calibration_size.md); on a noisy
# quadratic (session script, 200 paths of 10 steps, three starts and noise levels) b1 0.5 ended
# within 0.02 of the minimum in 81-100 % of the paths, b1 0.9 in 0-38 % from the far starts.
MOMENTUM = 0.5


class Observed(NamedTuple):
    """What was observed: per exited particle its exit time (s) and species index; optionally the
    mean-velocity series, sample times (s) and the mean v_z of the particles in the chute (m/s)."""

    exit_time: np.ndarray
    species: np.ndarray
    series_time: np.ndarray | None = None
    series_vz: np.ndarray | None = None


# ------------------------------------------------------------------------------------------
# Input: the observed exits and series, the parameters and their bounds.
# ------------------------------------------------------------------------------------------


def _read_csv(path, columns, what):
    """{column: float array} of a CSV with (at least) `columns`; ConfigError naming file, row, column."""
    path = Path(path)

    def bad(where, problem, allowed):
        return ConfigError(f"{what} {str(path)!r}, {where}: {problem}; allowed: {allowed}")

    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise bad("cannot read it", reason, "a readable UTF-8 CSV text file") from None
    header = [h.strip() for h in (rows[0] if rows else [])]
    missing = [c for c in columns if c not in header]
    if missing:
        raise bad("row 1 (header)", f"no column {', '.join(missing)}", f"a header with {', '.join(columns)}")
    body = [(k, r) for k, r in enumerate(rows[1:], start=2) if any(c.strip() for c in r)]
    if not body:
        raise bad("after the header", "no row", "one row per record")
    out = {c: np.empty(len(body)) for c in columns}
    for n, (k, row) in enumerate(body):
        for c in columns:
            j = header.index(c)
            cell = row[j] if j < len(row) else ""
            try:
                out[c][n] = float(cell)
            except ValueError:
                raise bad(f"row {k}, column {c}", f"{cell!r} is not a number", "finite numbers") from None
            if not math.isfinite(out[c][n]):
                raise bad(f"row {k}, column {c}", f"{cell!r}", "finite numbers")
    return out


def read_observed(config, exits_path, series_path=None) -> Observed:
    """The observed exits (a CSV of t_exit_s, id, diameter_m: LIGGGHTS's exit_*.csv layout; each
    diameter one of the config's species') and optionally a series (a CSV of t_s, vz_m_s). A bad
    file raises ConfigError naming the file, row and column."""
    data = _read_csv(exits_path, EXIT_COLUMNS, "--exits")
    t_end = config.run.t_end
    late = np.flatnonzero((data["t_exit_s"] < 0) | (data["t_exit_s"] > t_end))
    if late.size:
        k = int(late[0])
        raise ConfigError(
            f"--exits {str(exits_path)!r}, row {k + 2}, column t_exit_s: {float(data['t_exit_s'][k])!r}; "
            f"allowed: times in [0, {t_end:g}] s, the simulated run.t_end"
        )
    _check_ids(config, exits_path, data["id"])
    species, gap = species_of_diameters(config, data["diameter_m"])
    far = np.flatnonzero(gap > REPLAY_DIAMETER_TOLERANCE)
    if far.size:
        k, d = int(far[0]) + 2, data["diameter_m"][far[0]]
        sizes = ", ".join(f"{s.name} {s.diameter:g} m" for s in config.species)
        raise ConfigError(
            f"--exits {str(exits_path)!r}, row {k}, column diameter_m: {d:g} m is no species' diameter; "
            f"allowed: the config's species ({sizes}), within {REPLAY_DIAMETER_TOLERANCE:.1%}"
        )
    t, v = None, None
    if series_path is not None:
        series = _read_csv(series_path, SERIES_COLUMNS, "--series")
        t, v = series["t_s"], series["vz_m_s"]
        for column, values, out, allowed in (
            ("t_s", t, (t < 0) | (t > t_end), f"times in [0, {t_end:g}] s, the simulated run.t_end"),
            ("vz_m_s", v, np.abs(v) > SERIES_SPEED_LIMIT, f"|v_z| <= {SERIES_SPEED_LIMIT:g} m/s"),
        ):
            out = np.flatnonzero(out)
            if out.size:
                k = int(out[0])
                raise ConfigError(
                    f"--series {str(series_path)!r}, row {k + 2}, column {column}: {float(values[k])!r}; "
                    f"allowed: {allowed}"
                )
        if np.any(np.diff(t) <= 0):
            k = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 3
            raise ConfigError(
                f"--series {str(series_path)!r}, row {k}, column t_s: not after the row before; "
                "allowed: increasing times"
            )
    return Observed(data["t_exit_s"], species.astype(np.int64), t, v)


def _check_ids(config, path, ids) -> None:
    """The exits' particle ids: whole numbers in [0, insertion.n_particles] (jaxchute's from 0,
    LIGGGHTS's from 1), each once, so no more exits than the config's particles; else
    ConfigError naming the row."""
    n = config.insertion.n_particles

    def bad(k, problem):
        return ConfigError(
            f"--exits {str(path)!r}, row {k + 2}, column id: {problem}; allowed: whole numbers in [0, {n}] "
            "(insertion.n_particles), each particle once"
        )

    unknown = np.flatnonzero((ids != np.round(ids)) | (ids < 0) | (ids > n))
    if unknown.size:
        raise bad(int(unknown[0]), f"{float(ids[unknown[0]])!r} is no particle of the config's {n}")
    _, first, counts = np.unique(ids, return_index=True, return_counts=True)
    if np.any(counts > 1):
        twice = ids == ids[first[np.argmax(counts > 1)]]
        rows = np.flatnonzero(twice)
        raise bad(int(rows[1]), f"{ids[rows[0]]:g} again (first on row {rows[0] + 2})")
    if ids.size > n:
        raise bad(n, f"{ids.size} exits of the config's {n} particles")


def write_exits(path, exit_time, ids, diameter) -> Path:
    """Write exits in the layout `read_observed` reads (t_exit_s, id, diameter_m)."""
    path = Path(path)
    order = np.argsort(exit_time, kind="stable")
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(EXIT_COLUMNS)
        for i in order:
            w.writerow([f"{exit_time[i]:.7f}", int(ids[i]), f"{diameter[i]:.6g}"])
    return path


def write_series(path, time_s, vz) -> Path:
    """Write a mean-velocity series in the layout `read_observed` reads (t_s, vz_m_s)."""
    path = Path(path)
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(SERIES_COLUMNS)
        for t, v in zip(time_s, vz):
            w.writerow([f"{t:.7f}", f"{v:.7g}"])
    return path


def check_parameters(config, keys, bounds=None) -> dict:
    """{key: (lo, hi)} of the parameters to fit: known keys (PARAMETERS), bounds inside the
    physical limits with lo < hi, a rolling resistance only with a rolling model, the config's
    value used as the start (clipped into the bounds). Raises ConfigError naming key and value."""
    bounds = dict(bounds or {})
    if not keys:
        raise ConfigError(f"--params is empty; allowed: one or more of {', '.join(PARAMETERS)}")
    for k in list(keys) + list(bounds):
        if k not in PARAMETERS:
            raise ConfigError(f"{k!r} is not a parameter that calibrate fits; allowed: {', '.join(PARAMETERS)}")
    if len(set(keys)) != len(keys):
        raise ConfigError(f"--params {','.join(keys)} names a key twice; allowed: each key once")
    extra = [k for k in bounds if k not in keys]
    if extra:
        raise ConfigError(f"--bounds {extra[0]}: not among --params {','.join(keys)}; allowed: bounds of fitted keys")
    out = {}
    for k in keys:
        _, default, (lo_lim, hi_lim) = PARAMETERS[k]
        lo, hi = bounds.get(k, default)
        if not (lo < hi and lo >= lo_lim and hi <= hi_lim and math.isfinite(lo) and math.isfinite(hi)):
            raise ConfigError(
                f"--bounds {k}={lo!r},{hi!r}: allowed: finite LO < HI within [{lo_lim:g}, {hi_lim:g}] "
                "(the key's physical range)"
            )
        if k.endswith("rolling_friction") and config.material.rolling_model == "none":
            raise ConfigError(
                f"--params {k}: a rolling resistance acts only with a rolling model, but material.rolling_model = "
                f'"none"; allowed: --set material.rolling_model="epsd2" (or "cdt")'
            )
        out[k] = (float(lo), float(hi))
    return out


def with_values(config, values: dict):
    """`config` with the parameters' config keys set to `values` ({key: value})."""
    sections = {}
    for k, v in values.items():
        section, name = k.split(".")
        sections.setdefault(section, {})[name] = float(v)
    return replace(config, **sections)


def config_values(config, keys) -> np.ndarray:
    """The config's values of `keys`."""
    return np.array([getattr(getattr(config, k.split(".")[0]), k.split(".")[1]) for k in keys], float)


# ------------------------------------------------------------------------------------------
# The objective.
# ------------------------------------------------------------------------------------------


def energy_distance_squared(x, y, wx=None, wy=None, xp=np):
    """D^2 = 2 E|X - Y| - E|X - X'| - E|Y - Y'| of two weighted 1-D samples (weights default 1,
    normalised here; a weight 0 drops a sample): the V-statistic, scipy.stats.energy_distance(x,
    y, wx, wy) ** 2. Units of x. In one dimension D^2 = 2 integral (F - G)^2 dt over the two
    empirical distribution functions (Szekely's identity), summed here over the gaps of the
    merged sorted samples: O(n log n), where the pairwise form is O(n^2) (0.14 s at n = 2000).
    `xp`: numpy (host) or jax.numpy (differentiable in x, y and the weights)."""
    x, y = xp.asarray(x), xp.asarray(y)
    wx = xp.ones_like(x) if wx is None else xp.asarray(wx, x.dtype)
    wy = xp.ones_like(y) if wy is None else xp.asarray(wy, y.dtype)
    px, py = wx / xp.sum(wx), wy / xp.sum(wy)
    t = xp.concatenate([x, y])
    order = xp.argsort(t)
    step = xp.concatenate([px, -py])[order]  # F - G jumps by these at the sorted t
    gap = xp.cumsum(step)[:-1]
    return 2 * xp.sum(gap * gap * (t[order][1:] - t[order][:-1]))


def distance(sim_time, sim_species, observed: Observed, n_species, sim_series=None, series_weight=1.0, xp=np):
    """The objective (dimensionless): per species with observed exits, D^2 of the simulated
    exit times against the observed (s) over the observed species' exit-time standard
    deviation, summed; plus, where both series are given, `series_weight` times the mean
    squared difference of v_z at the observed times over mean(v_obs^2). `sim_time` holds every
    particle's exit time (censored ones at t_end); `sim_series` = (time s, v_z m/s). `xp`:
    numpy, or jax.numpy to differentiate."""
    total = 0.0
    sim_time = xp.asarray(sim_time)
    for k in range(n_species):
        y = observed.exit_time[observed.species == k]
        if y.size == 0:
            continue
        scale = max(float(np.std(y)), 1e-6)
        mine = (xp.asarray(sim_species) == k).astype(sim_time.dtype)
        total = total + energy_distance_squared(sim_time, y, wx=mine, xp=xp) / scale
    if sim_series is not None and observed.series_time is not None:
        t, v = sim_series
        v_at = xp.interp(xp.asarray(observed.series_time), xp.asarray(t), xp.asarray(v))
        total = total + series_weight * xp.mean((v_at - observed.series_vz) ** 2) / np.mean(observed.series_vz**2)
    return total


class Run(NamedTuple):
    """One calibration run: its Results, and the exit time (s) and species of every particle
    not lost, those still in the chute at the end censored at run.t_end."""

    results: object
    exit_time: np.ndarray
    species: np.ndarray


def run_distance(run: Run, config, observed: Observed, series_weight=1.0) -> float:
    """The objective of one finished run against `observed`."""
    if run.exit_time.size == 0:
        return math.nan
    series = None
    if observed.series_time is not None:
        r = run.results
        series = (np.asarray(r.series["time"]), np.asarray(r.series["velocity_mean"])[:, 2])
    return float(distance(run.exit_time, run.species, observed, len(config.species), series, series_weight))


# ------------------------------------------------------------------------------------------
# Runs at given parameter values: one vmapped program.
# ------------------------------------------------------------------------------------------


def run_points(config, keys, points, seeds, angle=None, progress=False, batch_size=None) -> list:
    """Run the case at every pair (values, seed) of `points` (arrays of the `keys`' values) and
    `seeds`, through ONE batch of slots (driver.run; each case's materials in its CaseInputs,
    so one compiled program serves all). Returns one Run per pair, in order."""
    import jax

    from jaxchute import driver, gradients
    from jaxchute import sweep as sw
    from jaxchute.engine import case_config, collect
    from jaxchute.model import build
    from jaxchute.state import EXITED, FLOWING, WAITING

    angle = config.chute.angle_deg if angle is None else float(angle)
    model = build(config)
    cases, configs = [], []
    pairs = [(np.asarray(v, float), int(s)) for v, s in zip(points, seeds)]
    inflows = sw.inflows_of(config, [(angle, s) for _, s in pairs])
    for values, s in pairs:
        cfg = case_config(with_values(config, dict(zip(keys, values))), angle, s)
        params = gradients.params_of(cfg, angle)
        inputs = jax.device_get(gradients.inputs_of(model, params))
        label = ", ".join(f"{k} {v:.4g}" for k, v in zip(keys, values)) + f" seed {s}"
        cases.append(driver.Case(inputs, inflows[s], label))
        configs.append(cfg)
    n_slots = sw.n_slots_for(config, len(cases), batch_size)
    runs, capacities = driver.run(
        model,
        cases,
        n_slots=n_slots,
        progress=progress,
        label=f"calibrate: {len(cases)} runs in {n_slots} slots",
        remember=True,  # an iteration starts from the room the last one fitted (room.py)
    )
    out = []
    for cfg, run in zip(configs, runs):
        status, t = np.asarray(run.state.status), np.asarray(run.state.exit_time, float)
        kept = (status == EXITED) | (status == FLOWING) | (status == WAITING)
        t = np.where(status == EXITED, t, cfg.run.t_end)[kept]
        out.append(Run(collect(cfg, run, capacities), t, np.asarray(run.particles.species, int)[kept]))
    return out


# ------------------------------------------------------------------------------------------
# The estimators of the objective's gradient in the normalised parameters u.
# ------------------------------------------------------------------------------------------


class Estimate(NamedTuple):
    """At u (normalised, (P,)): the objective's mean `value` over the seeds' runs at u, its
    gradient (P,) and curvature H (P, P) in u, the gradient's covariance from the simulations
    `cov_sim` and from resampling the observation `cov_obs` (P, P), the runs used and their
    Results."""

    u: np.ndarray
    value: float
    gradient: np.ndarray
    hessian: np.ndarray
    cov_sim: np.ndarray
    cov_obs: np.ndarray
    n_simulations: int
    results: list


def _lstsq(features, target):
    """(coefficients, their covariance) of target = features @ c + noise (NaN rows dropped)."""
    keep = np.isfinite(target)
    A, b = features[keep], target[keep]
    c, *_ = np.linalg.lstsq(A, b, rcond=None)
    dof = len(b) - A.shape[1]
    if dof <= 0:
        return c, np.full((A.shape[1], A.shape[1]), np.nan)
    s2 = float(np.sum((b - A @ c) ** 2) / dof)
    return c, s2 * np.linalg.pinv(A.T @ A)


def _quadratic_features(h):
    """The columns of h^T H h in the unknowns H_kl (k <= l): h_k h_l, doubled off the diagonal."""
    p = h.shape[1]
    cols = [h[:, k] * h[:, l] * (1 if k == l else 2) for k in range(p) for l in range(k, p)]
    return np.stack(cols, axis=1)


def _symmetric(c, p):
    H, n = np.zeros((p, p)), 0
    for k in range(p):
        for l in range(k, p):
            H[k, l] = H[l, k] = c[n]
            n += 1
    return H


def smoothed(
    config, observed, keys, bounds, u, seeds, sigma, n_pairs, rng, series_weight=1.0, centre=True, **run_kw
) -> Estimate:
    """The smoothed estimate at u (module docstring): per seed n_pairs antithetic pairs
    u +- sigma eps, with `centre` also one run at u (for the value at u and the curvature; without
    it the value is the pairs' mean, the smoothed objective's, and the curvature NaN), all ONE
    vmapped program."""
    lo, hi = (np.array([bounds[k][i] for k in keys]) for i in (0, 1))
    limits = np.array([PARAMETERS[k][2] for k in keys])
    to_x = lambda uu: np.clip(lo + uu * (hi - lo), limits[:, 0], limits[:, 1])  # noqa: E731
    p = len(keys)
    eps = rng.standard_normal((len(seeds), n_pairs, p))
    points, case_seeds, h = [], [], []
    for j, s in enumerate(seeds):
        if centre:
            points.append(to_x(u))
            case_seeds.append(s)
        for m in range(n_pairs):
            plus, minus = to_x(u + sigma * eps[j, m]), to_x(u - sigma * eps[j, m])
            points += [plus, minus]
            case_seeds += [s, s]
            h.append((plus - minus) / 2 / (hi - lo))  # the pair's half-offset in u, after the clip
    runs = run_points(config, keys, points, case_seeds, **run_kw)
    f = np.array([run_distance(r, config, observed, series_weight) for r in runs])
    value, gradient, H, cov_sim = _fit(f, np.array(h), len(seeds), n_pairs, centre)
    # the observation's part: the same runs against bootstrap resamples of the observed exits
    gradients = []
    n = observed.exit_time.size
    for _ in range(N_BOOTSTRAP):
        pick = rng.integers(0, n, n)
        resampled = observed._replace(exit_time=observed.exit_time[pick], species=observed.species[pick])
        fb = np.array([run_distance(r, config, resampled, series_weight) for r in runs])
        gradients.append(_fit(fb, np.array(h), len(seeds), n_pairs, centre)[1])
    cov_obs = np.atleast_2d(np.cov(np.array(gradients).T))
    return Estimate(np.asarray(u, float), value, gradient, H, cov_sim, cov_obs, len(runs), [r.results for r in runs])


EXACT_START_STEPS = 200  # plain steps before the differentiable rollout (no particle yet released)
EXACT_CHECKPOINT = 250  # steps per checkpointed chunk of the reverse-mode rollout


def exact_gradients(config, observed, keys, values, seeds, angle=None, series_weight=1.0, room=None):
    """(objective, d objective / d value (P,)) of each seed's whole run at `values` by reverse
    mode through the run (gradients.py: EXACT_START_STEPS plain steps, then a checkpointed
    rollout to run.t_end), the objective of the final state's exits (censored at t_end).
    Exact for the simulated path; over a chaotic run it explodes (module docstring)."""
    import jax.numpy as jnp

    from jaxchute import gradients
    from jaxchute.insertion import make_inflow
    from jaxchute.model import build
    from jaxchute.state import EXITED, LOST

    angle = config.chute.angle_deg if angle is None else float(angle)
    cfg = with_values(config, dict(zip(keys, values)))
    model = build(cfg)
    params = gradients.params_of(cfg, angle)
    n_total = math.ceil(cfg.run.t_end / cfg.run.dt - 1e-9)
    fields = [PARAMETERS[k][0] for k in keys]
    room = gradients.ROOM if room is None else room
    n_species = len(cfg.species)

    def scalar(final, particles):
        t = jnp.where(final.status == EXITED, final.exit_time, cfg.run.t_end)
        weight = (final.status != LOST).astype(t.dtype)
        species = jnp.where(weight > 0, particles.species, -1)
        return distance(t, species, observed, n_species, None, series_weight, xp=jnp)

    out = []
    for s in seeds:
        begin = gradients.start(model, make_inflow(cfg, seed=s), params, EXACT_START_STEPS, room)
        f = gradients.scalar_of_run(
            model, begin, n_total - EXACT_START_STEPS, scalar, room=room, checkpoint_every=EXACT_CHECKPOINT
        )
        value, grads = gradients.reverse(f)(params, begin.state, begin.nbrs)
        out.append((float(value), np.array([float(getattr(grads, name)) for name in fields])))
    return out


def _fit(f, h, n_seeds, n_pairs, centre=True):
    """(value, gradient, curvature, gradient covariance) from the objective's values `f` in
    run order (per seed: the centre if `centre`, then plus/minus pairs) and the pairs'
    half-offsets h (u). Without the centre: the pairs' mean, and a NaN curvature."""
    first = int(centre)
    f = f.reshape(n_seeds, first + 2 * n_pairs)
    plus, minus = f[:, first::2].ravel(), f[:, first + 1 :: 2].ravel()
    gradient, cov = _lstsq(h, (plus - minus) / 2)
    p = h.shape[1]
    if not centre:
        return float(np.nanmean(f)), gradient, np.full((p, p), np.nan), cov
    curvature = plus + minus - 2 * np.repeat(f[:, 0], n_pairs)
    c, _ = _lstsq(_quadratic_features(h), curvature)
    return float(np.nanmean(f[:, 0])), gradient, _symmetric(c, p), cov


def standard_errors(est: Estimate, bounds, keys) -> np.ndarray:
    """SE of the fitted values (in the keys' units): sqrt(diag(H^-1 C H^-1)) with C = cov_sim +
    cov_obs; NaN where the curvature is not positive definite (no minimum seen)."""
    H = est.hessian
    scale = np.array([bounds[k][1] - bounds[k][0] for k in keys])
    if not np.all(np.isfinite(H)) or np.any(np.linalg.eigvalsh(H) <= 0):
        return np.full(len(keys), np.nan)
    C = np.nan_to_num(est.cov_sim) + np.nan_to_num(est.cov_obs)
    Hi = np.linalg.inv(H)
    return np.sqrt(np.diag(Hi @ C @ Hi)) * scale


# ------------------------------------------------------------------------------------------
# The fit.
# ------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Fit:
    """A calibration: the fitted `keys`, their `bounds`, the path (one row per iteration: the
    evaluated values `path`, the objective, the gradient in u), the fitted values (the last
    evaluated iterate) and their standard errors, the simulations used, the last estimate."""

    keys: list
    bounds: dict
    path: np.ndarray
    objective: np.ndarray
    gradient: np.ndarray
    values: np.ndarray
    errors: np.ndarray
    n_simulations: int
    simulations: np.ndarray  # cumulative runs after each iteration
    last: Estimate

    def group(self) -> dict:
        """The /calibration group of interface.md (results.write_results' extra_groups)."""
        tree = {
            "keys": ",".join(self.keys),
            "path": self.path,
            "objective": self.objective,
            "gradient": self.gradient,
            "n_simulations_after": self.simulations,
            "n_simulations": int(self.n_simulations),
            "lower": np.array([self.bounds[k][0] for k in self.keys]),
            "upper": np.array([self.bounds[k][1] for k in self.keys]),
        }
        for k, v, e in zip(self.keys, self.values, self.errors):
            tree[k] = float(v)
            tree[f"{k}.se"] = float(e)
        return tree


def calibrate(
    config,
    observed: Observed,
    keys,
    bounds=None,
    n_steps=10,
    seeds=(0,),
    angle=None,
    learning_rate=0.15,
    sigma=0.08,
    n_pairs=2,
    final_pairs=None,
    series_weight=1.0,
    init=None,
    rng=None,
    progress=False,
    batch_size=None,
    checkpoint=None,
    resume=None,
) -> Fit:
    """Fit `keys` (config keys of PARAMETERS) within `bounds` ({key: (lo, hi)}, default the
    keys' defaults) to `observed`: projected Adam (optimise.descend, b1 MOMENTUM) on the normalised values u
    in [0, 1], its step `learning_rate` (in u) decaying to a tenth, the gradient from `smoothed`
    (perturbations of std `sigma` in u) over `seeds`, `n_steps` evaluations: `n_pairs` pairs per
    seed (default 2) at each but the last, which also runs u itself and `final_pairs`
    (default one more) for the curvature and the standard errors.
    `init`: the starting values (default the config's, clipped into the bounds). `checkpoint`
    (checkpoint.Checkpointer): saved after every iteration with the estimates so far, the
    observation and the random generator's state; `resume`: such a state, to go on from it."""
    from jaxchute.optimise import descend

    keys = list(keys)
    bounds = check_parameters(config, keys, bounds)
    lo, hi = (np.array([bounds[k][i] for k in keys]) for i in (0, 1))
    start = config_values(config, keys) if init is None else np.asarray(init, float)
    u0 = np.clip((start - lo) / (hi - lo), 0.0, 1.0)
    rng = np.random.default_rng(0) if rng is None else rng
    final_pairs = n_pairs + 1 if final_pairs is None else int(final_pairs)
    estimates, counts = [], []
    if resume is not None:
        estimates, counts = list(resume["estimates"]), list(resume["counts"])
        rng.bit_generator.state = json.loads(resume["rng"])

    def evaluate(u):
        t0 = time.perf_counter()
        last = len(estimates) == n_steps - 1
        est = smoothed(
            config,
            observed,
            keys,
            bounds,
            u,
            list(seeds),
            sigma,
            final_pairs if last else n_pairs,
            rng,
            series_weight,
            centre=last,
            angle=angle,
            batch_size=batch_size,
            progress=progress,
        )
        estimates.append(est)
        counts.append(sum(e.n_simulations for e in estimates))
        if progress:
            here = ", ".join(f"{k} {x:.4g}" for k, x in zip(keys, lo + u * (hi - lo)))
            print(
                f"calibrate: iteration {len(estimates)}/{n_steps}: {here}: objective {est.value:.4g} "
                f"({counts[-1]} simulations, {time.perf_counter() - t0:.1f} s)",
                file=sys.stderr,
                flush=True,
            )
        return np.full(len(keys), est.value), est.gradient

    def save(descent):
        rng_state = json.dumps(rng.bit_generator.state)
        state = {"descent": descent, "estimates": estimates, "counts": counts, "rng": rng_state, "observed": observed}
        checkpoint.save(state)

    u_path, _, grad, _ = descend(
        evaluate,
        u0,
        (0.0, 1.0),
        n_steps,
        learning_rate,
        start=None if resume is None else resume["descent"],
        save=None if checkpoint is None else save,
        momentum=MOMENTUM,
    )
    last = estimates[-1]
    path = lo + u_path * (hi - lo)
    return Fit(
        keys,
        bounds,
        path,
        np.array([e.value for e in estimates]),
        grad,
        path[-1],
        standard_errors(last, bounds, keys),
        counts[-1],
        np.array(counts),
        last,
    )
