"""What the experiments share: the repository's folders, timed child processes, the cached
LIGGGHTS and jaxchute runs of one exported case, and the fine angle sweep of the estimator studies.

Every script under experiments/ runs from the repository root as a module, e.g.
``python -m experiments.tools.bench`` (experiments/README.md), and imports this module as
``from experiments import common``. Nothing here imports jax at import time: the functions that
simulate import it when called, after the script has set jaxchute's runtime.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import re
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from jaxchute.config import config_to_toml, load_config, replace
from jaxchute.liggghts import read_exits, read_inflow, read_thermo, write_deck, write_replay
from jaxchute.results import load_results, write_results

ROOT = Path(__file__).resolve().parents[1]
"""The repository's root."""
RESULTS = ROOT / "experiments" / "results"
"""The committed reports and figures of the experiments."""


# --------------------------------------------------------------------------------------------
# Child processes and the state of the checkout.
# --------------------------------------------------------------------------------------------


def timed(cmd, cwd, stdout_path, stderr_path=None, timeout=None, env=None):
    """Run cmd (one process; `env`: its environment, default this one's); return (returncode,
    wall s, CPU s of the child: user + system)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with open(stdout_path, "w") as out, open(stderr_path or os.devnull, "w") as err:
        proc = subprocess.run(
            cmd, cwd=cwd, stdout=out, stderr=err if stderr_path else subprocess.STDOUT, timeout=timeout, env=env
        )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return proc.returncode, wall, cpu


def write_report(path, text: str) -> None:
    """Print a study's markdown report and write it to `path` (its folder made)."""
    print(text)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text)


def log(msg):
    print(f"[crosscheck {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def git_state():
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "jaxchute"], cwd=ROOT, capture_output=True, text=True
        ).stdout.split("\n")
        dirty = [line[3:] for line in dirty if line.strip()]
        return head, dirty
    except OSError:
        return "?", []


# --------------------------------------------------------------------------------------------
# One exported case in LIGGGHTS and in jaxchute (tools/liggghts_crosscheck.py and the studies
# beside it): each run cached under RUNS/<tag>/, with its wall and CPU seconds.
# --------------------------------------------------------------------------------------------


def case_tag(cfg, overrides) -> str:
    """A readable, unique name of the case: the overrides plus a hash of the resolved config."""
    base = replace(cfg, chute={"angle_deg": 0.0}, insertion={"seed": 0})
    # [optimise] (the last section) never changes a run: hashed without it, as before it existed
    simulated = config_to_toml(base).split("\n[optimise]\n")[0]
    digest = hashlib.sha1(simulated.encode()).hexdigest()[:8]
    words = [o.split("=", 1) for o in overrides]
    short = "_".join(f"{k.split('.')[-1]}{re.sub(r'[^A-Za-z0-9.,-]', '', v)}" for k, v in words)
    return (short[:60] + "_" if short else "") + digest


def run_name(code: str, angle: float, seed: int) -> str:
    return f"{code}_a{angle:g}_s{seed}"


PRIMITIVE_WALL = (
    "fix walls  all wall/gran {model} primitive type {type} zcylinder {radius!r} 0.0 0.0\n"
    "fix endw2  all wall/gran {model} primitive type {type} zplane 0.0"
)


# the deck's mesh-wall command, continued on its next line (write_deck's)
MESH_WALL = re.compile(r"^fix walls +all wall/gran (model .*?) mesh &\n +n_meshes \d+ meshes [^\n]*$", re.M)


def liggghts_code(segments=None, primitive=False) -> str:
    """The run-name prefix of a LIGGGHTS run: liggghts, liggghts_n<segments> (an explicit facet
    count around the half-pipe) or liggghtsprim."""
    return "liggghtsprim" if primitive else "liggghts" if segments is None else f"liggghts_n{segments}"


def run_liggghts(cfg, angle, seed, runs: Path, primitive=False, segments=None) -> Path:
    """The LIGGGHTS run of (angle, seed) in runs/liggghts_a*_s*/ (its deck and outputs); with
    `segments` facets around the half-pipe (write_deck's; default pipe_segments) in
    runs/liggghts_n<segments>_a*_s*/. With `primitive` (a diagnostic of the single-bead check
    only), the exported mesh walls are replaced by LIGGGHTS's exact primitive cylinder (a full
    cylinder: no open rim) and a plane at z = 0 in runs/liggghtsprim_a*_s*/."""
    name = run_name(liggghts_code(segments, primitive), angle, seed)
    out, meta = runs / name, runs / f"{name}.json"
    if meta.is_file() and (out / "exit_raw.txt").is_file():
        return out
    if out.exists():
        shutil.rmtree(out)
    deck = write_deck(cfg, angle, seed, out, segments=segments)
    if primitive:
        text = deck.read_text()
        wall = MESH_WALL.search(text)
        if wall is None:
            raise RuntimeError(f"{deck}: no mesh-wall command to replace by the primitive cylinder")
        primitive_walls = PRIMITIVE_WALL.format(model=wall[1], type=len(cfg.species) + 1, radius=cfg.chute.radius)
        deck.write_text(text[: wall.start()] + primitive_walls + text[wall.end() :])
    log(f"LIGGGHTS {name} ...")
    rc, wall, cpu = timed(["liggghts", "-in", "in.chute", "-echo", "none", "-nocite"], out, out / "screen.txt")
    text = (out / "screen.txt").read_text(errors="replace")
    if rc != 0 or "ERROR" in text or "FINISHED" not in text:
        raise RuntimeError(f"LIGGGHTS failed in {out} (status {rc}); see screen.txt:\n{text[-1500:]}")
    write_replay(out)
    meta.write_text(json.dumps({"wall_s": wall, "cpu_s": cpu, "command": "liggghts -in in.chute"}))
    log(f"LIGGGHTS {name}: {wall:.0f} s wall, {cpu:.0f} s CPU")
    return out


