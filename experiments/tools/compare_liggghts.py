#!/usr/bin/env python3
"""Compare jaxchute's chute runs with LIGGGHTS's reference runs at one angle.

    python -m experiments.tools.compare_liggghts RUN30.h5 [RUN30b.h5 ...] --angle 30 [--out report.md]

jaxchute side: every ``/runs/NNNN`` group of every given HDF5 file (docs/interface.md layout)
whose ``angle_deg`` attribute equals ``--angle``; several files and several groups per file
(seeds) are averaged together.

LIGGGHTS side (``--reference``, default tests/data, the copy of LIGGGHTS's reference runs in
this repository; tests/data/README.md says how they were made): the seed sets found as
``liggghts/exit_<angle>_<set>.csv`` (A and B), with ``insert_<angle>_<set>.csv`` for the release
time of each particle id and ``counts_<angle>_<set>.csv`` for the number inserted (last row).
Large particles are those of diameter 0.003 m. The exit CSVs hold no velocities, so LIGGGHTS's
mean exit speed per species is read from the summary table of the reference README.md (parsed
from its markdown table, not hard-coded); no standard error is available for it.

Quantities (per run, then averaged over the runs of each side):
  exited, lost over the rim (inserted - exited at the end), mean exit time per species, mean
  residence time (exit - release) per species, mean exit speed per species (|v| at the exit,
  or v_z with ``--speed vz``: the deck's exit dump records only v_z),
  S (Eq. 5) and S_w (volume-weighted), both with ``--bin-width`` (0.05 s) bins from the first
  exit and phi_bar = ``--phi-bar`` (0.7), recomputed from the exit records on both sides with
  ``jaxchute.observables``.

For each quantity the table gives the jaxchute mean over its runs, the LIGGGHTS mean over its
seed sets, the LIGGGHTS spread (max - min, i.e. |A - B| for two sets), the combined standard
error of the two means where the quantity is a mean over particles (std/sqrt(n) per run;
for the counts exited and lost, sqrt(lost), since particles are lost over the rim one by one,
as Poisson events, and exited = inserted - lost;
combined as sqrt(sum se^2)/k over the k runs of a side, then sqrt(se_jax^2 + se_ligghts^2)),
the allowed difference max(LIGGGHTS spread, 3 * combined SE), the difference jaxchute -
LIGGGHTS and a verdict: ``ok`` when |difference| <= allowed, else ``DEFECT``.

The markdown report goes to stdout and, with ``--out``, to a file. Exit status: 0 when every
verdict is ok, 1 when any is DEFECT, 2 on bad input.
"""

from __future__ import annotations

import argparse
import csv
import glob
import math
import os
import re
import sys

import numpy as np

from experiments.common import ROOT
from jaxchute import observables

REFERENCE = str(ROOT / "tests" / "data")
"""LIGGGHTS's reference runs (tests/data/README.md and tests/data/liggghts/): the same layout as
the project's shared reference set, whose folder --reference names instead."""
LARGE_DIAMETER = 0.003  # m, LIGGGHTS's large species
DEFAULT_DIAMETERS = (0.002, 0.003)  # m, jaxchute species 0 (small), 1 (large) without a config

# ---------------------------------------------------------------------------------------------
# Segregation observables (jaxchute.observables)
# ---------------------------------------------------------------------------------------------


def segregation(t, diameter, is_large, bin_width, phi_bar):
    """(S, S_w) of one run's exits: exit times t (s), diameters (m), is_large (bool)."""
    t = np.asarray(t, dtype=np.float64)
    if t.size == 0:
        return math.nan, math.nan
    vol = (np.pi / 6.0) * np.asarray(diameter, dtype=np.float64) ** 3
    bins = observables.exit_bins(t, vol, np.asarray(is_large, dtype=bool), bin_width)
    return (
        float(observables.segregation_intensity(bins, phi_bar)),
        float(observables.segregation_intensity_weighted(bins, phi_bar)),
    )


