#!/usr/bin/env python3
"""The dense case's residence times in LIGGGHTS against the facet count of its half-pipe
(issue 15, the last item).

    python -m experiments.studies.dense_facets [CONFIG] [--angle 30] [--seeds 0,1,2] [--segments 64,192,384]
        [--primitive] [--replay] [--set material.restitution=0.5 ...] [--runs runs/dense_facets]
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

--primitive: also LIGGGHTS with its exact primitive cylinder instead of the mesh (a full cylinder,
closed above the rim: only for a case whose insertion face lies inside the circle, which the
paper case's does not; it is refused otherwise). --replay: also jaxchute replaying the inflow of
each seed's LIGGGHTS run at the first facet count (the same particles: the flow alone), compared
with every LIGGGHTS run of that seed, paired.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from experiments import common as xc
from experiments.common import ROOT
from experiments.studies import inflow_crosscheck as ic
from jaxchute import sizes
from jaxchute.config import config_to_toml, load_config
from jaxchute.liggghts import pipe_segments, read_inflow


def _ints(text):
    return [int(x) for x in text.split(",") if x.strip()]


EXACT = "LIGGGHTS exact cylinder"
EMULATED_OVERLAPS = (1e-6, 5e-6, 20e-6, 60e-6)  # m: a small bead at rest (0.85 um) to impacts (pipe_segments)
JAX = "jaxchute stream"


def replay_label(segments) -> str:
    return f"jaxchute replaying LIGGGHTS {segments[0]}'s inflow"


def codes_of(segments, primitive, replay=False) -> list[tuple[str, str, int | None]]:
    """(label, run-name prefix, facet count: None for an exact cylinder) of every code compared,
    LIGGGHTS's first, jaxchute's stream inflow last."""
    out = [(f"LIGGGHTS {n} facets", xc.liggghts_code(n), n) for n in segments]
    out += [(EXACT, xc.liggghts_code(primitive=True), None)] if primitive else []
    out += [(replay_label(segments), "replay", None)] if replay else []
    return out + [(JAX, "stream", None)]


def check_primitive(cfg) -> None:
    """LIGGGHTS's primitive cylinder is whole: a bead inserted outside its circle is lost."""
    ins, rc = cfg.insertion, cfg.chute.radius
    reach = max(math.hypot(x, y) for x in ins.face_x for y in ins.face_y) + sizes.largest(cfg.species) / 2
    if reach > rc:
        raise SystemExit(
            f"--primitive: insertion.face_x = {list(ins.face_x)}, insertion.face_y = {list(ins.face_y)} reach "
            f"{reach:.4g} m from the axis, outside LIGGGHTS's whole primitive cylinder (radius {rc} m); "
            "allowed: a face whose corners plus the largest radius lie inside it"
        )


def run_all(config, overrides, cfg, angle, seeds, segments, primitive, replay, stream, runs: Path) -> None:
    """Seed by seed (an interrupted study has every code of its first seeds): LIGGGHTS at each
    facet count and with the exact cylinder, jaxchute replaying the first one's inflow, then
    jaxchute's stream inflow."""
    for seed in seeds:
        for n in segments:
            xc.run_liggghts(cfg, angle, seed, runs, segments=n)
        if primitive:
            xc.run_liggghts(cfg, angle, seed, runs, primitive=True)
        if replay:
            lig = runs / xc.run_name(xc.liggghts_code(segments[0]), angle, seed)
            xc.run_jaxchute(config, overrides, angle, seed, runs, lig / "insert.csv")
        if stream:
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