def run_jaxchute(config_path, overrides, angle, seed, runs: Path, replay: Path | None) -> Path:
    """jaxchute's run of (angle, seed), replaying `replay` (LIGGGHTS's insert.csv) if given."""
    name = run_name("replay" if replay else "own", angle, seed)
    out, meta = runs / f"{name}.h5", runs / f"{name}.json"
    if meta.is_file() and out.is_file():
        return out
    sets = list(overrides) + ([f'insertion.replay="{replay.resolve()}"'] if replay else [])
    cmd = [
        sys.executable,
        "-m",
        "jaxchute",
        "run",
        *([str(config_path)] if config_path else []),
        "--angle",
        f"{angle:g}",
        "--seed",
        str(seed),
        *itertools.chain(*(("--set", s) for s in sets)),
        "--out",
        str(out.resolve()),
    ]
    log(f"jaxchute {name} ...")
    rc, wall, cpu = timed(cmd, ROOT, runs / f"{name}.log", runs / f"{name}.err")
    if rc != 0 or not out.is_file():
        raise RuntimeError(f"jaxchute failed (status {rc}): {' '.join(cmd)}; see {runs / (name + '.err')}")
    meta.write_text(json.dumps({"wall_s": wall, "cpu_s": cpu, "command": " ".join(cmd)}))
    log(f"jaxchute {name}: {wall:.0f} s wall, {cpu:.0f} s CPU")
    return out


def _volume(d):
    return np.pi / 6 * np.asarray(d, dtype=float) ** 3


def load_liggghts(path: Path, cfg) -> dict:
    exits = read_exits(path)
    thermo = read_thermo(path / "log.liggghts")
    inflow = read_inflow(path)
    release = dict(zip(inflow["id"].tolist(), inflow["release_time"].tolist()))
    n_in = len(inflow["id"])
    large = len(cfg.species) - 1
    vol = _volume(inflow["diameter"])
    lost = n_in - len(exits["time"]) - int(thermo["n_in_chute"][-1])
    # lost(t): released by t, minus exited, minus in the chute
    released_t = np.searchsorted(np.sort(inflow["release_time"]), thermo["time"] + 1e-12, side="right")
    return {
        "exit_time": exits["time"],
        "exit_species": exits["species"],
        "exit_velocity": exits["velocity"],
        "exit_diameter": exits["diameter"],
        "exit_release": np.array([release[int(i)] for i in exits["id"]]),
        "n_inserted": n_in,
        "n_exited": len(exits["time"]),
        "n_lost": lost,
        "n_left_in_chute": int(thermo["n_in_chute"][-1]),
        "phi_bar": float(vol[inflow["species"] == large].sum() / vol.sum()),
        "release_time": inflow["release_time"],
        "release_species": inflow["species"],
        "release_position": inflow["release_position"],
        "series_step": thermo["step"],
        "series_time": thermo["time"],
        "series_n": thermo["n_in_chute"],
        "series_v": thermo["velocity_mean_by_species"],
        "series_lost": released_t - thermo["n_exited"] - thermo["n_in_chute"],
    }


def load_jaxchute(path: Path, cfg, inflow_release=None) -> dict:
    from jaxchute.results import load_results

    r = load_results(path).runs[0]
    diameters = np.array([s.diameter for s in cfg.species])
    ser = r.series
    step = np.asarray(ser["step"], dtype=np.int64)
    out = {
        "exit_time": np.asarray(r.exit_time),
        "exit_species": np.asarray(r.exit_species, dtype=int),
        "exit_velocity": np.asarray(r.exit_velocity),
        "exit_diameter": diameters[np.asarray(r.exit_species)],
        "exit_release": np.asarray(r.exit_release_time),
        "n_inserted": r.n_inserted,
        "n_exited": r.n_exited,
        "n_lost": r.n_lost,
        "n_left_in_chute": r.n_inserted - r.n_exited - r.n_lost,
        "phi_bar": float(r.extra_attrs.get("phi_bar", math.nan)),
        "series_step": step,
        "series_time": np.asarray(ser["time"]),
        "series_n": np.asarray(ser["n_in_chute"]),
        "series_v": np.asarray(ser["velocity_mean_by_species"]),
        "series_lost": np.asarray(ser["n_lost"]),
        "completed": r.completed,
        "message": r.message,
    }
    if inflow_release is not None:
        out.update(inflow_release)
    return out


