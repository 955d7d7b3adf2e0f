#!/usr/bin/env python3
"""jaxchute's two inflows against LIGGGHTS's insert/stream (issue 15, part 3).

    python -m experiments.studies.inflow_crosscheck [CONFIG] [--angle 30] [--seeds 0,1,2]
        [--set material.restitution=0.5 ...] [--runs runs/inflow]
        [--reference tests/data/liggghts] [--out experiments/results/inflow_crosscheck.md]
        [--pipe-segments N] [--runs-only | --report-only]

For each seed it runs, one process at a time (cached under RUNS/<case>/, a rerun redoes only
what is missing, with a `<run>.json` of wall and CPU seconds beside each):
  * LIGGGHTS on the deck `jaxchute export-liggghts` writes (its own insert/stream inflow; with
    --pipe-segments N, N facets around the half-pipe, runs liggghts_n<N>_*, instead of
    jaxchute.liggghts.pipe_segments');
  * jaxchute with insertion.mode = "column" (one random column behind the face);
  * jaxchute with insertion.mode = "stream" (insert/stream's packets, jaxchute/insertion.py);
  * with --replay, jaxchute replaying each LIGGGHTS run's recorded inflow (the same particles),
    which separates the flow from the inflow.
Each code but the replay has its own inflow: the seeds are independent draws, not the same particles.

It reports:
  * the inflows: per species the first, last and mean release time, and the packets (count,
    particles, mean centre depth per species at insertion), for the LIGGGHTS runs, the reference
    runs' insert_*.csv (--reference) and jaxchute's two modes (regenerated: host numpy, seeded);
  * the flow: per species the mean residence time (exit - release) and mean exit time, each
    run's mean with its standard error, the mean over seeds with the SE of that mean (the seeds'
    standard deviation / sqrt(seeds)), and the difference of each jaxchute mode from LIGGGHTS in
    units of the combined SE.
The default case is the dense one of the issue: 30 degrees, e = mu = 0.5 for particles and walls,
2000 particles.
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
from jaxchute.config import config_to_toml, load_config, replace
from jaxchute.insertion import insert_stream, make_inflow, release_step, stream_packets
from jaxchute.liggghts import read_inflow

DENSE = ["material.restitution=0.5", "material.friction=0.5", "wall.restitution=0.5", "wall.friction=0.5"]
MODES = ("column", "stream")
JAXCHUTE = (*MODES, "replay")  # "replay": jaxchute replaying the LIGGGHTS run's own inflow (--replay)
CODES = ("liggghts", *JAXCHUTE)
LABEL = {
    "liggghts": "LIGGGHTS insert/stream",
    "column": "jaxchute column",
    "stream": "jaxchute stream",
    "replay": "jaxchute replaying LIGGGHTS's inflow",
}
REFERENCE = ROOT / "tests" / "data" / "liggghts"  # LIGGGHTS's reference runs (tests/data/README.md)


def run_mode(config_path, overrides, mode, angle, seed, runs: Path) -> Path:
    """jaxchute's run of (angle, seed) with insertion.mode = `mode`, cached in runs/."""
    name = xc.run_name(mode, angle, seed)
    out, meta = runs / f"{name}.h5", runs / f"{name}.json"
    if meta.is_file() and out.is_file():
        return out
    sets = [*overrides, f'insertion.mode="{mode}"']
    cmd = [sys.executable, "-m", "jaxchute", "run", *([str(config_path)] if config_path else [])]
    cmd += ["--angle", f"{angle:g}", "--seed", str(seed), "--out", str(out.resolve()), "--overwrite"]
    for s in sets:
        cmd += ["--set", s]
    xc.log(f"jaxchute {name} ...")
    rc, wall, cpu = xc.timed(cmd, ROOT, runs / f"{name}.log", runs / f"{name}.err")
    if rc != 0 or not out.is_file():
        raise RuntimeError(f"jaxchute failed (status {rc}): {' '.join(cmd)}; see {runs / (name + '.err')}")
    meta.write_text(json.dumps({"wall_s": wall, "cpu_s": cpu, "command": " ".join(cmd)}))
    xc.log(f"jaxchute {name}: {wall:.0f} s wall, {cpu:.0f} s CPU")
    return out


