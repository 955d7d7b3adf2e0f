"""Issue 31, part 2: a design study that a sweep cannot afford. Least S_w of the dissipative
mixture in 4 keys at once, under a cap on the mean exit speed and a floor on the throughput,
found by jaxchute's smoothed estimator against gradient-free optimisers on the same budget.

    python -m experiments.studies.design_study [--particles 2000] [--budget 192] [--seeds 0,1]
        [--fresh-seeds 100,101,102,103] [--methods estimator cma optuna grid] [--cap 1.5]
        [--floor 0.06] [--pairs 2] [--set K=V]... [--out DIR] [--state DIR]

The case: experiments.common's "dissipative" mixture (restitution and friction 0.5 for the
particles and the walls) of `--particles`; the keys KEYS within BOUNDS (the angle, the wall
friction, the inflow's downstream speed and mass rate); J = S_w + penalty max(0, v - cap)^2 +
throughput_penalty max(0, floor - Q)^2 (optimise.penalised, the packaged weights), each point's J
the mean over `--seeds` of its runs. Every method spends `--budget` simulations (a point on every
seed costs len(seeds)), every batch of points one vmapped program (sweep.run_variants, one Model
for the whole study: parameters.deepest_column):

- estimator: optimise.optimise_design from the bounds' middle (`--pairs` antithetic pairs per seed
  and iteration); its J at an iteration is the mean over the pairs around the iterate;
- cma: CMA-ES (the `cma` package, as experiments/studies/calibration_study.py) in the unit box,
  one generation per batch, from its middle with sigma 0.3;
- optuna: its default TPE sampler (the `optuna` package), BATCH trials asked then told per batch;
- grid: a coarse grid of L levels per key, L^4 points within the budget.

Nothing is lost when it stops: every batch's J and S_w per point and seed are appended to
`--state`/evaluations.jsonl (default runs/design_study/<a digest of the settings>), and asked again
they are read back instead of run (CMA-ES, TPE and the grid ask the same points from the same
answers, so a rerun replays up to where it stopped and goes on); the estimator's iterations are a
checkpoint there (optimise_design's own, jaxchute.checkpoint), a finished method's log a JSON
file. So the study can run one method per sitting (`--methods cma`, later `--methods optuna`...);
the report covers every finished method of these settings.

It reports, per method, the simulations it took to come within 1 SE of the best J any method
found, its best design, and that design's J and S_w re-measured on `--fresh-seeds` (all of them
in one batch); a method whose package is not installed is skipped with a line saying so. Writes
design_study_<particles>.md and .png into `--out` (default experiments/results/). At 2000 particles a budget of 192 is
hours on this 2-core CPU: check it starts first, e.g. `--particles 60 --budget 8 --seeds 0
--fresh-seeds 5 --pairs 1 --set chute.length=0.45 --set run.t_end=0.5 --out /tmp/check` (a short
chute).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import time
from pathlib import Path

import numpy as np

from experiments.common import MIXTURES, RESULTS, ROOT, log, write_report
from jaxchute import checkpoint, estimators, parameters, runtime
from jaxchute import sweep as sw
from jaxchute.config import load_config
from jaxchute.optimise import optimise_design, penalised

KEYS = ("chute.angle_deg", "wall.friction", "insertion.velocity.z", "insertion.mass_rate")
BOUNDS = {
    "chute.angle_deg": (20.0, 60.0),
    "wall.friction": (0.1, 0.8),
    "insertion.velocity.z": (0.1, 0.4),
    "insertion.mass_rate": (0.04, 0.12),  # at most 0.126 kg/s at 0.1 m/s: the face carries a solid fraction 0.3
}
METHODS = ("estimator", "cma", "optuna", "grid")
BATCH = 8  # points per batch of the gradient-free methods (CMA-ES's population)


class Evaluator:
    """J at points of the unit box (n, 4) on the study's seeds, one batch per call; keeps every
    evaluation in order (the simulations so far, J, its SE over seeds, the point)."""

    def __init__(self, cfg, seeds, depth, cache: Path | None = None):
        self.cfg, self.seeds, self.depth, self.cache = cfg, list(seeds), depth, cache
        self.lo, self.hi = (np.array([BOUNDS[k][i] for k in KEYS]) for i in (0, 1))
        self.log = []  # (simulations after, J, SE, point in key units, S_w)
        self.known = {}  # a batch's key -> (J, S_w) lists read from `cache`
        if cache is not None and cache.is_file():
            for line in cache.read_text().splitlines():
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:  # the last line of a run killed while writing it
                    continue
                self.known[row["key"]] = (row["J"], row["S_w"])

    @property
    def used(self) -> int:
        """Simulations so far."""
        return self.log[-1][0] if self.log else 0

    def values(self, u):
        return self.lo + np.asarray(u, float) * (self.hi - self.lo)

    def per_seed(self, points, seeds):
        """(J (n, seeds), S_w (n, seeds)) of the points (key units) on `seeds`, one batch."""
        key = json.dumps([[float(v) for v in x] for x in points] + [[int(s) for s in seeds]])
        if key in self.known:
            J, f = self.known[key]
            return np.array(J, float), np.array(f, float)
        o = self.cfg.optimise
        variants = [(parameters.config_at(self.cfg, dict(zip(KEYS, x))), s) for x in points for s in seeds]
        results = sw.run_variants(self.cfg, variants, label="design study", column_depth=self.depth)
        J, f = [], []
        for r, (case, _) in zip(results, variants):
            v = estimators.scalars_of(r, case)
            zero = dict.fromkeys(estimators.SCALARS, 0.0)
            J.append(penalised(v, zero, o.max_exit_speed, o.penalty, o.min_throughput, o.throughput_penalty)[0])
            f.append(v["objective"])
        J, f = np.array(J).reshape(len(points), len(seeds)), np.array(f).reshape(len(points), len(seeds))
        if self.cache is not None:
            self.cache.parent.mkdir(parents=True, exist_ok=True)
            with open(self.cache, "a") as out:  # one line a batch: a line cut short by a kill is skipped on reading
                out.write(json.dumps({"key": key, "J": J.tolist(), "S_w": f.tolist()}) + "\n")
        return J, f

    def __call__(self, us):
        points = [self.values(u) for u in us]
        J, f = self.per_seed(points, self.seeds)
        mean, se = J.mean(axis=1), _se(J)
        used = self.used
        for x, j, e, s in zip(points, mean, se, f.mean(axis=1)):
            used += len(self.seeds)
            self.log.append((used, float(j), float(e), x, float(s)))
        return mean


def _se(values):
    values = np.atleast_2d(values)
    n = values.shape[1]
    return values.std(axis=1, ddof=1) / math.sqrt(n) if n > 1 else np.full(values.shape[0], np.nan)


def run_estimator(cfg, seeds, budget, pairs, depth, state: Path):
    """optimise_design from the middle, as many iterations as the budget holds; its iterations
    checkpointed to `state`/estimator.ckpt (resumed from there when it is there)."""
    per_iteration = 2 * pairs * len(seeds)
    steps = max(1, budget // per_iteration)
    start = {k: 0.5 * sum(BOUNDS[k]) for k in KEYS}
    path = state / "estimator.ckpt"
    resume = checkpoint.load(path)[1] if path.is_file() else None
    saver = checkpoint.Checkpointer(path, 0, {"command": "design_study estimator"})
    design = optimise_design(
        cfg, list(KEYS), BOUNDS, start, steps, seeds, progress=True, checkpoint=saver, resume=resume
    )
    saver.done()  # its iterations are in the method's log file now
    f = np.array(design.scalars["value_objective"])
    return [
        ((k + 1) * per_iteration, float(j), math.nan, np.array(x), float(s))
        for k, (j, x, s) in enumerate(zip(design.objective, design.path, f))
    ], np.array(design.final)


def run_cma(evaluate, budget):
    import cma

    es = cma.CMAEvolutionStrategy([0.5] * len(KEYS), 0.3, {"bounds": [0, 1], "popsize": BATCH, "seed": 1})
    while evaluate.used + BATCH * len(evaluate.seeds) <= budget:
        us = es.ask()
        es.tell(us, [float(j) if np.isfinite(j) else 1e9 for j in evaluate(us)])
    return evaluate.log


def run_optuna(evaluate, budget):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=1))
    while evaluate.used + BATCH * len(evaluate.seeds) <= budget:
        trials = [study.ask() for _ in range(BATCH)]
        us = [[t.suggest_float(k, 0.0, 1.0) for k in KEYS] for t in trials]
        for t, j in zip(trials, evaluate(us)):
            study.tell(t, float(j) if np.isfinite(j) else math.inf)
    return evaluate.log


def run_grid(evaluate, budget):
    levels = int((budget // len(evaluate.seeds)) ** (1 / len(KEYS)) + 1e-9)
    if levels < 2:
        raise ImportError(f"a grid of 2 levels in {len(KEYS)} keys needs {2 ** len(KEYS) * len(evaluate.seeds)} runs")
    axis = np.linspace(0.0, 1.0, levels)
    points = np.array(np.meshgrid(*[axis] * len(KEYS), indexing="ij")).reshape(len(KEYS), -1).T
    for start in range(0, len(points), BATCH):
        evaluate(points[start : start + BATCH])
    return evaluate.log


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--particles", type=int, default=2000)
    p.add_argument("--budget", type=int, default=192, help="simulations per method")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--fresh-seeds", default="100,101,102,103")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--cap", type=float, default=1.5, help="m/s, optimise.max_exit_speed")
    p.add_argument("--floor", type=float, default=0.06, help="kg/s, optimise.min_throughput")
    p.add_argument("--pairs", type=int, default=2, help="the estimator's antithetic pairs per seed")
    p.add_argument("--set", action="append", default=[], metavar="K=V", help="a config override (a short check)")
    p.add_argument("--out", default=str(RESULTS), metavar="DIR", help="where the report goes (default %(default)s)")
    p.add_argument(
        "--state", metavar="DIR", help="where evaluations and finished methods are kept (default: under runs/)"
    )
    args = p.parse_args(argv)
    runtime.configure()
    seeds = [int(s) for s in args.seeds.split(",")]
    fresh = [int(s) for s in args.fresh_seeds.split(",")]
    cfg = load_config(
        None,
        [
            f"insertion.n_particles={args.particles}",
            *MIXTURES["dissipative"],
            f"optimise.max_exit_speed={args.cap}",
            f"optimise.min_throughput={args.floor}",
            f"optimise.n_perturbations={args.pairs}",
            *args.set,
        ],
    )
    parameters.check_design(cfg, list(KEYS), BOUNDS)
    depth = parameters.deepest_column(cfg, list(KEYS), BOUNDS, seeds + fresh)
    settings = [args.particles, args.budget, seeds, fresh, args.cap, args.floor, args.pairs, args.set]
    digest = hashlib.sha256(json.dumps(settings).encode()).hexdigest()[:12]
    state = Path(args.state) if args.state else ROOT / "runs" / "design_study" / digest
    log(f"design study: state in {state}")
    cache = state / "evaluations.jsonl"
    logs, best_of, walls = {}, {}, {}
    for method in METHODS:  # those named run (or are read back); others finished before are read back
        done = state / f"{method}.json"
        if method not in args.methods and not done.is_file():
            continue
        if done.is_file():
            saved = json.loads(done.read_text())
            logs[method] = [(n, j, e, np.array(x), s) for n, j, e, x, s in saved["log"]]
            best_of[method], walls[method] = np.array(saved["best"]), saved["wall_s"]
            log(f"design study: {method} finished before ({done})")
            continue
        t0 = time.perf_counter()
        evaluate = Evaluator(cfg, seeds, depth, cache)
        try:
            if method == "estimator":
                logs[method], best_of[method] = run_estimator(cfg, seeds, args.budget, args.pairs, depth, state)
            else:
                logs[method] = {"cma": run_cma, "optuna": run_optuna, "grid": run_grid}[method](evaluate, args.budget)
                best_of[method] = min(logs[method], key=lambda row: row[1])[3]
        except ImportError as e:  # its package missing, or (the grid) a budget too small for it
            log(f"design study: {method} skipped ({e})")
            continue
        walls[method] = time.perf_counter() - t0
        rows = [(n, j, e, [float(v) for v in x], s) for n, j, e, x, s in logs[method]]
        done.write_text(json.dumps({"log": rows, "best": [float(v) for v in best_of[method]], "wall_s": walls[method]}))
        log(f"design study: {method}: {logs[method][-1][0]} simulations, {walls[method]:.0f} s")
    report(args, cfg, seeds, fresh, depth, logs, best_of, walls, cache)


def report(args, cfg, seeds, fresh, depth, logs, best_of, walls, cache=None):
    """The table (method, simulations, to within 1 SE, best J, fresh J and S_w, design) and figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    found = [row for rows in logs.values() for row in rows if np.isfinite(row[1])]
    best = min(found, key=lambda row: row[1])
    tolerance = best[2] if np.isfinite(best[2]) else 0.0
    measure = Evaluator(cfg, fresh, depth, cache)
    methods = list(best_of)
    J_fresh, f_fresh = measure.per_seed([best_of[m] for m in methods], fresh) if methods else ([], [])
    lines = [
        f"# Design study: {args.particles} beads of the dissipative mixture, 4 keys",
        "",
        f"Seeds {seeds}, budget {args.budget} simulations per method, cap {args.cap} m/s, floor {args.floor} kg/s;"
        f" the best J any method found: {best[1]:.4g} +- {tolerance:.2g}; re-measured on seeds {fresh}.",
        "",
        "| method | simulations | to within 1 SE | best J | J (fresh) | S_w (fresh) | " + " | ".join(KEYS) + " |",
        "|---" * (6 + len(KEYS)) + "|",
    ]
    for k, m in enumerate(methods):
        rows = logs[m]
        within = next((r[0] for r in rows if r[1] <= best[1] + tolerance), None)
        jf, sf = J_fresh[k], f_fresh[k]
        lines.append(
            f"| {m} | {rows[-1][0]} | {within if within is not None else 'never'} | "
            f"{min(r[1] for r in rows):.4g} | {jf.mean():.4g} +- {_se(jf)[0]:.2g} | "
            f"{sf.mean():.4g} +- {_se(sf)[0]:.2g} | " + " | ".join(f"{x:.4g}" for x in best_of[m]) + " |"
        )
    lines += ["", "Wall time per method (s): " + ", ".join(f"{m} {w:.0f}" for m, w in walls.items()), ""]
    name = f"design_study_{args.particles}"
    out = Path(args.out)
    write_report(out / f"{name}.md", "\n".join(lines))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for m in methods:
        sims = [r[0] for r in logs[m]]
        ax.plot(sims, np.minimum.accumulate([r[1] for r in logs[m]]), "o-", ms=3, label=m)
    ax.axhspan(best[1] - tolerance, best[1] + tolerance, color="0.85", label="best +- 1 SE")
    ax.set(xlabel="simulations", ylabel="best J so far", title=name)
    ax.legend()
    fig.savefig(out / f"{name}.png", dpi=120, bbox_inches="tight")


if __name__ == "__main__":
    main()
