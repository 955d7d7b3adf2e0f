"""The angle of least segregation: projected Adam (optax) on the chute angle.

    histories = optimise(config, inits=[25.0, 50.0], bounds=(15.0, 60.0), n_steps=10, seeds=[0, 1])

Each iteration estimates, at every track's angle, the objective J and its angle derivative with
the config's estimator ([optimise] estimator, jaxchute/estimators.py), every track and seed in
ONE vmapped program; then one Adam step (step size [optimise] learning_rate, deg, decaying to a
tenth of it over the run) per track,
projected back into [lo, hi] (optax.projections.projection_box), so an iterate never leaves the
bounds. (The smoothed estimator's perturbed runs may lie up to a few sigma outside them.)

    J = f + penalty * max(0, v - max_exit_speed)^2                     (when max_exit_speed > 0)
          + throughput_penalty * max(0, min_throughput - Q)^2           (when min_throughput > 0)

f is the objective (default S_w), v the mean exit speed (m/s), Q the throughput (kg/s leaving
through the exit, objective.throughput); a cap on v gives the problem an interior optimum when
S_w falls with the angle.

Several keys at once (`optimise_design`, the CLI's --params): the same projected Adam on the
normalised point u = (x - lo) / (hi - lo) of the keys within their bounds (parameters.py), each
step [optimise] learning_rate_fraction of every bound's width, the gradient from the smoothed
estimator in u (estimators.smoothed_design: perturbations of std perturbation_fraction of the
widths, n_perturbations antithetic pairs, each along a random direction, per seed), projected
back into the unit box.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from optax import projections

from jaxchute import estimators, parameters

FINAL_RATE = 0.1  # the step size decays (cosine) from learning_rate to this fraction of it


@dataclasses.dataclass
class History:
    """One track of the optimiser, one row per iteration: the angle where it was evaluated (deg),
    J, dJ/d angle (per deg), the objective f and mean exit speed v (m/s) with their derivatives
    and standard errors; `final_angle_deg` is the iterate after the last step, `best_angle_deg`
    the evaluated angle of least J; `n_simulations` the runs it used; `runs` their Results."""

    angle_deg: list = dataclasses.field(default_factory=list)
    objective: list = dataclasses.field(default_factory=list)
    gradient: list = dataclasses.field(default_factory=list)
    scalars: dict = dataclasses.field(default_factory=dict)
    final_angle_deg: float = float("nan")
    n_simulations: int = 0
    max_exit_speed: float = 0.0
    runs: list = dataclasses.field(default_factory=list)
    min_throughput: float = 0.0

    @property
    def best_angle_deg(self) -> float:
        return float(self.angle_deg[int(np.argmin(self.objective))]) if self.objective else float("nan")

    def group(self) -> dict:
        """The /optimisation group of interface.md (results.write_results' extra_groups)."""
        tree = {
            "angle_deg": np.array(self.angle_deg),
            "objective": np.array(self.objective),
            "gradient": np.array(self.gradient),
            "best_angle_deg": self.best_angle_deg,
            "final_angle_deg": self.final_angle_deg,
            "n_simulations": self.n_simulations,
            "max_exit_speed": self.max_exit_speed,
            "min_throughput": self.min_throughput,
        }
        tree.update({k: np.array(v) for k, v in self.scalars.items()})
        return tree


def penalised(value, gradient, cap, weight, floor=0.0, floor_weight=0.0):
    """(J, dJ) from the values and derivatives (dicts of estimators.SCALARS; a derivative may be
    an array, one entry per parameter) of the objective f, the mean exit speed v (m/s) and the
    throughput Q (kg/s): J = f + weight max(0, v - cap)^2 + floor_weight max(0, floor - Q)^2,
    no speed penalty where cap <= 0, no throughput penalty where floor <= 0."""
    J, dJ = value["objective"], gradient["objective"]
    if cap > 0:
        excess = max(0.0, value["mean_exit_speed"] - cap)
        J, dJ = J + weight * excess**2, dJ + 2 * weight * excess * gradient["mean_exit_speed"]
    if floor > 0:
        deficit = max(0.0, floor - value["throughput"])
        if deficit > 0:
            J, dJ = J + floor_weight * deficit**2, dJ - 2 * floor_weight * deficit * np.asarray(gradient["throughput"])
    return J, dJ


def descend(evaluate, inits, bounds, n_steps, learning_rate, report=None, start=None, save=None, momentum=0.9):
    """Projected Adam from `inits` (deg): `evaluate(angles)` -> (J, dJ) arrays (one per track) at
    every iteration; after each Adam step the angles are projected into `bounds`. The step size
    decays from `learning_rate` (deg) to FINAL_RATE of it over the n_steps (cosine), so an
    iterate driven by noisy derivatives settles instead of jittering by a full step. Returns
    (evaluated angles (n_steps, tracks), J, dJ, final angles). `report(k, angles, J, dJ)` is
    called after each evaluation (progress). `save(descent)` after each iteration, with what
    `start` takes to go on from there (a dict of arrays: the iterations done, the iterate, Adam's
    state, the rows so far). `momentum`: Adam's b1 (its first moment's decay per step)."""
    lo, hi = (float(b) for b in bounds)
    angle = jnp.clip(jnp.asarray(inits, jnp.float64), lo, hi)
    adam = optax.adam(optax.cosine_decay_schedule(learning_rate, max(n_steps - 1, 1), alpha=FINAL_RATE), b1=momentum)
    state = adam.init(angle)
    rows = ([], [], [])
    first = 0
    if start is not None:  # Adam's state as its leaves: optax's classes are not stored (checkpoint.py)
        first, angle = int(start["iteration"]), jnp.asarray(start["angle"])
        state = jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(state), [jnp.asarray(x) for x in start["adam"]]
        )
        rows = tuple(list(r) for r in start["rows"])
    for k in range(first, n_steps):
        value, gradient = evaluate(np.asarray(angle))
        value, gradient = np.asarray(value, np.float64), np.asarray(gradient, np.float64)
        for row, x in zip(rows, (np.asarray(angle), value, gradient)):
            row.append(x)
        if report is not None:
            report(k, np.asarray(angle), value, gradient)
        # a NaN derivative (no exits) must not move the angle: Adam sees 0 for it
        updates, state = adam.update(jnp.nan_to_num(jnp.asarray(gradient)), state, angle)
        angle = projections.projection_box(optax.apply_updates(angle, updates), lo, hi)
        if save is not None:
            leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]
            save({"iteration": k + 1, "angle": np.asarray(angle), "adam": leaves, "rows": [list(r) for r in rows]})
    return (*(np.array(r) for r in rows), np.asarray(angle))