def noise_floor(t, diameter, is_large, bin_width, phi_bar, n_perm=200, seed=0):
    """Mean S over random permutations of the species labels among the same exit times."""
    t = np.asarray(t, dtype=np.float64)
    if t.size == 0:
        return math.nan
    vol = (np.pi / 6.0) * np.asarray(diameter, dtype=np.float64) ** 3
    lg = np.asarray(is_large, dtype=bool)
    return float(observables.noise_floor(t, vol, lg, bin_width, phi_bar, n_permutations=n_perm, seed=seed)[0])


# ---------------------------------------------------------------------------------------------
# Per-run quantities
# ---------------------------------------------------------------------------------------------

# (key, label, unit, has a standard error: a mean over particles, or a Poisson count)
QUANTITIES = [
    ("exited", "particles exited", "", True),
    ("lost", "lost over the rim (inserted - exited)", "", True),
    ("t_exit_small", "mean exit time, small", "s", True),
    ("t_exit_large", "mean exit time, large", "s", True),
    ("t_res_small", "mean residence time, small", "s", True),
    ("t_res_large", "mean residence time, large", "s", True),
    ("speed_small", "mean exit speed, small", "m/s", True),
    ("speed_large", "mean exit speed, large", "m/s", True),
    ("S", "S (Eq. 5)", "", False),
    ("S_w", "S_w (volume-weighted)", "", False),
]


def _mean_se(x):
    """(mean, std/sqrt(n)) of a 1-d sample; NaN for an empty one, SE NaN for n < 2."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    se = float(np.std(x, ddof=1) / math.sqrt(x.size)) if x.size > 1 else math.nan
    return float(np.mean(x)), se


def run_quantities(t_exit, is_large, diameter, t_release, speed, n_inserted, bin_width, phi_bar):
    """Dict key -> (value, standard error or None) for one run's exit records.

    speed may be None (no per-particle speeds): the speed entries are then left out.
    """
    t_exit = np.asarray(t_exit, dtype=np.float64)
    lg = np.asarray(is_large, dtype=bool)
    res = t_exit - np.asarray(t_release, dtype=np.float64)
    # A count of rare independent events (a particle thrown over the rim) is Poisson:
    # its standard error is sqrt(count).
    n_lost = float(n_inserted - t_exit.size)
    q = {"exited": (float(t_exit.size), np.sqrt(max(n_lost, 1.0))), "lost": (n_lost, np.sqrt(max(n_lost, 1.0)))}
    for name, m in (("small", ~lg), ("large", lg)):
        q[f"t_exit_{name}"] = _mean_se(t_exit[m])
        q[f"t_res_{name}"] = _mean_se(res[m])
        if speed is not None:
            q[f"speed_{name}"] = _mean_se(np.asarray(speed)[m])
    s, sw = segregation(t_exit, diameter, lg, bin_width, phi_bar)
    q["S"] = (s, None)
    q["S_w"] = (sw, None)
    return q


# ---------------------------------------------------------------------------------------------
# jaxchute input
# ---------------------------------------------------------------------------------------------


def _species_diameters(config_toml):
    """Species diameters (m) from a run's resolved config; the defaults if unreadable."""
    if not config_toml:
        return list(DEFAULT_DIAMETERS)
    try:
        import tomllib  # noqa: PLC0415
    except ImportError:  # Python < 3.11
        return list(DEFAULT_DIAMETERS)
    try:
        cfg = tomllib.loads(config_toml if isinstance(config_toml, str) else config_toml.decode())
        d = [float(s["diameter"]) for s in cfg["species"]]
        return d if d else list(DEFAULT_DIAMETERS)
    except Exception:
        return list(DEFAULT_DIAMETERS)