# --------------------------------------------------------------------------------------------
# The inflows.
# --------------------------------------------------------------------------------------------


def inflow_stats(release, species, n_species) -> dict:
    """Per species: first, last and mean release time (s) and the count."""
    out = {}
    for k in range(n_species):
        t = release[species == k]
        out[k] = {"first": t.min(), "last": t.max(), "mean": t.mean(), "n": len(t)}
    return out


def packets(insert_time, depth, species, n_species) -> list[dict]:
    """One row per insertion time: particles, count and mean depth (m) per species."""
    rows = []
    for t in np.unique(insert_time):
        m = insert_time == t
        row = {"t": t, "n": int(m.sum())}
        for k in range(n_species):
            mk = m & (species == k)
            row[k] = (int(mk.sum()), float(depth[mk].mean()) if mk.any() else math.nan)
        rows.append(row)
    return rows


def liggghts_inflow(path: Path, cfg) -> dict:
    inflow = read_inflow(path)
    depth = cfg.chute.insertion_z - inflow["position"][:, 2]
    return {
        "release": inflow["release_time"],
        "species": inflow["species"],
        "insert": inflow["insert_time"],
        "depth": depth,
    }


def reference_inflow(path: Path, cfg) -> dict:
    """A reference run's insert_*.csv (t_release_s, diameter_m, t_insert_s, z_insert_m)."""
    d = np.genfromtxt(path, delimiter=",", names=True)
    diameters = np.array([s.diameter for s in cfg.species])
    species = np.argmin(np.abs(d["diameter_m"][:, None] - diameters[None, :]), axis=1)
    depth = cfg.chute.insertion_z - d["z_insert_m"]
    return {"release": d["t_release_s"], "species": species, "insert": d["t_insert_s"], "depth": depth}


def jaxchute_inflow(cfg, mode, seed) -> dict:
    c = replace(cfg, insertion={"mode": mode, "seed": seed})
    inflow = make_inflow(c, seed=seed)
    out = {"release": inflow.release_time, "species": inflow.species}
    if mode == "stream":
        ins = insert_stream(c, np.random.default_rng(seed))
        assert np.array_equal(np.sort(release_step(c, ins) * c.run.dt), inflow.release_time)
        # the packets in insertion order (the inflow's arrays are in release order)
        out |= {"insert": ins.insert_step * c.run.dt, "depth": -ins.centre[:, 2], "inserted_species": ins.species}
    return out


# --------------------------------------------------------------------------------------------
# The flow.
# --------------------------------------------------------------------------------------------


def load_run(code, angle, seed, cfg, runs: Path, segments=None):
    if code == "liggghts":
        path = runs / xc.run_name(xc.liggghts_code(segments), angle, seed)
        return xc.load_liggghts(path, cfg) if (runs / f"{path.name}.json").is_file() else None
    path = runs / f"{xc.run_name(code, angle, seed)}.h5"
    return xc.load_jaxchute(path, cfg) if (runs / f"{path.stem}.json").is_file() else None


def flow_means(run, n_species) -> dict:
    """Per species: mean residence and exit time with their SE (std / sqrt n), exited count."""
    out = {}
    for k in range(n_species):
        m = run["exit_species"] == k
        res = run["exit_time"][m] - run["exit_release"][m]
        ext = run["exit_time"][m]
        n = int(m.sum())
        out[k] = {
            "res": (res.mean(), res.std(ddof=1) / math.sqrt(n)),
            "exit": (ext.mean(), ext.std(ddof=1) / math.sqrt(n)),
            "n": n,
        }
    return out