def optimise(
    config,
    inits,
    bounds,
    n_steps,
    seeds,
    caps=None,
    rng=None,
    progress=False,
    batch_size=None,
    checkpoint=None,
    resume=None,
):
    """Projected Adam on the angle from each of `inits` (deg, one track each), the objective and
    its derivative from the config's estimator averaged over `seeds`, every track's simulations
    of an iteration in one vmapped program. `caps` (m/s, per track) default to [optimise]
    max_exit_speed. Returns one History per track. `checkpoint` (checkpoint.Checkpointer): saved
    after every iteration (an iteration is many simulations), with the histories so far and the
    random generator's state; `resume`: such a state, to go on from it to the same results."""
    o = config.optimise
    caps = [o.max_exit_speed] * len(inits) if caps is None else [float(c) for c in caps]
    if len(caps) != len(inits):
        raise ValueError(f"caps has {len(caps)} entries for {len(inits)} starting angles")
    rng = np.random.default_rng(0) if rng is None else rng
    histories = [History(max_exit_speed=c, min_throughput=o.min_throughput) for c in caps]
    names = [f"{part}_{name}" for name in estimators.SCALARS for part in ("value", "gradient", "error")]
    for h in histories:
        h.scalars = {n: [] for n in names}
    if resume is not None:
        histories = list(resume["histories"])
        rng.bit_generator.state = json.loads(resume["rng"])

    def evaluate(angles):
        t0 = time.perf_counter()
        if o.estimator == "smoothed":
            found = estimators.smoothed_many(
                config,
                list(angles),
                seeds,
                o.perturbation_deg,
                o.n_perturbations,
                rng,
                progress=progress,
                batch_size=batch_size,
            )
        else:
            found = estimators.pathwise_many(config, list(angles), seeds, o.tangent_damping, progress=progress)
        J, dJ = [], []
        for h, est, cap in zip(histories, found, caps):
            j, dj = penalised(est.value, est.gradient, cap, o.penalty, o.min_throughput, o.throughput_penalty)
            J.append(j)
            dJ.append(dj)
            h.n_simulations += est.n_simulations
            h.runs += est.results
            for name in estimators.SCALARS:
                for part, source in (("value", est.value), ("gradient", est.gradient), ("error", est.error)):
                    h.scalars[f"{part}_{name}"].append(source[name])
        evaluate.wall = time.perf_counter() - t0
        return np.array(J), np.array(dJ)

    def report(k, angles, J, dJ):
        if progress:
            for t, (a, j, d) in enumerate(zip(angles, J, dJ)):
                track = f" track {t}" if len(angles) > 1 else ""
                print(
                    f"optimise: iteration {k + 1}/{n_steps}{track}: angle {a:.3f} deg, J {j:.5g}, dJ/dangle "
                    f"{d:.4g} per deg ({histories[t].n_simulations} simulations, {evaluate.wall:.1f} s)",
                    file=sys.stderr,
                    flush=True,
                )

    def save(descent):
        state = {"descent": descent, "histories": histories, "rng": json.dumps(rng.bit_generator.state)}
        checkpoint.save(state)

    angles, J, dJ, final = descend(
        evaluate,
        inits,
        bounds,
        n_steps,
        o.learning_rate,
        report,
        start=None if resume is None else resume["descent"],
        save=None if checkpoint is None else save,
    )
    for t, h in enumerate(histories):
        h.angle_deg, h.objective, h.gradient = list(angles[:, t]), list(J[:, t]), list(dJ[:, t])
        h.final_angle_deg = float(final[t])
    return histories