def load_jaxchute(paths, angle, bin_width, phi_bar, tol=1e-6, speed="norm"):
    """Quantities of every /runs group of the given HDF5 files at ``angle`` (deg).

    Returns a list of dicts {"name", "q" (run_quantities), "attrs" (stored S, S_w, noise floor,
    n_lost), "noise_floor"} and the sorted list of all angles seen (for error messages).
    Large = the last species of the run's config (index 1 in the seed study). ``speed``:
    "norm" uses |v| at the exit, "vz" the downstream component.
    """
    import h5py  # noqa: PLC0415

    runs, seen = [], set()
    for path in paths:
        with h5py.File(path, "r") as f:
            if "runs" not in f:
                continue
            for key in sorted(f["runs"].keys()):
                g = f["runs"][key]
                a = float(g.attrs["angle_deg"])
                seen.add(a)
                if abs(a - angle) > tol:
                    continue
                diam = np.asarray(_species_diameters(g.attrs.get("config_toml", "")))
                sp = np.asarray(g["exit_species"][()], dtype=np.int64)
                t = np.asarray(g["exit_time"][()], dtype=np.float64)
                v = np.asarray(g["exit_velocity"][()], dtype=np.float64).reshape(-1, 3)
                rel = np.asarray(g["exit_release_time"][()], dtype=np.float64)
                is_large = sp == len(diam) - 1
                d = diam[sp]
                n_ins = int(g.attrs["n_inserted"])
                n_exit_attr = int(g.attrs.get("n_exited", t.size))
                spd = np.linalg.norm(v, axis=1) if speed == "norm" else v[:, 2]
                q = run_quantities(t, is_large, d, rel, spd, n_ins, bin_width, phi_bar)
                runs.append(
                    {
                        "name": f"{os.path.basename(path)}:/runs/{key} (seed {g.attrs.get('seed', '?')})",
                        "q": q,
                        "attrs": {
                            k: float(g.attrs[k])
                            for k in (
                                "segregation_intensity",
                                "segregation_intensity_weighted",
                                "segregation_noise_floor",
                                "n_lost",
                            )
                            if k in g.attrs
                        },
                        "n_exited_attr": n_exit_attr,
                        "noise_floor": noise_floor(t, d, is_large, bin_width, phi_bar),
                    }
                )
    return runs, sorted(seen)


# ---------------------------------------------------------------------------------------------
# LIGGGHTS input
# ---------------------------------------------------------------------------------------------


def _angle_tag(angle):
    return f"{int(angle)}" if float(angle).is_integer() else f"{angle:g}"


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def parse_readme_summary(readme_path):
    """The reference README's summary table as {(angle, set): {column header: cell text}}.

    The table is the markdown table whose header row starts with ``| angle | set |``.
    """
    with open(readme_path) as f:
        lines = [ln.strip() for ln in f]
    out = {}
    for i, ln in enumerate(lines):
        cells = [c.strip() for c in ln.strip("|").split("|")]
        if ln.startswith("|") and len(cells) > 2 and cells[0] == "angle" and cells[1] == "set":
            header = cells
            for row in lines[i + 2 :]:  # skip the |---| separator
                if not row.startswith("|"):
                    break
                vals = [c.strip() for c in row.strip("|").split("|")]
                if len(vals) != len(header):
                    continue
                out[(float(vals[0]), vals[1])] = dict(zip(header, vals))
            break
    return out


def readme_pair(row, word):
    """From a README summary row, the cell whose header contains ``word`` and an
    ``a / b`` pair ordered as the header's ``small / large`` (or ``large / small``);
    returns {"small": float, "large": float}, or None when absent."""
    for head, cell in row.items():
        if word in head:
            m = re.search(r"(small|large)\s*/\s*(small|large)", head)
            vals = [float(x) for x in re.findall(r"[-+0-9.eE]+", cell)]
            if m and len(vals) == 2:
                return {m.group(1): vals[0], m.group(2): vals[1]}
    return None


def readme_number(row, header):
    """A plain numeric cell of a README summary row (exact header), or None."""
    try:
        return float(row[header])
    except (KeyError, ValueError):
        return None