def over_seeds(values) -> tuple[float, float]:
    """Mean over seeds and its SE (the seeds' sample standard deviation / sqrt(seeds))."""
    v = np.asarray(values, float)
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan


def pooled_se(run_ses) -> float:
    """The particles' SE of a mean over seeds: sqrt(sum of each run's SE^2) / seeds."""
    return math.sqrt(sum(se**2 for se in run_ses)) / len(run_ses)


# --------------------------------------------------------------------------------------------
# The report.
# --------------------------------------------------------------------------------------------


def _shown(path: Path) -> str:
    path = Path(path).resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _ms(x):
    return f"{1e3 * x:.1f}"


def report(cfg, overrides, angle, seeds, runs: Path, reference: Path, out: Path, argv, segments=None) -> None:
    names = [s.name for s in cfg.species]
    ns = len(names)
    insert_every, extrude = stream_packets(cfg)
    head, dirty = xc.git_state()
    L = ["# jaxchute's inflows against LIGGGHTS's insert/stream", ""]
    L.append(
        f"Written by `{('python -m experiments.studies.inflow_crosscheck ' + ' '.join(argv)).strip()}` on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; jaxchute at git {head}"
        + (f" with uncommitted changes in {', '.join(dirty)}" if dirty else "")
        + "."
    )
    L.append("")
    L.append(
        f"**Case**: the packaged paper case with `{' '.join('--set ' + o for o in overrides)}` at {angle:g} degrees: "
        f"{cfg.insertion.n_particles} particles at {cfg.insertion.mass_rate:g} kg/s, entering at "
        f"{list(cfg.insertion.velocity)} m/s; insert/stream packets every {insert_every} steps "
        f"({insert_every * cfg.run.dt:g} s), {extrude:.7g} m deep; seeds {', '.join(map(str, seeds))} "
        f"(independent draws in each code). Runs cached in `{_shown(runs)}/`."
    )
    L.append("")

    # ---- inflows
    inflows = {}
    for seed in seeds:
        path = runs / xc.run_name(xc.liggghts_code(segments), angle, seed)
        if (runs / f"{path.name}.json").is_file():
            inflows["liggghts", seed] = liggghts_inflow(path, cfg)
        for mode in MODES:
            inflows[mode, seed] = jaxchute_inflow(cfg, mode, seed)
    refs = sorted(reference.glob("insert_*_[AB].csv")) if reference and reference.is_dir() else []  # seed sets A, B
    for p in refs:
        inflows["reference", p.stem.removeprefix("insert_")] = reference_inflow(p, cfg)
    L.append("## The inflows: release times per species")
    L.append("")
    L.append(
        "Release time: the step insert/stream releases a particle (its centre reaches the face) "
        "times dt; jaxchute's modes regenerated from their seeds (what the runs used). `reference` "
        "rows: the project's reference LIGGGHTS runs (`insert_*.csv` of the shared reference set; "
        "angle and seed set in the name; their deck has 64 facets, extrude_length 0.01 m)."
    )
    L.append("")
    cols = ["inflow", "seed"] + [f"{q} {n} (ms)" for n in names for q in ("first", "last", "mean")] + ["counts"]
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    per_code = {}
    for (code, seed), f in inflows.items():
        st = inflow_stats(f["release"], f["species"], ns)
        per_code.setdefault(code, []).append(st)
        cells = [LABEL.get(code, code), str(seed)]
        cells += [_ms(st[k][q]) for k in range(ns) for q in ("first", "last", "mean")]
        cells.append(" / ".join(str(st[k]["n"]) for k in range(ns)))
        L.append("| " + " | ".join(cells) + " |")
    L.append("")
    L.append("Means over the seeds (+- the SE of that mean), and the large minus small mean release time:")
    L.append("")
    cols = (
        ["inflow"] + [f"{q} {n} (ms)" for n in names for q in ("first", "last", "mean")] + ["mean large - small (ms)"]
    )
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    for code, sts in per_code.items():
        cells = [LABEL.get(code, code)]
        for k in range(ns):
            for q in ("first", "last", "mean"):
                m, se = over_seeds([st[k][q] for st in sts])
                cells.append(f"{_ms(m)} +- {_ms(se)}")
        m, se = over_seeds([st[ns - 1]["mean"] - st[0]["mean"] for st in sts])
        cells.append(f"{_ms(m)} +- {_ms(se)}")
        L.append("| " + " | ".join(cells) + " |")
    L.append("")
    L.append("## The packets (insert/stream and the stream mode)")
    L.append("")
    L.append("Per insertion: particles, and per species the count and the mean centre depth behind the face (mm).")
    L.append("")
    cols = ["inflow", "seed", "insert time (s)", "particles"] + [f"{n}: count, depth (mm)" for n in names]
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    for (code, seed), f in inflows.items():
        if "insert" not in f:
            continue
        for row in packets(f["insert"], f["depth"], f.get("inserted_species", f["species"]), ns):
            cells = [LABEL.get(code, code), str(seed), f"{row['t']:.5f}", str(row["n"])]
            cells += [f"{row[k][0]}, {1e3 * row[k][1]:.2f}" for k in range(ns)]
            L.append("| " + " | ".join(cells) + " |")
    L.append("")

    # ---- the flow
    flows = {}
    for code in CODES:
        for seed in seeds:
            run = load_run(code, angle, seed, cfg, runs, segments)
            if run is not None:
                flows[code, seed] = (run, flow_means(run, ns))
    L.append(f"## The flow at {angle:g} degrees: residence and exit times, each code with its own inflow")
    L.append("")
    L.append(
        "Per run: the mean over the exited particles of a species, +- its SE (std / sqrt n). Per code: "
        "the mean of the seeds' means, +- the SE of that mean (the seeds' std / sqrt(seeds): it holds "
        "the inflow's randomness as well as the flow's). Differences from LIGGGHTS in units of the "
        "combined SE sqrt(SE_code^2 + SE_LIGGGHTS^2)."
    )
    L.append("")
    cols = ["code", "seed", "exited", "lost", "wall s"]
    cols += [f"residence {n} (s)" for n in names] + [f"exit {n} (s)" for n in names]
    L.append("| " + " | ".join(cols) + " |")
    L.append("|" + "---|" * len(cols))
    for (code, seed), (run, fm) in flows.items():
        cells = [LABEL[code], str(seed), str(run["n_exited"]), str(run["n_lost"]), f"{run.get('wall_s', math.nan):.0f}"]
        meta = runs / f"{xc.run_name(xc.liggghts_code(segments) if code == 'liggghts' else code, angle, seed)}.json"
        if meta.is_file():
            cells[4] = f"{json.loads(meta.read_text())['wall_s']:.0f}"
        cells += [f"{fm[k]['res'][0]:.4f} +- {fm[k]['res'][1]:.4f}" for k in range(ns)]
        cells += [f"{fm[k]['exit'][0]:.4f} +- {fm[k]['exit'][1]:.4f}" for k in range(ns)]
        L.append("| " + " | ".join(cells) + " |")
    L.append("")
    summary = {}
    for code in CODES:
        fms = [flows[code, s][1] for s in seeds if (code, s) in flows]
        if fms:
            summary[code] = {
                (q, k): (*over_seeds([fm[k][q][0] for fm in fms]), pooled_se([fm[k][q][1] for fm in fms]))
                for q in ("res", "exit")
                for k in range(ns)
            } | {"n": len(fms)}
    if "liggghts" in summary:
        lig = summary["liggghts"]
        cols = ["quantity", "species"] + [f"{LABEL[c]} ({summary[c]['n']} seeds)" for c in summary]
        cols += [f"{LABEL[c]} - LIGGGHTS (seed SE units; particle SE units)" for c in JAXCHUTE if c in summary]
        L.append(
            "Over the seeds: mean +- the SE of the mean over seeds [+- the particles' SE of that mean, "
            "sqrt(sum of the runs' SE^2) / seeds, which leaves out the seed-to-seed variation of the inflow]:"
        )
        L.append("")
        L.append("| " + " | ".join(cols) + " |")
        L.append("|" + "---|" * len(cols))
        for q, qname in (("res", "mean residence time (s)"), ("exit", "mean exit time (s)")):
            for k in range(ns):
                cells = [qname, names[k]]
                cells += [
                    f"{summary[c][q, k][0]:.4f} +- {summary[c][q, k][1]:.4f} [{summary[c][q, k][2]:.4f}]"
                    for c in summary
                ]
                for c in JAXCHUTE:
                    if c not in summary:
                        continue
                    (m, se, pse), (m0, se0, pse0) = summary[c][q, k], lig[q, k]
                    diff = m - m0
                    cells.append(
                        f"{diff * 1e3:+.1f} ms ({diff / math.hypot(se, se0):+.1f}; {diff / math.hypot(pse, pse0):+.1f})"
                    )
                L.append("| " + " | ".join(cells) + " |")
        L.append("")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(L) + "\n", encoding="utf-8")
    print(f"wrote {out}", file=sys.stderr)