# ------------------------------------------------------------------------------------------
# Several keys at once.
# ------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Design:
    """An optimisation of several config keys, one row per iteration: the point where it was
    evaluated (`path`, (P,) in the keys' units), J, dJ/dx (P,) (per unit of each key), and per
    scalar of estimators.SCALARS its value, gradient (P,) per unit and standard errors;
    `final` the iterate after the last step, `best` the evaluated point of least J; `runs` the
    Results of the `n_simulations` runs."""

    keys: list
    bounds: dict
    path: list = dataclasses.field(default_factory=list)
    objective: list = dataclasses.field(default_factory=list)
    gradient: list = dataclasses.field(default_factory=list)
    scalars: dict = dataclasses.field(default_factory=dict)
    final: list = dataclasses.field(default_factory=list)
    n_simulations: int = 0
    max_exit_speed: float = 0.0
    min_throughput: float = 0.0
    runs: list = dataclasses.field(default_factory=list)

    @property
    def best(self) -> list:
        return list(self.path[int(np.argmin(self.objective))]) if self.objective else [float("nan")] * len(self.keys)

    def group(self) -> dict:
        """The /optimisation group of interface.md for --params: per key KEY its path (the
        evaluated values), KEY.gradient (dJ/dKEY) and KEY.<scalar>_gradient, with the
        attributes KEY.lower, KEY.upper, KEY.final and KEY.best."""
        path, gradient = np.array(self.path, float), np.array(self.gradient, float)
        tree = {
            "keys": ",".join(self.keys),
            "objective": np.array(self.objective),
            "n_simulations": self.n_simulations,
            "max_exit_speed": self.max_exit_speed,
            "min_throughput": self.min_throughput,
        }
        for name, rows in self.scalars.items():
            if name.startswith("value_"):
                tree[name] = np.array(rows)
        for i, k in enumerate(self.keys):
            tree[k] = path[:, i]
            tree[f"{k}.gradient"] = gradient[:, i]
            for name in estimators.SCALARS:
                tree[f"{k}.{name}_gradient"] = np.array(self.scalars[f"gradient_{name}"])[:, i]
                tree[f"{k}.{name}_error"] = np.array(self.scalars[f"error_{name}"])[:, i]
            tree[f"{k}.lower"], tree[f"{k}.upper"] = (float(b) for b in self.bounds[k])
            tree[f"{k}.final"], tree[f"{k}.best"] = float(self.final[i]), float(self.best[i])
        return tree


