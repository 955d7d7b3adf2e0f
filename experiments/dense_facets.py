#!/usr/bin/env python3
"""The dense case's residence times in LIGGGHTS against the facet count of its half-pipe
(issue 15, the last item).

    python experiments/dense_facets.py [CONFIG] [--angle 30] [--seeds 0,1,2] [--segments 64,192,384]
        [--set material.restitution=0.5 ...] [--runs runs/dense_facets]
        [--out experiments/results/dense_facets.md] [--runs-only | --report-only]

LIGGGHTS's half-pipe is a faceted mesh (export-liggghts's --pipe-segments N facets around the
semicircle), jaxchute's an exact cylinder. For each seed it runs, one process at a time and
cached under RUNS/ (a rerun redoes only what is missing): LIGGGHTS with each facet count of
--segments (the same seed's insert/stream draws, whatever the mesh: the report checks that the
inflows are the same, which pairs the facet counts seed by seed), and jaxchute with its stream
inflow (insertion.mode = "stream"). It reports per run and per species the mean residence and exit
times, over the seeds their mean and SE, each facet count's paired difference from the first one
(mean and SE over seeds of the per-seed differences), a least-squares slope in ms per facet
against N and against the facets' sagitta Rc (1 - cos(pi / 2N)), and jaxchute's difference from
each facet count. The default case is the dense one: 30 degrees, e = mu = 0.5 for particles and
walls, 2000 particles.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "experiments"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import inflow_crosscheck as ic  # noqa: E402
import liggghts_crosscheck as xc  # noqa: E402

from jaxchute.config import config_to_toml, load_config  # noqa: E402
from jaxchute.liggghts import pipe_segments, read_inflow  # noqa: E402


def _ints(text):
    return [int(x) for x in text.split(",") if x.strip()]


EXACT = "LIGGGHTS exact cylinder"
JAX = "jaxchute stream"


def codes_of(segments, primitive) -> list[tuple[str, str, int | None]]:
    """(label, run-name prefix, facet count: None for an exact cylinder) of every code compared."""
    out = [(f"LIGGGHTS {n} facets", xc.liggghts_code(n), n) for n in segments]
    out += [(EXACT, xc.liggghts_code(primitive=True), None)] if primitive else []
    return out + [(JAX, "stream", None)]


def run_all(config, overrides, cfg, angle, seeds, segments, primitive, runs: Path) -> None:
    """Seed by seed (an interrupted study has every code of its first seeds): LIGGGHTS at each
    facet count and with the exact cylinder, then jaxchute's stream inflow."""
    for seed in seeds:
        for n in segments:
            xc.run_liggghts(cfg, angle, seed, runs, segments=n)
        if primitive:
            xc.run_liggghts(cfg, angle, seed, runs, primitive=True)
        ic.run_mode(config, overrides, "stream", angle, seed, runs)


def load(prefix, angle, seed, cfg, runs: Path):
    """A cached run's exits and release times (None if not run), and its wall seconds."""
    name = xc.run_name(prefix, angle, seed)
    meta = runs / f"{name}.json"
    if not meta.is_file():
        return None, math.nan
    run = (
        xc.load_liggghts(runs / name, cfg)
        if prefix.startswith("liggghts")
        else xc.load_jaxchute(runs / f"{name}.h5", cfg)
    )
    return run, json.loads(meta.read_text())["wall_s"]


# --------------------------------------------------------------------------------------------
# The analysis.
# --------------------------------------------------------------------------------------------


def same_inflow(runs: Path, angle, seed, codes) -> str:
    """Whether the LIGGGHTS runs of one seed inserted the same particles (id, type, insertion and
    release step, position) at every facet count: 'identical', or the largest differences."""
    dirs = {
        label: runs / xc.run_name(prefix, angle, seed) for label, prefix, _ in codes if prefix.startswith("liggghts")
    }
    flows = {label: read_inflow(d) for label, d in dirs.items() if _done(d)}
    if len(flows) < 2:
        return "one run"
    (n0, f0), *rest = flows.items()
    notes = []
    for n, f in rest:
        if len(f["id"]) != len(f0["id"]) or not np.array_equal(f["id"], f0["id"]):
            notes.append(f"{n} vs {n0}: different particles")
            continue
        dt = max(float(np.max(np.abs(f[k] - f0[k]))) for k in ("insert_time", "release_time"))
        dx = float(np.max(np.abs(f["position"] - f0["position"])))
        same_species = np.array_equal(f["species"], f0["species"])
        if dt == 0 and dx == 0 and same_species:
            continue
        notes.append(
            f"{n} vs {n0}: times differ by up to {dt:.3g} s, positions by {dx:.3g} m, "
            f"species {'the same' if same_species else 'differ'}"
        )
    return "identical" if not notes else "; ".join(notes)