def _ints(text):
    return [int(x) for x in text.split(",") if x.strip()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config", nargs="?", default=None, help="a TOML case (default: the packaged paper case)")
    p.add_argument("--angle", type=float, default=30.0)
    p.add_argument("--seeds", type=_ints, default=[0, 1, 2])
    p.add_argument("--set", dest="overrides", action="append", default=None, metavar="K=V")
    p.add_argument("--runs", default=str(ROOT / "runs" / "inflow"))
    p.add_argument("--reference", default=str(REFERENCE), help="the reference runs' insert_*.csv ('' for none)")
    p.add_argument("--out", default=str(ROOT / "experiments" / "results" / "inflow_crosscheck.md"))
    p.add_argument("--replay", action="store_true", help="also run jaxchute replaying each LIGGGHTS run's inflow")
    p.add_argument(
        "--pipe-segments",
        type=int,
        metavar="N",
        help="facets around LIGGGHTS's half-pipe (default: jaxchute.liggghts.pipe_segments, 192 for the paper case)",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--runs-only", action="store_true")
    g.add_argument("--report-only", action="store_true")
    args = p.parse_args(argv)
    if args.replay and args.pipe_segments is not None:  # the replays' cache names hold no facet count
        p.error("--replay with --pipe-segments: run the replays with the default facets")
    overrides = DENSE if args.overrides is None else args.overrides
    cfg = load_config(args.config, overrides)
    runs = Path(args.runs)
    runs.mkdir(parents=True, exist_ok=True)
    (runs / "case.toml").write_text(config_to_toml(cfg), encoding="utf-8")
    if not args.report_only:
        for seed in args.seeds:
            xc.run_liggghts(cfg, args.angle, seed, runs, segments=args.pipe_segments)
        for seed in args.seeds:  # seed by seed: an interrupted study has both modes of its first seeds
            for mode in MODES:
                run_mode(args.config, overrides, mode, args.angle, seed, runs)
            if args.replay:  # the same seed's LIGGGHTS inflow, replayed: the flow alone
                lig = runs / xc.run_name(xc.liggghts_code(args.pipe_segments), args.angle, seed)
                xc.run_jaxchute(args.config, overrides, args.angle, seed, runs, lig / "insert.csv")
    if not args.runs_only:
        ref = Path(args.reference) if args.reference else None
        report(
            cfg,
            overrides,
            args.angle,
            args.seeds,
            runs,
            ref,
            Path(args.out),
            argv if argv is not None else sys.argv[1:],
            args.pipe_segments,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