def optimise_design(
    config,
    keys,
    bounds,
    starts,
    n_steps,
    seeds,
    rng=None,
    progress=False,
    batch_size=None,
    checkpoint=None,
    resume=None,
):
    """Projected Adam on the design `keys` within `bounds` ({key: (lo, hi)}) from `starts`
    ({key: value}; both as parameters.check_design returns them), J and its gradient from the
    smoothed estimator over `seeds` (module docstring), each iteration's runs one vmapped
    program. Returns a Design. `checkpoint`, `resume`: as `optimise`'s. Forward mode
    ([optimise] estimator = "pathwise") is angle-only: refused here (ConfigError)."""
    parameters.check_estimator(config)
    o = config.optimise
    keys = list(keys)
    lo, hi = (np.array([bounds[k][i] for k in keys], float) for i in (0, 1))
    width = hi - lo
    rng = np.random.default_rng(0) if rng is None else rng
    design = Design(
        keys, {k: tuple(bounds[k]) for k in keys}, max_exit_speed=o.max_exit_speed, min_throughput=o.min_throughput
    )
    design.scalars = {f"{part}_{n}": [] for n in estimators.SCALARS for part in ("value", "gradient", "error")}
    if resume is not None:
        design = resume["design"]
        rng.bit_generator.state = json.loads(resume["rng"])

    depth = parameters.deepest_column(config, keys, bounds, seeds)  # one Model for every iteration
    if parameters.TURNING in keys:  # ... at the fastest rpm of the bounds (parameters.fastest)
        config = parameters.config_at(config, {parameters.TURNING: bounds[parameters.TURNING][1]})

    def evaluate(u):
        t0 = time.perf_counter()
        est = estimators.smoothed_design(
            config, keys, bounds, u, seeds, o.perturbation_fraction, o.n_perturbations, rng, progress, batch_size, depth
        )
        # per unit of each key: d/dx = d/du / width
        gradient = {n: np.asarray(g) / width for n, g in est.gradient.items()}
        J, dJ = penalised(est.value, gradient, o.max_exit_speed, o.penalty, o.min_throughput, o.throughput_penalty)
        design.n_simulations += est.n_simulations
        design.runs += est.results
        for n in estimators.SCALARS:
            design.scalars[f"value_{n}"].append(est.value[n])
            design.scalars[f"gradient_{n}"].append(list(gradient[n]))
            design.scalars[f"error_{n}"].append(list(np.asarray(est.error[n]) / width))
        evaluate.wall, evaluate.J = time.perf_counter() - t0, J
        return np.full(len(keys), J), np.asarray(dJ) * width  # Adam moves u

    def report(k, u, J, dJ):
        if progress:
            here = ", ".join(f"{key} {x:.4g}" for key, x in zip(keys, lo + u * width))
            print(
                f"optimise: iteration {k + 1}/{n_steps}: {here}: J {evaluate.J:.5g} "
                f"({design.n_simulations} simulations, {evaluate.wall:.1f} s)",
                file=sys.stderr,
                flush=True,
            )

    def save(descent):
        checkpoint.save({"descent": descent, "design": design, "rng": json.dumps(rng.bit_generator.state)})

    u0 = (np.array([starts[k] for k in keys], float) - lo) / width
    u_path, J, dJ, final = descend(
        evaluate,
        u0,
        (0.0, 1.0),
        n_steps,
        o.learning_rate_fraction,
        report,
        start=None if resume is None else resume["descent"],
        save=None if checkpoint is None else save,
    )
    design.path = [list(lo + u * width) for u in u_path]
    design.objective = list(J[:, 0])
    design.gradient = [list(g / width) for g in dJ]
    design.final = list(lo + final * width)
    return design