def mesh_contacts(rc, r, delta, n, samples=4001):
    """LIGGGHTS's contacts of a sphere (radius r, m) with the half-pipe in n facets, emulated in the
    cross-section (the facets are exact along z), read from LIGGGHTS-PUBLIC's tri_mesh_I.h,
    surface_mesh_I.h and fix_contact_history_mesh_I.h: each triangle gives one contact at its
    feature nearest the centre (face, edge or corner); an edge shared by two facets is active on
    the one later in the STL (higher id: facet k+1 of k, k+1), the other returns no contact there;
    edges and corners inside a facet (coplanar triangles) are inactive; a second face contact is
    dropped only with a coplanar neighbour (normals within acos(1 - 1e-5) = 0.26 deg, never the
    case here: pi / n is 0.47 deg at n = 384). The centre is swept across the two facets at the
    bottom at the distance rc - r + delta from the axis (exact-cylinder overlap delta, m). Returns
    the mean number of contacts, the fraction of positions with two or more, and the mean ratio
    of the Hertz force (sum over contacts of overlap^1.5 along each contact's normal) to that of
    one contact at the sphere's deepest overlap with the faceted surface (the polygon)."""
    a = math.pi / n
    phi = np.linspace(-a, a, samples)  # the bottom vertex (a facet edge) at phi = 0
    d = rc - r + delta
    centre = np.stack([d * np.sin(phi), -d * np.cos(phi)], axis=1)
    theta = np.pi + np.arange(n + 1) * np.pi / n  # the vertices around the semicircle, in STL order
    vertex = np.stack([rc * np.cos(theta), rc * np.sin(theta)], axis=1)
    force, count, deepest = np.zeros_like(centre), np.zeros(samples, int), np.zeros(samples)
    for f in range(n):
        p, q = vertex[f], vertex[f + 1]
        width = np.linalg.norm(q - p)
        along = (q - p) / width
        t = (centre - p) @ along
        face = (t >= 0) & (t <= width)
        # beyond its lower vertex: facet f owns that edge (the rim's edge at f = 0 is its own);
        # beyond its upper vertex: facet f + 1 owns it, except the far rim's (f = n - 1)
        nearest = np.where(face[:, None], p + np.clip(t, 0, width)[:, None] * along, np.where((t < 0)[:, None], p, q))
        active = face | (t < 0) | (f == n - 1)
        gap = centre - nearest
        dist = np.linalg.norm(gap, axis=1)
        overlap = r - dist
        deepest = np.maximum(deepest, overlap)  # the polygon's own penetration (any feature, active or not)
        on = active & (overlap > 0)
        force += np.where(on[:, None], (np.clip(overlap, 0, None) ** 1.5 / dist)[:, None] * gap, 0.0)
        count += on
    ratio = np.linalg.norm(force, axis=1) / np.clip(deepest, 1e-30, None) ** 1.5
    return float(count.mean()), float((count >= 2).mean()), float(ratio.mean())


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