# --------------------------------------------------------------------------------------------
# The fine angle sweep of the estimator studies (studies/estimator_*.py, angle_optimisation.py).
# --------------------------------------------------------------------------------------------


ANGLE_RUNS = ROOT / "runs" / "angle_optimisation"
"""The fine sweep of each mixture (angle_optimisation.py, estimator_comparison.py; gitignored)."""
SWEEP_RUNS = ROOT / "runs" / "estimators"
"""cached_sweep's files, one per mixture, size and angle (gitignored)."""
SWEEP_ANGLES = [15.0 + 2.5 * i for i in range(19)]
SWEEP_SEEDS = [0, 1, 2]
# the denser, strongly dissipative mixture of issue 4, item 5: restitution and friction 0.5 everywhere
MIXTURES = {
    "paper": [],
    "dissipative": ["material.restitution=0.5", "material.friction=0.5", "wall.restitution=0.5", "wall.friction=0.5"],
}


def base_config(mixture, particles):
    return load_config(None, [f"insertion.n_particles={particles}", *MIXTURES[mixture]])


def cached_sweep(config, mixture, angles, seeds, cases_per_batch=6):
    """The runs of every (angle, seed) case, angle-major, with the wall time of the runs made now
    (0 when all were cached). Each angle's runs are kept in
    SWEEP_RUNS/sweep_<mixture>_<particles>_<angle>.h5, whichever seeds were run so far (a later
    call adds the seeds it lacks); the missing cases run `cases_per_batch` at a time, each
    batch's angles written when it ends, so a stopped sweep loses one batch at most."""
    from jaxchute.sweep import run_cases  # imports jax

    particles = config.insertion.n_particles
    path = lambda a: SWEEP_RUNS / f"sweep_{mixture}_{particles}_{a:g}.h5"  # noqa: E731
    SWEEP_RUNS.mkdir(parents=True, exist_ok=True)
    held = {a: (load_results(path(a)).runs if path(a).exists() else []) for a in angles}
    todo = [(a, s) for a in angles for s in seeds if s not in {int(r.seed) for r in held[a]}]
    t = time.perf_counter()
    for b in range(0, len(todo), cases_per_batch):
        batch = todo[b : b + cases_per_batch]
        runs = run_cases(config, batch, progress=True)
        for (a, _s), r in zip(batch, runs):
            held[a].append(r)
        for a in sorted({a for a, _s in batch}):
            write_results(path(a), held[a], command=f"experiments fine sweep {mixture} {particles} {a:g}")
    wall = time.perf_counter() - t
    by_case = {(a, int(r.seed)): r for a in angles for r in held[a]}
    return [by_case[(a, s)] for a in angles for s in seeds], wall


def swept_curve(runs, config, angles=SWEEP_ANGLES, seeds=SWEEP_SEEDS):
    """{scalar: (angles, per-seed values (A, S))} of a sweep's runs over `angles` and `seeds`
    (default the fine sweep's; the config's objective)."""
    from jaxchute import estimators as est  # imports jax

    angles, seeds = [float(a) for a in angles], [int(s) for s in seeds]
    values = {k: np.full((len(angles), len(seeds)), np.nan) for k in est.SCALARS}
    for r in runs:
        i, j = angles.index(float(r.angle_deg)), seeds.index(int(r.seed))
        for k, v in est.scalars_of(r, config).items():
            values[k][i, j] = v
    return np.array(angles), values


def seed_band(values):
    """Mean and standard error over the seeds (axis 1) of per-seed values (A, S)."""
    return (
        np.nanmean(values, axis=1),
        np.nanstd(values, axis=1, ddof=1) / np.sqrt(np.sum(np.isfinite(values), axis=1)),
    )


def local_slope(angles, values, theta0, half_width=7.5):
    """Least-squares slope (per deg) of every per-seed value within +-half_width of theta0, and
    its standard error from the residuals."""
    a = np.repeat(angles[:, None], values.shape[1], axis=1).ravel()
    v = values.ravel()
    keep = (np.abs(a - theta0) <= half_width + 1e-9) & np.isfinite(v)
    x, y = a[keep] - theta0, v[keep]
    X = np.stack([np.ones_like(x), x], axis=1)
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    residual = y - X @ coef
    cov = np.linalg.inv(X.T @ X) * (residual @ residual) / max(len(y) - 2, 1)
    return float(coef[1]), float(math.sqrt(cov[1, 1])), float(coef[0])