def load_liggghts(reference, angle, bin_width, phi_bar):
    """Quantities of each LIGGGHTS seed set at ``angle``; list of dicts as load_jaxchute's,
    plus "readme" (that set's summary row). Raises FileNotFoundError if no set exists."""
    tag = _angle_tag(angle)
    ldir = os.path.join(reference, "liggghts")
    summary = parse_readme_summary(os.path.join(reference, "README.md"))
    sets = sorted(
        re.match(rf"exit_{tag}_(\w+)\.csv$", os.path.basename(p)).group(1)
        for p in glob.glob(os.path.join(ldir, f"exit_{tag}_*.csv"))
    )
    if not sets:
        raise FileNotFoundError(f"no LIGGGHTS runs {ldir}/exit_{tag}_*.csv")
    runs = []
    for s in sets:
        ex = _read_csv(os.path.join(ldir, f"exit_{tag}_{s}.csv"))
        ins = _read_csv(os.path.join(ldir, f"insert_{tag}_{s}.csv"))
        counts = _read_csv(os.path.join(ldir, f"counts_{tag}_{s}.csv"))
        release = {int(r["id"]): float(r["t_release_s"]) for r in ins}
        t = np.array([float(r["t_exit_s"]) for r in ex])
        ids = [int(r["id"]) for r in ex]
        d = np.array([float(r["diameter_m"]) for r in ex])
        rel = np.array([release[i] for i in ids])
        is_large = np.isclose(d, LARGE_DIAMETER, rtol=1e-3, atol=0.0)
        n_ins = int(float(counts[-1]["n_inserted"]))
        q = run_quantities(t, is_large, d, rel, None, n_ins, bin_width, phi_bar)
        row = summary.get((float(angle), s), {})
        speed = readme_pair(row, "exit speed")
        if speed is not None:
            q["speed_small"] = (speed["small"], None)
            q["speed_large"] = (speed["large"], None)
        runs.append(
            {
                "name": f"LIGGGHTS {tag} {s}",
                "set": s,
                "q": q,
                "readme": row,
                "noise_floor": noise_floor(t, d, is_large, bin_width, phi_bar),
            }
        )
    return runs


# ---------------------------------------------------------------------------------------------
# Comparison
# ---------------------------------------------------------------------------------------------


def _side(runs, key):
    """(mean over runs, SE of that mean or None, spread max-min) of quantity ``key``."""
    vals = [r["q"][key][0] for r in runs if key in r["q"]]
    ses = [r["q"][key][1] for r in runs if key in r["q"]]
    if not vals:
        return math.nan, None, math.nan
    v = np.asarray(vals, dtype=np.float64)
    mean = float(np.mean(v))
    spread = float(np.max(v) - np.min(v))
    if all(s is not None and math.isfinite(s) for s in ses):
        se = math.sqrt(sum(s * s for s in ses)) / len(ses)
    else:
        se = None
    return mean, se, spread


def compare(jax_runs, lig_runs):
    """One row dict per quantity: jax, jax_spread, lig, lig_spread, se, allowed, diff, verdict,
    se_note."""
    rows = []
    for key, label, unit, is_mean in QUANTITIES:
        j, se_j, sp_j = _side(jax_runs, key)
        lg, se_l, sp_l = _side(lig_runs, key)
        se, note = None, ""
        if is_mean:
            parts = [s for s in (se_j, se_l) if s is not None]
            se = math.sqrt(sum(s * s for s in parts)) if parts else None
            if se_l is None:
                note = "jaxchute side only (no LIGGGHTS per-particle values)"
        allowed = max(sp_l if math.isfinite(sp_l) else 0.0, 3.0 * se if se is not None else 0.0)
        diff = j - lg
        if not (math.isfinite(j) and math.isfinite(lg)):
            verdict = "DEFECT" if not math.isfinite(j) else "n/a"
        else:
            verdict = "ok" if abs(diff) <= allowed * (1 + 1e-9) + 1e-12 else "DEFECT"
        rows.append(
            dict(
                key=key,
                label=label,
                unit=unit,
                jax=j,
                jax_spread=sp_j,
                lig=lg,
                lig_spread=sp_l,
                se=se,
                allowed=allowed,
                diff=diff,
                verdict=verdict,
                se_note=note,
            )
        )
    return rows