def report(cfg, overrides, angle, seeds, segments, primitive, replay, runs: Path, out: Path, argv) -> None:
    names = [s.name for s in cfg.species]
    ns = len(names)
    rc = cfg.chute.radius
    head, dirty = xc.git_state()
    codes = codes_of(segments, primitive, replay)
    flows = {}  # (label, seed) -> (run, flow means, wall s)
    for label, prefix, _ in codes:
        for seed in seeds:
            run, wall = load(prefix, angle, seed, cfg, runs)
            if run is not None:
                flows[label, seed] = (run, ic.flow_means(run, ns), wall)
    L = ["# The dense case in LIGGGHTS against its half-pipe's facet count, and jaxchute's stream inflow", ""]
    L.append(
        f"Written by `{('python -m experiments.studies.dense_facets ' + ' '.join(argv)).strip()}` on "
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
    L.append("## How LIGGGHTS meets a faceted wall (emulated from its source)")
    L.append("")
    L.append(
        "`mesh_contacts`: a sphere at the pipe's bottom pressed delta into the exact cylinder, its centre swept "
        "across the two facets there. LIGGGHTS computes one contact per triangle (face, or an active edge or corner) "
        "and drops a second face contact only with a coplanar neighbour, which adjacent facets never are here: a "
        "sphere reaching across a facet edge gets the face contact of its facet and an edge contact with the next "
        "one, each with nearly the whole overlap. Columns: mean contacts; fraction of positions with two or more; "
        "mean ratio of the summed Hertz force to one contact at the sphere's deepest overlap with the faceted "
        "surface (1: no double counting)."
    )
    L.append("")
    cols = ["N", "bead diameter (mm)"] + [f"delta {1e6 * d:g} um" for d in EMULATED_OVERLAPS]
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    for n in segments:
        for s in cfg.species:
            cells = [str(n), f"{1e3 * s.diameter:g}"]
            for delta in EMULATED_OVERLAPS:
                mean, two, ratio = mesh_contacts(rc, s.diameter / 2, delta, n)
                cells.append(f"{mean:.2f}; {two:.2f}; {ratio:.2f}")
            L.append("| " + " | ".join(cells) + " |")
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

    # ---- the facet counts (and the replay), paired by seed
    ligs = [c for c in codes if c[1].startswith("liggghts")]
    base = codes[0][0]
    # (a, b): a - b of the same seed: each LIGGGHTS run against the first facet count's, the replay
    # (of the first's inflow, which every LIGGGHTS run of the seed shares) against each
    paired = [(label, base) for label, _, _ in ligs[1:]]
    paired += [(label, lig) for label, prefix, _ in codes if prefix == "replay" for lig, _, _ in ligs]
    L.append("## Paired by seed (the same inflow)")
    L.append("")
    L.append(
        "Per seed the difference of the means (same inflow where the table above says identical, so the seeds' "
        "inflow variation cancels); over seeds its mean +- the SE of that mean (the paired differences' std / "
        "sqrt(seeds)) and, in brackets, the particles' SE of the difference (sqrt(SE_a^2 + SE_b^2) per seed, "
        "pooled over seeds). The slope: least squares of the per-seed means on N (and on the sagitta) with one "
        "intercept per seed, +- its SE from the residuals (dof in parentheses)."
    )
    L.append("")
    cols = ["quantity", "species"] + [f"{a} - {b} (ms)" for a, b in paired]
    cols += [
        "slope (ms per 100 facets)",
        "slope (ms per um of sagitta" + (", exact cylinder at 0)" if primitive else ")"),
    ]
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    for q, qname in (("res", "mean residence time"), ("exit", "mean exit time")):
        for k in range(ns):
            cells = [qname, names[k]]
            for a, b in paired:
                v, v0 = values(a, q, k), values(b, q, k)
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
                for label, _, n in ligs:
                    if n is None and not with_exact:
                        continue
                    for s, val in values(label, q, k).items():
                        xs.setdefault(s, []).append(x_of(n))
                        ys.setdefault(s, []).append(1e3 * val[0])
                b, se, dof = slope(xs, ys)
                cells.append(f"{b:+.2f} +- {se:.2f} ({dof})" if dof > 0 else "")
            L.append("| " + " | ".join(cells) + " |")
    L.append("")

    # ---- jaxchute against each facet count
    jax = codes[-1][0]
    if not any(label == jax for label, _ in flows):  # run with --no-stream
        return _write(out, L)
    L.append(f"## {jax} minus LIGGGHTS at each facet count")
    L.append("")
    L.append(
        "Independent draws (jaxchute's stream inflow against insert/stream's): the difference of the means over "
        "seeds, in units of the combined seed SE sqrt(SE_a^2 + SE_b^2) and of the combined particle SE."
    )
    L.append("")
    cols = ["quantity", "species"] + [f"{jax} - {label} (ms; seed SE units; particle SE units)" for label, _, _ in ligs]
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    for q, qname in (("res", "mean residence time"), ("exit", "mean exit time")):
        for k in range(ns):
            cells = [qname, names[k]]
            vj = values(jax, q, k)
            for label, _, _ in ligs:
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
    _write(out, L)


def _write(out: Path, lines) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {out}", file=sys.stderr)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config", nargs="?", default=None, help="a TOML case (default: the packaged paper case)")
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--seeds", type=_ints, default=[0, 1, 2])
    p.add_argument("--segments", type=_ints, default=[64, 192, 384], help="facet counts around the half-pipe")
    p.add_argument(
        "--primitive",
        action="store_true",
        help="also LIGGGHTS with its exact (whole) primitive cylinder: for a face inside the circle only",
    )
    p.add_argument("--replay", action="store_true", help="also jaxchute replaying the first facet count's inflow")
    p.add_argument(
        "--stream",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run jaxchute's stream inflow (default: yes; the report shows what is cached)",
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
        if args.primitive:
            check_primitive(cfg)
        run_all(
            args.config,
            overrides,
            cfg,
            args.angle,
            args.seeds,
            args.segments,
            args.primitive,
            args.replay,
            args.stream,
            runs,
        )
    if not args.runs_only:
        argv = argv if argv is not None else sys.argv[1:]
        report(
            cfg,
            overrides,
            args.angle,
            args.seeds,
            args.segments,
            args.primitive,
            args.replay,
            runs,
            Path(args.out),
            argv,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