def _done(path: Path) -> bool:
    return (path.parent / f"{path.name}.json").is_file()


def sagitta(radius, n) -> float:
    """How far (m) a facet of a half-pipe in n facets lies inside the circle, at its middle."""
    return radius * (1 - math.cos(math.pi / (2 * n)))


def slope(xs_by_seed: dict, ys_by_seed: dict) -> tuple[float, float, int]:
    """Least-squares slope of y on x with one intercept per seed (the paired design: each seed's
    values centred on their mean), its SE from the residuals, and the residual degrees of freedom."""
    x, y, groups = [], [], 0
    for seed, xs in xs_by_seed.items():
        if len(xs) < 2:
            continue
        xs, ys = np.asarray(xs, float), np.asarray(ys_by_seed[seed], float)
        x.append(xs - xs.mean())
        y.append(ys - ys.mean())
        groups += 1
    if not x:
        return math.nan, math.nan, 0
    x, y = np.concatenate(x), np.concatenate(y)
    b = float(np.dot(x, y) / np.dot(x, x))
    dof = len(x) - groups - 1
    se = math.sqrt(np.sum((y - b * x) ** 2) / dof / np.dot(x, x)) if dof > 0 else math.nan
    return b, se, dof


def report(cfg, overrides, angle, seeds, segments, primitive, runs: Path, out: Path, argv) -> None:
    names = [s.name for s in cfg.species]
    ns = len(names)
    rc = cfg.chute.radius
    head, dirty = xc._git_state()
    codes = codes_of(segments, primitive)
    flows = {}  # (label, seed) -> (run, flow means, wall s)
    for label, prefix, _ in codes:
        for seed in seeds:
            run, wall = load(prefix, angle, seed, cfg, runs)
            if run is not None:
                flows[label, seed] = (run, ic.flow_means(run, ns), wall)
    L = ["# The dense case in LIGGGHTS against its half-pipe's facet count, and jaxchute's stream inflow", ""]
    L.append(
        f"Written by `{('python experiments/dense_facets.py ' + ' '.join(argv)).strip()}` on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; jaxchute at git {head}"
        + (f" with uncommitted changes in {', '.join(dirty)}" if dirty else "")
        + "."
    )
    L.append("")
    L.append(
        f"**Case**: the packaged paper case with `{' '.join('--set ' + o for o in overrides)}` at {angle:g} degrees, "
        f"{cfg.insertion.n_particles} particles; LIGGGHTS on the deck of `jaxchute export-liggghts --pipe-segments N` "
        f"(the default N is {pipe_segments(cfg)}), "
        + (
            "LIGGGHTS with its exact primitive cylinder instead of the mesh (`wall/gran ... primitive zcylinder`, "
            "a full cylinder: closed above the rim, and the end wall a plane z = 0), "
            if primitive
            else ""
        )
        + f'jaxchute with `insertion.mode="stream"` (its exact half-cylinder). '
        f"Seeds {', '.join(map(str, seeds))}. Runs cached in `{ic._shown(runs)}/`, one process at a time "
        "on a shared 2-core machine."
    )
    L.append("")
    L.append(
        "Facets: width pi Rc / N and sagitta Rc (1 - cos(pi / 2N)) (how far a facet's middle lies inside the circle):"
    )
    L.append("")
    L.append("| N | facet width (mm) | sagitta (um) |")
    L.append("|---|---|---|")
    for n in segments:
        L.append(f"| {n} | {1e3 * math.pi * rc / n:.3f} | {1e6 * sagitta(rc, n):.2f} |")
    L.append("")
    L.append("## The inflows")
    L.append("")
    L.append(
        "insert/stream draws from the deck's seeds, which come from the jaxchute seed alone: per seed, the "
        "LIGGGHTS runs' recorded inflows (ins_dump.txt: ids, types, insertion and release steps, positions) compared "
        "across the facet counts. Where identical, the facet counts are paired seed by seed (the same particles "
        "enter; only the flow differs)."
    )
    L.append("")
    L.append("| seed | LIGGGHTS inflows across facet counts |")
    L.append("|---|---|")
    for seed in seeds:
        L.append(f"| {seed} | {same_inflow(runs, angle, seed, codes)} |")
    L.append("")
    L.append("## Per run")
    L.append("")
    L.append(
        "Per species the mean over the exited particles, +- its SE (std / sqrt n). Residence = exit - release time."
    )
    L.append("")
    cols = ["code", "seed", "exited", "lost", "wall s"]
    cols += [f"residence {n} (s)" for n in names] + [f"exit {n} (s)" for n in names]
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    for (label, seed), (run, fm, wall) in flows.items():
        cells = [label, str(seed), str(run["n_exited"]), str(run["n_lost"]), f"{wall:.0f}"]
        cells += [f"{fm[k]['res'][0]:.4f} +- {fm[k]['res'][1]:.4f}" for k in range(ns)]
        cells += [f"{fm[k]['exit'][0]:.4f} +- {fm[k]['exit'][1]:.4f}" for k in range(ns)]
        L.append("| " + " | ".join(cells) + " |")
    L.append("")

    def values(label, q, k):
        return {seed: flows[label, seed][1][k][q] for seed in seeds if (label, seed) in flows}

    L.append("## Over the seeds")
    L.append("")
    L.append(
        "Mean over seeds +- the SE of that mean (the seeds' std / sqrt(seeds)) [+- the particles' SE of that "
        "mean, sqrt(sum of the runs' SE^2) / seeds]."
    )
    L.append("")
    cols = ["quantity", "species"] + [f"{label} (seeds)" for label, _, _ in codes]
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    for q, qname in (("res", "mean residence time (s)"), ("exit", "mean exit time (s)")):
        for k in range(ns):
            cells = [qname, names[k]]
            for label, _, _ in codes:
                v = values(label, q, k)
                if not v:
                    cells.append("")
                    continue
                m, se = ic.over_seeds([x[0] for x in v.values()])
                cells.append(f"{m:.4f} +- {se:.4f} [{ic.pooled_se([x[1] for x in v.values()]):.4f}] ({len(v)})")
            L.append("| " + " | ".join(cells) + " |")
    L.append("")

    # ---- the facet counts, paired by seed
    base = codes[0][0]
    L.append(f"## LIGGGHTS's facet counts, paired by seed (each minus {base})")
    L.append("")
    L.append(
        "Per seed the difference of the means (same inflow where the table above says identical, so the seeds' "
        "inflow variation cancels); over seeds its mean +- the SE of that mean (the paired differences' std / "
        "sqrt(seeds)) and, in brackets, the particles' SE of the difference (sqrt(SE_a^2 + SE_b^2) per seed, "
        "pooled over seeds). The slope: least squares of the per-seed means on N (and on the sagitta) with one "
        "intercept per seed, +- its SE from the residuals (dof in parentheses)."
    )
    L.append("")
    cols = ["quantity", "species"] + [f"{label} - {base} (ms)" for label, _, _ in codes[1:-1]]
    cols += [
        "slope (ms per 100 facets)",
        "slope (ms per um of sagitta" + (", exact cylinder at 0)" if primitive else ")"),
    ]
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    for q, qname in (("res", "mean residence time"), ("exit", "mean exit time")):
        for k in range(ns):
            cells = [qname, names[k]]
            v0 = values(base, q, k)
            for label, _, _ in codes[1:-1]:
                v = values(label, q, k)
                both = [s for s in v if s in v0]
                if not both:
                    cells.append("")
                    continue
                d = [v[s][0] - v0[s][0] for s in both]
                m, se = ic.over_seeds(d)
                pse = ic.pooled_se([math.hypot(v[s][1], v0[s][1]) for s in both])
                per_seed = ", ".join(f"{1e3 * x:+.1f}" for x in d)
                cells.append(f"{1e3 * m:+.1f} +- {1e3 * se:.1f} [{1e3 * pse:.1f}] (seeds: {per_seed})")
            # against N: the meshes; against the sagitta: the meshes and the exact cylinder (sagitta 0)
            for with_exact, x_of in ((False, lambda n: n / 100), (True, lambda n: 1e6 * sagitta(rc, n) if n else 0.0)):
                xs, ys = {}, {}
                for label, _, n in codes[:-1]:
                    if n is None and not with_exact:
                        continue
                    for s, val in values(label, q, k).items():
                        xs.setdefault(s, []).append(x_of(n))
                        ys.setdefault(s, []).append(1e3 * val[0])
                b, se, dof = slope(xs, ys)
                cells.append(f"{b:+.2f} +- {se:.2f} ({dof})")
            L.append("| " + " | ".join(cells) + " |")
    L.append("")

    # ---- jaxchute against each facet count
    jax = codes[-1][0]
    L.append(f"## {jax} minus LIGGGHTS at each facet count")
    L.append("")
    L.append(
        "Independent draws (jaxchute's stream inflow against insert/stream's): the difference of the means over "
        "seeds, in units of the combined seed SE sqrt(SE_a^2 + SE_b^2) and of the combined particle SE."
    )
    L.append("")
    cols = ["quantity", "species"] + [
        f"{jax} - {label} (ms; seed SE units; particle SE units)" for label, _, _ in codes[:-1]
    ]
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    for q, qname in (("res", "mean residence time"), ("exit", "mean exit time")):
        for k in range(ns):
            cells = [qname, names[k]]
            vj = values(jax, q, k)
            for label, _, _ in codes[:-1]:
                v = values(label, q, k)
                if not v or not vj:
                    cells.append("")
                    continue
                (mj, sej), (m, se) = (
                    ic.over_seeds([x[0] for x in vj.values()]),
                    ic.over_seeds([x[0] for x in v.values()]),
                )
                pj, p = ic.pooled_se([x[1] for x in vj.values()]), ic.pooled_se([x[1] for x in v.values()])
                d = mj - m
                cells.append(f"{1e3 * d:+.1f} ({d / math.hypot(sej, se):+.1f}; {d / math.hypot(pj, p):+.1f})")
            L.append("| " + " | ".join(cells) + " |")
    L.append("")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(L) + "\n", encoding="utf-8")
    print(f"wrote {out}", file=sys.stderr)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config", nargs="?", default=None, help="a TOML case (default: the packaged paper case)")
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--seeds", type=_ints, default=[0, 1, 2])
    p.add_argument("--segments", type=_ints, default=[64, 192, 384], help="facet counts around the half-pipe")
    p.add_argument(
        "--primitive",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also LIGGGHTS with its exact primitive cylinder (the limit of many facets; default: yes)",
    )
    p.add_argument("--set", dest="overrides", action="append", default=None, metavar="K=V")
    p.add_argument("--runs", default=str(ROOT / "runs" / "dense_facets"))
    p.add_argument("--out", default=str(ROOT / "experiments" / "results" / "dense_facets.md"))
    g = p.add_mutually_exclusive_group()
    g.add_argument("--runs-only", action="store_true")
    g.add_argument("--report-only", action="store_true")
    args = p.parse_args(argv)
    overrides = ic.DENSE if args.overrides is None else args.overrides
    cfg = load_config(args.config, overrides)
    runs = Path(args.runs)
    runs.mkdir(parents=True, exist_ok=True)
    (runs / "case.toml").write_text(config_to_toml(cfg), encoding="utf-8")
    if not args.report_only:
        run_all(args.config, overrides, cfg, args.angle, args.seeds, args.segments, args.primitive, runs)
    if not args.runs_only:
        argv = argv if argv is not None else sys.argv[1:]
        report(cfg, overrides, args.angle, args.seeds, args.segments, args.primitive, runs, Path(args.out), argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