def _fmt(x, key=None):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if key in ("exited", "lost"):
        return f"{x:.1f}" if abs(x - round(x)) > 1e-9 else f"{x:.0f}"
    if abs(x) < 1e-12:
        return "0"
    return f"{x:.4g}" if abs(x) < 1e-3 or abs(x) >= 1e4 else f"{x:.4f}"


def report(paths, angle, jax_runs, lig_runs, rows, bin_width, phi_bar, reference, speed="norm"):
    """The markdown report (str)."""
    L = []
    L.append(f"# jaxchute vs LIGGGHTS, chute angle {angle:g} deg")
    L.append("")
    L.append(f"- jaxchute: {len(jax_runs)} run(s) from " + ", ".join(paths))
    L.append(
        f"- LIGGGHTS: seed sets {', '.join(r['set'] for r in lig_runs)} from "
        f"{reference}/liggghts (exit/insert/counts CSVs)"
    )
    L.append(
        f"- S and S_w: {bin_width:g} s bins from the first exit, phi_bar {phi_bar:g}, "
        f"computed from the exit records on both sides with jaxchute.observables"
    )
    L.append(
        "- LIGGGHTS's mean exit speeds are not in its exit CSVs: they are parsed from the "
        f"summary table of {reference}/README.md; they have no standard error, so the "
        "allowed difference for them uses the jaxchute standard error and the A/B spread. "
        "jaxchute's exit speed here is "
        + (
            "|v| at the exit (the deck's exit dump records only v_z: --speed vz compares like with like)"
            if speed == "norm"
            else "the downstream component v_z, as the deck's exit dump records it"
        )
    )
    L.append(
        "- allowed = max(LIGGGHTS seed spread, 3 x combined standard error); combined SE = "
        "sqrt(SE_jax^2 + SE_LIGGGHTS^2), SE of a side = sqrt(sum of per-run SE^2) / runs; per-run "
        "SE = std/sqrt(n) for means, sqrt(lost) for the counts (particles are lost one by one, "
        "Poisson); S and S_w have no SE (allowed = seed spread)"
    )
    L.append("")
    L.append(
        "| quantity | unit | jaxchute | jaxchute spread | LIGGGHTS | LIGGGHTS spread "
        "| combined SE | allowed | difference | verdict |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        se = _fmt(r["se"]) + (" *" if r["se_note"] else "")
        L.append(
            f"| {r['label']} | {r['unit']} | {_fmt(r['jax'], r['key'])} "
            f"| {_fmt(r['jax_spread'], r['key'])} | {_fmt(r['lig'], r['key'])} "
            f"| {_fmt(r['lig_spread'], r['key'])} | {se} | {_fmt(r['allowed'], r['key'])} "
            f"| {_fmt(r['diff'], r['key'])} | {r['verdict']} |"
        )
    if any(r["se_note"] for r in rows):
        L.append("")
        L.append("\\* SE of the jaxchute side only (no LIGGGHTS per-particle values).")
    n_def = sum(r["verdict"] == "DEFECT" for r in rows)
    L.append("")
    L.append(f"**{n_def} DEFECT(s)** of {len(rows)} quantities." if n_def else f"All {len(rows)} quantities ok.")

    # per-run values
    L.append("")
    L.append("## Per run")
    L.append("")
    L.append("| run | " + " | ".join(k for k, *_ in QUANTITIES) + " | S noise floor |")
    L.append("|---|" + "---|" * (len(QUANTITIES) + 1))
    for r in list(jax_runs) + list(lig_runs):
        cells = [_fmt(r["q"].get(k, (math.nan,))[0], k) for k, *_ in QUANTITIES]
        L.append(f"| {r['name']} | " + " | ".join(cells) + f" | {_fmt(r['noise_floor'])} |")

    # consistency checks
    L.append("")
    L.append("## Checks")
    L.append("")
    for r in lig_runs:
        row = r["readme"]
        if not row:
            L.append(f"- {r['name']}: no row in the README summary table")
            continue
        msgs = []
        for key, head in (("S", "S"), ("S_w", "S_w"), ("exited", "exited"), ("lost", "lost over the rim")):
            ref = readme_number(row, head)
            mine = r["q"][key][0]
            if ref is not None:
                tol = 0.5 if key in ("exited", "lost") else 1.5e-3
                flag = "" if abs(mine - ref) <= tol else "  <-- MISMATCH"
                msgs.append(f"{key} {_fmt(mine, key)} (README {_fmt(ref, key)}){flag}")
        tex = readme_pair(row, "exit time")
        if tex:
            for sp in ("small", "large"):
                mine = r["q"][f"t_exit_{sp}"][0]
                flag = "" if abs(mine - tex[sp]) <= 1.5e-4 else "  <-- MISMATCH"
                msgs.append(f"t_exit_{sp} {mine:.4f} (README {tex[sp]:.4f}){flag}")
        L.append(f"- {r['name']} recomputed vs README summary: " + "; ".join(msgs))
    for r in jax_runs:
        a = r["attrs"]
        msgs = []
        for key, attr in (("S", "segregation_intensity"), ("S_w", "segregation_intensity_weighted")):
            if attr in a:
                mine = r["q"][key][0]
                flag = (
                    "" if abs(mine - a[attr]) <= 1e-6 * max(1.0, abs(a[attr])) else "  <-- differs from the stored attr"
                )
                msgs.append(f"{key} recomputed {_fmt(mine)} vs stored {_fmt(a[attr])}{flag}")
        if "segregation_noise_floor" in a:
            msgs.append(f"stored noise floor {_fmt(a['segregation_noise_floor'])}")
        if "n_lost" in a and r["q"]["lost"][0] != a["n_lost"]:
            msgs.append(
                f"n_lost attr {a['n_lost']:.0f} != inserted - exited "
                f"{r['q']['lost'][0]:.0f} (particles still in the chute at the end?)"
            )
        if r["n_exited_attr"] != int(r["q"]["exited"][0]):
            msgs.append(f"n_exited attr {r['n_exited_attr']} != len(exit_time) {int(r['q']['exited'][0])}")
        L.append(f"- {r['name']}: " + ("; ".join(msgs) if msgs else "no stored S attrs"))
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", help="jaxchute HDF5 result files")
    ap.add_argument("--angle", type=float, required=True, help="chute angle, deg")
    ap.add_argument("--out", default=None, help="also write the markdown report here")
    ap.add_argument(
        "--reference", default=REFERENCE, help=f"reference folder with README.md and liggghts/ (default {REFERENCE})"
    )
    ap.add_argument("--bin-width", type=float, default=0.05, help="exit-time bin, s (0.05)")
    ap.add_argument(
        "--speed",
        choices=("norm", "vz"),
        default="vz",
        help="jaxchute exit speed: the downstream v_z (default: LIGGGHTS's exit record, "
        "the deck's exit dump, holds v_z only) or |v| (norm)",
    )
    ap.add_argument("--phi-bar", type=float, default=0.7, help="inserted large volume fraction (0.7)")
    args = ap.parse_args(argv)

    for p in args.files:
        if not os.path.isfile(p):
            print(f"compare_liggghts: no such file {p}", file=sys.stderr)
            return 2
    jax_runs, seen = load_jaxchute(args.files, args.angle, args.bin_width, args.phi_bar, speed=args.speed)
    if not jax_runs:
        print(
            f"compare_liggghts: no /runs group with angle_deg = {args.angle:g} in "
            f"{', '.join(args.files)} (angles present: {seen or 'none'})",
            file=sys.stderr,
        )
        return 2
    try:
        lig_runs = load_liggghts(args.reference, args.angle, args.bin_width, args.phi_bar)
    except FileNotFoundError as exc:
        print(f"compare_liggghts: {exc}", file=sys.stderr)
        return 2
    rows = compare(jax_runs, lig_runs)
    text = report(
        args.files, args.angle, jax_runs, lig_runs, rows, args.bin_width, args.phi_bar, args.reference, speed=args.speed
    )
    sys.stdout.write(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    return 1 if any(r["verdict"] == "DEFECT" for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
