#!/usr/bin/env python3
"""jaxchute against LIGGGHTS on the same exported cases (issue 5, item 3).

    python -m experiments.tools.liggghts_crosscheck [CONFIG] [--angles 15,30,45,60] [--seeds 0,1]
        [--set insertion.n_particles=400] [--runs runs/crosscheck]
        [--out experiments/results/liggghts_crosscheck.md]
        [--figures experiments/results/liggghts_crosscheck] [--runs-only | --report-only]

For every angle and seed it runs, one process at a time:
  * LIGGGHTS (Debian's `liggghts`, serial) on the deck `jaxchute.liggghts.write_deck` exports;
  * jaxchute (`python -m jaxchute run`) replaying the inflow LIGGGHTS recorded ("replay");
  * jaxchute with its own seeded insertion ("own").
Every run's outputs are cached under RUNS/<tag>/ (tag: the case's overrides and a hash of the
resolved config), with a `<run>.json` beside each holding its wall and CPU seconds; a rerun only
redoes what is missing.

It then compares, per angle and species:
  * exit times: two-sample KS statistic D with its asymptotic p-value and 5% critical value,
    for LIGGGHTS vs replay (same seed), LIGGGHTS vs own (pooled over seeds), and the seed-to-seed
    D within each code (LIGGGHTS s_i vs s_j, own s_i vs s_j) as the yardstick;
  * the mean-velocity series (vx, vy, vz of each species in the chute, every record_every steps):
    RMS difference over the common time range (where both runs have at least MIN_FRACTION of the
    particles in the chute) against the seed-to-seed RMS difference of each code;
  * exit-time bins (analysis.bin_width from each run's first exit): phi per bin, S, S_w and the
    permutation noise floor, with phi_bar = the run's inserted large volume fraction;
  * mean exit speed |v| and v_z per species, mean exit and residence time, exited / lost counts.
A code difference is flagged when it exceeds the seed-to-seed spread of both codes
(max over the two codes of the max - min over seeds; KS and RMS: the largest within-code value).
The markdown report and overlay figures (PNG) are written to --out and --figures.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from experiments.common import (
    PRIMITIVE_WALL,
    RESULTS,
    ROOT,
    case_tag,
    git_state,
    load_jaxchute,
    load_liggghts,
    log,
    run_jaxchute,
    run_liggghts,
    run_name,
)
from jaxchute.config import config_to_toml, load_config, replace

DEFAULT_OVERRIDES = ["insertion.n_particles=484", "insertion.velocity=[0.0, 0.0, 0.2]"]
# the single-bead check: one bead dropped near the bottom of a 0.5 m chute (deterministic: no chaos)
# (the face is as low and narrow as the deck allows; the mass rate is the least for which the
# face's solid fraction passes the config check and insert/stream still inserts the bead at once)
BEAD_OVERRIDES = [
    "insertion.n_particles=1",
    "insertion.mass_rate=2e-4",
    "insertion.face_x=[-0.0006, 0.0006]",
    "insertion.face_y=[-0.02349, -0.0222]",
    "insertion.velocity=[0.0, 0.0, 0.2]",
    "chute.length=0.5",
    "wall.restitution=0.2",
]  # the bead settles after its drop instead of bouncing for 0.3 s
BEAD_ANGLES = (15.0, 60.0)  # rolling (mu > 2/7 tan) and sliding (mu < 2/7 tan)
MIN_FRACTION = 0.05  # the series are compared where both runs hold >= this fraction of N
N_PERMUTATIONS = 200  # for the S noise floor
KS_ALPHA = 0.05
KS_C_ALPHA = math.sqrt(-0.5 * math.log(KS_ALPHA / 2))  # 1.358: D_crit = c sqrt((n+m)/(n m))
CODES = ("liggghts", "replay", "own")
LABEL = {"liggghts": "LIGGGHTS", "replay": "jaxchute, replayed inflow", "own": "jaxchute, own insertion"}
COLOR = {"liggghts": "k", "replay": "tab:red", "own": "tab:blue"}


# --------------------------------------------------------------------------------------------
# Running (cached).
# --------------------------------------------------------------------------------------------


def run_all(cfg, config_path, overrides, angles, seeds, runs: Path) -> None:
    """Every missing run, sequentially: seed by seed, angle by angle, LIGGGHTS first (the replay
    needs its inflow)."""
    for seed in seeds:
        for angle in angles:
            lig = run_liggghts(cfg, angle, seed, runs)
            run_jaxchute(config_path, overrides, angle, seed, runs, lig / "insert.csv")
            run_jaxchute(config_path, overrides, angle, seed, runs, None)


def bead_case():
    cfg = load_config(None, BEAD_OVERRIDES)
    return cfg, "bead_" + case_tag(cfg, [])


def run_beads(runs_root: Path) -> Path:
    """The single-bead check: LIGGGHTS and the replay of its inflow, at BEAD_ANGLES."""
    cfg, tag = bead_case()
    runs = runs_root / tag
    runs.mkdir(parents=True, exist_ok=True)
    (runs / "case.toml").write_text(config_to_toml(cfg), encoding="utf-8")
    for angle in BEAD_ANGLES:
        lig = run_liggghts(cfg, angle, 0, runs)
        run_jaxchute(None, BEAD_OVERRIDES, angle, 0, runs, lig / "insert.csv")
        run_liggghts(cfg, angle, 0, runs, primitive=True)
    return runs


# --------------------------------------------------------------------------------------------
# Loading: one dict per run, the same keys for both codes.
# --------------------------------------------------------------------------------------------


def own_inflow(cfg, angle, seed) -> dict:
    """jaxchute's own inflow of (angle, seed), regenerated (host-side numpy, seeded)."""
    from jaxchute.insertion import make_inflow

    c = replace(cfg, chute={"angle_deg": float(angle)}, insertion={"seed": int(seed)})
    inflow = make_inflow(c, seed=seed)
    return {"release_time": inflow.release_time, "release_species": inflow.species, "release_position": inflow.position}


def load_all(cfg, angles, seeds, runs: Path) -> dict:
    """{(code, angle, seed): run dict} of every cached run (missing ones are left out)."""
    data = {}
    for angle in angles:
        for seed in seeds:
            lig = runs / run_name("liggghts", angle, seed)
            if (runs / f"{lig.name}.json").is_file():
                data["liggghts", angle, seed] = load_liggghts(lig, cfg)
            for code in ("replay", "own"):
                h5 = runs / f"{run_name(code, angle, seed)}.h5"
                if (runs / f"{h5.stem}.json").is_file() and h5.is_file():
                    if code == "replay" and ("liggghts", angle, seed) in data:
                        lg = data["liggghts", angle, seed]
                        extra = {k: lg[k] for k in ("release_time", "release_species", "release_position")}
                    elif code == "own":
                        extra = own_inflow(cfg, angle, seed)
                    else:
                        extra = None
                    data[code, angle, seed] = load_jaxchute(h5, cfg, extra)
            for code in CODES:
                meta = runs / f"{run_name(code, angle, seed)}.json"
                if (code, angle, seed) in data:
                    data[code, angle, seed].update(json.loads(meta.read_text()))
    return data


# --------------------------------------------------------------------------------------------
# Statistics.
# --------------------------------------------------------------------------------------------


def ks(a, b) -> tuple[float, float, float]:
    """(D, p-value, 5% critical value) of the two-sample KS test of samples a, b."""
    from scipy.stats import ks_2samp

    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        return math.nan, math.nan, math.nan
    res = ks_2samp(a, b)
    crit = KS_C_ALPHA * math.sqrt((len(a) + len(b)) / (len(a) * len(b)))
    return float(res.statistic), float(res.pvalue), crit


def series_rms(a: dict, b: dict, k: int, axis: int, n_total: int, shift: float = 0.0) -> tuple[float, int]:
    """RMS of run a's minus run b's mean velocity (species k, component axis) over a's samples
    where both hold >= MIN_FRACTION of n_total particles in the chute; (rms, samples). With
    `shift` (s), b is compared at t - shift (linear interpolation between its samples): b's
    series moved later by `shift`."""
    thr = MIN_FRACTION * n_total
    ka = a["series_n"] >= thr
    kb = (b["series_n"] >= thr) & np.isfinite(b["series_v"][:, k, axis])
    if not (np.any(ka) and np.count_nonzero(kb) >= 2):
        return math.nan, 0
    ta, va = a["series_time"][ka], a["series_v"][ka, k, axis]
    tb, vb_all = b["series_time"][kb], b["series_v"][kb, k, axis]
    at = ta - shift
    inside = (at >= tb[0] - 1e-9) & (at <= tb[-1] + 1e-9)
    vb = np.interp(at, tb, vb_all)
    ok = inside & np.isfinite(va)
    if not np.any(ok):
        return math.nan, 0
    return float(np.sqrt(np.mean((va[ok] - vb[ok]) ** 2))), int(ok.sum())


def segregation(run: dict, cfg, seed=0) -> dict:
    from jaxchute import observables as obs

    large = len(cfg.species) - 1
    t, d, sp = run["exit_time"], run["exit_diameter"], run["exit_species"]
    s = obs.summarize_exits(
        t, d, sp == large, run["phi_bar"], cfg.analysis.bin_width, n_permutations=N_PERMUTATIONS, seed=seed
    )
    # the sampling noise of S and S_w at this particle count: their sd over label permutations
    rng = np.random.default_rng(seed + 1)
    vol, lg, t0 = obs.sphere_volume(d), sp == large, float(np.min(t))
    perm = np.empty((N_PERMUTATIONS, 2))
    for i in range(N_PERMUTATIONS):
        p = rng.permutation(len(t))
        b = obs.exit_bins(t, vol[p], lg[p], cfg.analysis.bin_width, t0=t0)
        perm[i] = obs.segregation_intensity(b, run["phi_bar"]), obs.segregation_intensity_weighted(b, run["phi_bar"])
    sd = perm.std(axis=0, ddof=1)
    return {
        "S": s["segregation_intensity"],
        "S_w": s["segregation_intensity_weighted"],
        "S_floor": s["segregation_noise_floor"],
        "S_w_floor": s["segregation_noise_floor_weighted"],
        "S_sd": float(sd[0]),
        "S_w_sd": float(sd[1]),
        "bins": s["bins"],
    }


def per_run_scalars(run: dict, cfg) -> dict:
    """The scalar quantities of one run, with the standard error of those that are particle means."""
    out, se = {}, {}
    out["exited"], out["lost"] = run["n_exited"], run["n_lost"]
    se["exited"] = se["lost"] = math.sqrt(max(run["n_lost"], 1))
    for k, s in enumerate(cfg.species):
        m = run["exit_species"] == k
        for key, values in (
            (f"t_exit_{s.name}", run["exit_time"][m]),
            (f"t_res_{s.name}", run["exit_time"][m] - run["exit_release"][m]),
            (f"speed_{s.name}", np.linalg.norm(run["exit_velocity"][m], axis=1)),
            (f"vz_{s.name}", run["exit_velocity"][m, 2]),
        ):
            out[key] = float(np.mean(values)) if len(values) else math.nan
            se[key] = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else math.nan
    seg = segregation(run, cfg)
    for key in ("S", "S_w", "S_floor", "S_w_floor"):
        out[key], se[key] = seg[key], math.nan
    se["S"], se["S_w"] = seg["S_sd"], seg["S_w_sd"]
    out["phi_bar"], se["phi_bar"] = run["phi_bar"], math.nan
    for k, s in enumerate(cfg.species):
        rel = run["release_time"][run["release_species"] == k] if "release_time" in run else np.array([])
        out[f"t_release_{s.name}"] = float(np.mean(rel)) if len(rel) else math.nan
        se[f"t_release_{s.name}"] = math.nan
        y = run["release_position"][run["release_species"] == k, 1] if "release_time" in run else np.array([])
        out[f"y_release_{s.name}"] = float(np.mean(y)) if len(y) else math.nan
        se[f"y_release_{s.name}"] = math.nan
    return {"value": out, "se": se, "bins": seg["bins"]}


def lost_label(cfg) -> str:
    """What a lost particle is: over the half-pipe's rim, or (mesh walls: no rim rule) out of the
    chute's box, jaxchute's grid around the meshes and LIGGGHTS's thermo region."""
    return "lost out of the chute's box" if cfg.chute.walls == "mesh" else "lost over the rim"


def quantities(cfg):
    q = [("exited", "particles exited", ""), ("lost", lost_label(cfg), "")]
    for s in cfg.species:
        q += [
            (f"t_exit_{s.name}", f"mean exit time, {s.name}", "s"),
            (f"t_res_{s.name}", f"mean residence time (exit - release), {s.name}", "s"),
            (f"speed_{s.name}", f"mean exit speed abs(v), {s.name}", "m/s"),
            (f"vz_{s.name}", f"mean exit v_z, {s.name}", "m/s"),
        ]
    q += [
        ("S", "S (Eq. 5)", ""),
        ("S_w", "S_w (volume-weighted)", ""),
        ("S_floor", "S noise floor (shuffled labels)", ""),
        ("S_w_floor", "S_w noise floor", ""),
        ("phi_bar", "inserted large volume fraction", ""),
    ]
    q += [(f"t_release_{s.name}", f"mean release time, {s.name}", "s") for s in cfg.species]
    q += [(f"y_release_{s.name}", f"mean release height y, {s.name}", "m") for s in cfg.species]
    return q


def _spread(values):
    v = [x for x in values if np.isfinite(x)]
    return (max(v) - min(v)) if len(v) >= 2 else math.nan


def _pairs(data, angle, seeds):
    """The seeds each code has at `angle`, and the (code, seed) pairs each comparison takes:
    replay vs LIGGGHTS (same seed), own vs LIGGGHTS (all pairs), and each code's seed-to-seed."""
    have = {code: [s for s in seeds if (code, angle, s) in data] for code in CODES}
    pairs = {
        "replay_vs_liggghts": [(("replay", x), ("liggghts", x)) for x in have["replay"] if x in have["liggghts"]],
        "own_vs_liggghts": [(("own", x), ("liggghts", y)) for x in have["own"] for y in have["liggghts"]],
    }
    for code in ("liggghts", "own", "replay"):
        pairs[f"{code}_seeds"] = [((code, x), (code, y)) for x, y in itertools.combinations(have[code], 2)]
    return have, pairs


def compare_angle(data, cfg, angle, seeds) -> dict:
    """Everything of one angle: scalars per code and seed, KS tables, series RMS tables."""
    sc = {
        code: {s: per_run_scalars(data[code, angle, s], cfg) for s in seeds if (code, angle, s) in data}
        for code in CODES
    }
    rows = []
    for key, label, unit in quantities(cfg):
        val = {code: [sc[code][s]["value"][key] for s in sc[code]] for code in CODES}
        se = {code: [sc[code][s]["se"][key] for s in sc[code]] for code in CODES}
        mean = {code: float(np.mean(v)) if v else math.nan for code, v in val.items()}
        spread = {code: _spread(v) for code, v in val.items()}
        # replay: paired with the LIGGGHTS run of the same seed
        paired = [
            sc["replay"][s]["value"][key] - sc["liggghts"][s]["value"][key] for s in sc["replay"] if s in sc["liggghts"]
        ]
        d_replay = float(np.mean(paired)) if paired else math.nan
        d_own = mean["own"] - mean["liggghts"]
        allowed = (
            np.nanmax([spread["liggghts"], spread["own"], 0.0])
            if any(np.isfinite([spread["liggghts"], spread["own"]]))
            else math.nan
        )

        def side_se(code):
            v = [x for x in se[code] if np.isfinite(x)]
            return math.sqrt(sum(x * x for x in v)) / len(v) if v else math.nan

        se_r = math.hypot(side_se("replay"), side_se("liggghts"))
        se_o = math.hypot(side_se("own"), side_se("liggghts"))
        rows.append(
            {
                "key": key,
                "label": label,
                "unit": unit,
                "mean": mean,
                "spread": spread,
                "d_replay": d_replay,
                "d_own": d_own,
                "allowed": allowed,
                "se_replay": se_r,
                "se_own": se_o,
                "values": val,
            }
        )
    have, pairs = _pairs(data, angle, seeds)
    # KS on exit times and residence times, per species
    ks_rows = []
    for what in ("exit", "residence"):
        for k, s in enumerate(cfg.species):

            def sample(code, seed):
                run = data[code, angle, seed]
                m = run["exit_species"] == k
                t = run["exit_time"][m]
                return t - run["exit_release"][m] if what == "residence" else t

            row = {"what": what, "species": s.name}
            for name, plist in pairs.items():
                res = [ks(sample(*a), sample(*b)) for a, b in plist]
                row[name] = (
                    float(np.mean([r[0] for r in res])) if res else math.nan,
                    float(np.min([r[1] for r in res])) if res else math.nan,
                    float(np.mean([r[2] for r in res])) if res else math.nan,
                    len(res),
                )
            pool = {
                code: np.concatenate([sample(code, x) for x in have[code]]) if have[code] else np.array([])
                for code in CODES
            }
            row["pooled_own_vs_liggghts"] = ks(pool["own"], pool["liggghts"])
            row["pooled_replay_vs_liggghts"] = ks(pool["replay"], pool["liggghts"])
            ks_rows.append(row)
    # series RMS per species and component
    n_total = cfg.insertion.n_particles
    rms_rows = []
    for k, s in enumerate(cfg.species):
        for axis, comp in enumerate("xyz"):
            row = {"species": s.name, "component": f"v{comp}"}
            for name, plist in pairs.items():
                res = [
                    series_rms(data[(*a[:1], angle, a[1])], data[(*b[:1], angle, b[1])], k, axis, n_total)
                    for a, b in plist
                ]
                row[name] = float(np.mean([r[0] for r in res])) if res else math.nan
            # own against LIGGGHTS with own's series moved by the difference of the species' mean
            # release times (LIGGGHTS minus own): what is left once the inflow's timing is taken out
            res = []
            for (_, x), (_, y) in pairs["own_vs_liggghts"]:
                lig, own = data["liggghts", angle, y], data["own", angle, x]
                shift = np.mean(lig["release_time"][lig["release_species"] == k]) - np.mean(
                    own["release_time"][own["release_species"] == k]
                )
                res.append(series_rms(lig, own, k, axis, n_total, shift=shift)[0])
            row["own_vs_liggghts_shifted"] = float(np.mean(res)) if res else math.nan
            rms_rows.append(row)
    return {"scalars": sc, "rows": rows, "ks": ks_rows, "rms": rms_rows}


# --------------------------------------------------------------------------------------------
# Figures (matplotlib's object API on the Agg canvas).
# --------------------------------------------------------------------------------------------

LINESTYLES = ("-", "--", ":", "-.")


def _figure(nrows, ncols, size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, path: Path, written: list):
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    written.append(path)


def _runs_of(data, angle, seeds):
    for code in CODES:
        for i, seed in enumerate(seeds):
            if (code, angle, seed) in data:
                yield code, seed, LINESTYLES[i % len(LINESTYLES)], data[code, angle, seed]


def _legend(ax, seeds):
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=COLOR[c], label=LABEL[c]) for c in CODES]
    handles += [Line2D([], [], color="gray", ls=LINESTYLES[i % 4], label=f"seed {s}") for i, s in enumerate(seeds)]
    ax.legend(handles=handles, fontsize=7, loc="best")


def figures(data, cfg, angles, seeds, results, out: Path) -> list:
    written = []
    names = [s.name for s in cfg.species]
    # exit-time CDFs
    fig, axes = _figure(len(names), len(angles), (3.2 * len(angles), 2.8 * len(names)))
    for j, angle in enumerate(angles):
        for k, name in enumerate(names):
            ax = axes[k, j]
            for code, _seed, ls, run in _runs_of(data, angle, seeds):
                t = np.sort(run["exit_time"][run["exit_species"] == k])
                ax.step(t, np.arange(1, len(t) + 1) / max(len(t), 1), where="post", color=COLOR[code], ls=ls, lw=1)
            ax.set_title(f"{angle:g} deg, {name}", fontsize=9)
            ax.set_xlabel("exit time (s)")
            ax.set_ylabel("fraction exited")
    _legend(axes[0, 0], seeds)
    _save(fig, out / "exit_time_cdf.png", written)
    # mean-velocity series, one figure per angle
    for angle in angles:
        fig, axes = _figure(len(names), 3, (11, 2.9 * len(names)))
        for k, name in enumerate(names):
            for a, comp in enumerate("xyz"):
                ax = axes[k, a]
                for code, _seed, ls, run in _runs_of(data, angle, seeds):
                    ax.plot(run["series_time"], run["series_v"][:, k, a], color=COLOR[code], ls=ls, lw=1)
                ax.set_title(f"{angle:g} deg, {name}: mean v{comp}", fontsize=9)
                ax.set_xlabel("t (s)")
                ax.set_ylabel(f"v{comp} (m/s)")
        _legend(axes[0, 2], seeds)
        _save(fig, out / f"velocity_{angle:g}deg.png", written)
    # particles in the chute and lost (over the rim, or out of a mesh chute's box)
    fig, axes = _figure(2, len(angles), (3.2 * len(angles), 5.4))
    for j, angle in enumerate(angles):
        for code, _seed, ls, run in _runs_of(data, angle, seeds):
            axes[0, j].plot(run["series_time"], run["series_n"], color=COLOR[code], ls=ls, lw=1)
            axes[1, j].plot(run["series_time"], run["series_lost"], color=COLOR[code], ls=ls, lw=1)
        axes[0, j].set_title(f"{angle:g} deg: particles in the chute", fontsize=9)
        axes[1, j].set_title(f"{angle:g} deg: {lost_label(cfg)} (cumulative)", fontsize=9)
        for ax in axes[:, j]:
            ax.set_xlabel("t (s)")
    _legend(axes[0, 0], seeds)
    _save(fig, out / "in_chute_and_lost.png", written)
    # phi per exit-time bin
    fig, axes = _figure(1, len(angles), (3.2 * len(angles), 3.0))
    for j, angle in enumerate(angles):
        ax = axes[0, j]
        for code, seed, ls, _run in _runs_of(data, angle, seeds):
            bins = results[angle]["scalars"][code][seed]["bins"]
            ok = np.asarray(bins.count) > 0
            ax.plot(bins.centers[ok], np.asarray(bins.phi_large)[ok], color=COLOR[code], ls=ls, lw=1, marker=".")
        ax.axhline(0.7, color="gray", lw=0.8, ls=":")
        ax.set_title(f"{angle:g} deg: phi_large per {cfg.analysis.bin_width:g} s bin", fontsize=9)
        ax.set_xlabel("bin centre (s)")
        ax.set_ylim(0, 1)
    _legend(axes[0, 0], seeds)
    _save(fig, out / "phi_bins.png", written)
    # scalars against the angle
    keys = (
        [("S", "S"), ("S_w", "S_w")]
        + [(f"speed_{n}", f"exit speed {n} (m/s)") for n in names]
        + [(f"t_res_{n}", f"residence time {n} (s)") for n in names]
    )
    fig, axes = _figure(2, math.ceil(len(keys) / 2), (3.3 * math.ceil(len(keys) / 2), 5.6))
    for i, (key, label) in enumerate(keys):
        ax = axes.flat[i]
        for c, code in enumerate(CODES):
            for angle in angles:
                sc = results[angle]["scalars"][code]
                v = [sc[s]["value"][key] for s in sc]
                ax.plot([angle + 1.2 * (c - 1)] * len(v), v, "o", color=COLOR[code], ms=4, mfc="none")
            means = [
                np.mean([x["value"][key] for x in results[a]["scalars"][code].values()])
                if results[a]["scalars"][code]
                else np.nan
                for a in angles
            ]
            ax.plot(angles, means, "-", color=COLOR[code], lw=1, label=LABEL[code])  # points offset, lines not
            if key.startswith("S"):
                floor = [
                    np.mean([x["value"][key + "_floor"] for x in results[a]["scalars"][code].values()])
                    if results[a]["scalars"][code]
                    else np.nan
                    for a in angles
                ]
                ax.plot(angles, floor, ":", color=COLOR[code], lw=1)
        ax.set_xlabel("chute angle (deg)")
        ax.set_title(label + (" (dotted: noise floor)" if key.startswith("S") else ""), fontsize=9)
    axes.flat[0].legend(fontsize=7)
    for ax in list(axes.flat)[len(keys) :]:
        ax.set_visible(False)
    _save(fig, out / "scalars_vs_angle.png", written)
    # the inflows: LIGGGHTS's insert/stream against jaxchute's own insertion (first angle)
    angle = angles[0]
    fig, axes = _figure(1, 3, (11, 3.0))
    for code in ("liggghts", "own"):
        for i, seed in enumerate(seeds):
            run = data.get((code, angle, seed))
            if run is None:
                continue
            ls = LINESTYLES[i % 4]
            t = np.sort(run["release_time"])
            axes[0, 0].step(t, np.arange(1, len(t) + 1), where="post", color=COLOR[code], ls=ls, lw=1)
            pos = run["release_position"]
            for a, ax in ((0, axes[0, 1]), (1, axes[0, 2])):
                ax.hist(pos[:, a] * 1e3, bins=20, histtype="step", color=COLOR[code], ls=ls)
    axes[0, 0].set_title(f"released particles ({angle:g} deg runs)", fontsize=9)
    axes[0, 0].set_xlabel("release time (s)")
    axes[0, 1].set_title("release x", fontsize=9)
    axes[0, 1].set_xlabel("x (mm)")
    axes[0, 2].set_title("release y", fontsize=9)
    axes[0, 2].set_xlabel("y (mm)")
    from matplotlib.lines import Line2D

    axes[0, 0].legend(
        handles=[
            Line2D([], [], color=COLOR[c], label=LABEL[c] if c == "own" else "LIGGGHTS insert/stream (= replayed)")
            for c in ("liggghts", "own")
        ],
        fontsize=7,
    )
    _save(fig, out / "inflow.png", written)
    return written


# --------------------------------------------------------------------------------------------
# The report.
# --------------------------------------------------------------------------------------------


def _f(x, digits=4):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if x == 0:
        return "0"
    if abs(x) >= 100:
        return f"{x:.1f}"
    return f"{x:.{digits}g}" if abs(x) < 1e-3 else f"{x:.{digits}f}"


def _captioned_table(L, caption, columns):
    """Append a blank line, `caption`, a blank line and a markdown table head with `columns` to L."""
    L += ["", caption, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def _verdict(d, allowed, se):
    if not math.isfinite(d):
        return "-"
    if math.isfinite(allowed) and abs(d) <= allowed:
        return "ok"
    if math.isfinite(se) and se > 0 and abs(d) <= 3 * se:
        return "ok (> spread, < 3 SE)"
    return "**DIFFERS**"


NOTES_BEGIN = "<!-- findings: kept on regeneration -->"
NOTES_END = "<!-- end of findings -->"


def bead_section(runs: Path, fig_dir: Path, rel) -> list:
    """The single-bead check: one bead through both codes, same inflow; deterministic."""
    cfg, _ = bead_case()
    L = ["## Single-bead check (deterministic)", ""]
    ins = cfg.insertion
    gap = (ins.face_y[1] + cfg.chute.radius) * 1e3
    steep = math.radians(BEAD_ANGLES[-1])
    sliding = 9.81 * (math.sin(steep) - cfg.wall.friction * math.cos(steep))
    L.append(
        f"One bead (`{' '.join('--set ' + o for o in BEAD_OVERRIDES)}`: LIGGGHTS's insert/stream drops it "
        f"from a {np.ptp(ins.face_x) * 1e3:.1f} x {np.ptp(ins.face_y) * 1e3:.2f} mm face whose top is {gap:.1f} mm "
        f"above the bottom of a {cfg.chute.length:g} m chute, jaxchute replays the same release); without "
        f"neighbours there is no chaos, so the two codes should agree up to round-off and the mesh's faceting; "
        f"the wall's restitution is {cfg.wall.restitution:g} so that the bead settles at once after the drop. "
        f"At {BEAD_ANGLES[0]:g} deg it rolls (mu > 2/7 tan theta: "
        f"a = 5/7 g sin theta = {5 / 7 * 9.81 * math.sin(math.radians(BEAD_ANGLES[0])):.4f} m/s^2 on a plane), "
        f"at {BEAD_ANGLES[-1]:g} deg it slides (a = g (sin - mu cos) = "
        f"{sliding:.4f} m/s^2)."
    )
    L.append("")
    L.append(
        "L = LIGGGHTS on the exported deck (STL half-pipe); P = the same deck with LIGGGHTS's exact "
        "primitive cylinder (`"
        + PRIMITIVE_WALL.format(type=len(cfg.species) + 1, radius=cfg.chute.radius).replace("\n", "` and `")
        + "`) instead of the meshes (a diagnostic; a full cylinder has no open rim, which a bead at the bottom "
        "never meets); R = jaxchute replaying L's release (P releases the bead identically)."
    )
    L.append("")
    L.append(
        "| angle | bead | released at (x, y) mm | exit time L / P / R (s) | R - L, R - P (s) | exit v_z L / P / R "
        "(m/s) | R - L, R - P (m/s) | max abs(v_z R - v_z L), max abs(v_z R - v_z P) on the series (m/s) | "
        "dv_z/dt over the second half of the series, L / P / R (m/s^2) |"
    )
    L.append("|" + "---|" * 9)
    series = {}
    for angle in BEAD_ANGLES:
        lig_dir = runs / run_name("liggghts", angle, 0)
        h5 = runs / f"{run_name('replay', angle, 0)}.h5"
        if not (lig_dir / "exit_raw.txt").is_file() or not h5.is_file():
            L.append(f"| {angle:g} | (missing) | | | | | | | |")
            continue
        lg = load_liggghts(lig_dir, cfg)
        jx = load_jaxchute(h5, cfg)
        prim_dir = runs / run_name("liggghtsprim", angle, 0)
        pr = load_liggghts(prim_dir, cfg) if (prim_dir / "exit_raw.txt").is_file() else None
        name = cfg.species[int(lg["release_species"][0])].name
        pos = lg["release_position"][0] * 1e3
        if not (lg["n_exited"] and jx["n_exited"]):
            L.append(
                f"| {angle:g} | {name} | ({pos[0]:.2f}, {pos[1]:.2f}) | exited L {lg['n_exited']}, R "
                f"{jx['n_exited']} | | | | | |"
            )
            continue
        common, ia, ib = np.intersect1d(lg["series_step"], jx["series_step"], return_indices=True)
        ok = (lg["series_n"][ia] > 0) & (jx["series_n"][ib] > 0)
        k = int(lg["release_species"][0])
        dv = np.abs(jx["series_v"][ib[ok], k, 2] - lg["series_v"][ia[ok], k, 2])
        vp_s = np.full(ok.sum(), np.nan)
        if pr is not None and pr["n_exited"]:
            _, ip, jp = np.intersect1d(lg["series_step"][ia[ok]], pr["series_step"], return_indices=True)
            vp_s[ip] = pr["series_v"][jp, k, 2]
        series[angle] = (lg["series_time"][ia[ok]], lg["series_v"][ia[ok], k, 2], jx["series_v"][ib[ok], k, 2], vp_s)
        tl, tj = lg["exit_time"][0], jx["exit_time"][0]
        vl, vj = lg["exit_velocity"][0, 2], jx["exit_velocity"][0, 2]
        tp, vp = (
            (pr["exit_time"][0], pr["exit_velocity"][0, 2]) if pr is not None and pr["n_exited"] else (math.nan,) * 2
        )
        t_s, vl_s, vj_s, _ = series[angle]
        late = t_s >= t_s[0] + 0.5 * (t_s[-1] - t_s[0])

        def slope(v):
            m = late & np.isfinite(v)
            return np.polyfit(t_s[m], v[m], 1)[0] if m.sum() >= 3 else math.nan

        dvp = np.nanmax(np.abs(vj_s - vp_s)) if np.any(np.isfinite(vp_s)) else math.nan
        L.append(
            f"| {angle:g} | {name} | ({pos[0]:.2f}, {pos[1]:.2f}) | {tl:.5f} / {tp:.5f} / {tj:.5f} | "
            f"{tj - tl:+.1e}, {tj - tp:+.1e} | {vl:.5f} / {vp:.5f} / {vj:.5f} | {vj - vl:+.1e}, {vj - vp:+.1e} | "
            f"{dv.max():.1e}, {dvp:.1e} | {slope(vl_s):.4f} / {slope(vp_s):.4f} / {slope(vj_s):.4f} |"
        )
    L.append("")
    if series:
        fig, axes = _figure(1, len(series), (4.5 * len(series), 3.2))
        for ax, (angle, (t, vl, vj, vp)) in zip(axes[0], series.items()):
            ax.plot(t, vl, color=COLOR["liggghts"], label="LIGGGHTS (mesh)")
            ax.plot(t, vj, color=COLOR["replay"], ls="--", label="jaxchute (replay)")
            ax2 = ax.twinx()
            ax2.plot(t, vj - vl, color="gray", lw=0.8, label="jaxchute - LIGGGHTS mesh")
            ax2.plot(t, vj - vp, color="tab:green", lw=0.8, label="jaxchute - LIGGGHTS primitive")
            ax2.set_ylabel("difference of v_z (m/s)", fontsize=8)
            ax2.legend(fontsize=7, loc="lower right")
            ax.set_title(f"one bead, {angle:g} deg: v_z", fontsize=9)
            ax.set_xlabel("t (s)")
            ax.legend(fontsize=7, loc="upper left")
        written = []
        _save(fig, fig_dir / "bead.png", written)
        L.append(f"![one bead: v_z in both codes]({rel(fig_dir / 'bead.png')})")
        L.append("")
    return L


SHORT_KEYS = ("t_res_{}", "t_exit_{}", "speed_{}")  # per species, then S and S_w


def short_table(cfg, results, seeds) -> list:
    """The short table (markdown lines): per angle, residence and exit time per species, exit
    speed |v| per species, S and S_w; each code's mean over the seeds with the seed spread."""
    names = [s.name for s in cfg.species]
    keys = [k.format(n) for k in SHORT_KEYS for n in names] + ["S", "S_w"]
    L = ["## Short table", ""]
    L.append("| angle | quantity | " + " | ".join(f"{LABEL[c]} (spread)" for c in CODES) + " |")
    L.append("|---|---|" + "---|" * len(CODES))
    for angle, res in results.items():
        rows = {r["key"]: r for r in res["rows"]}
        for key in keys:
            r = rows[key]
            unit = f" ({r['unit']})" if r["unit"] else ""
            digits = 3 if key.startswith("speed_") or key == "S" else 4
            cells = [f"{r['mean'][c]:.{digits}f} ({r['spread'][c]:.{digits}f})" for c in CODES]
            L.append(f"| {angle:g} | {r['label']}{unit} | " + " | ".join(cells) + " |")
    L.append("")
    L.append(
        f"Means over seeds {', '.join(map(str, seeds))}, in brackets the seed spread (max - min); the replay "
        "runs take LIGGGHTS's inflow of the same seed. Residence time = exit - release."
    )
    L.append("")
    return L


def _case_name(config_path) -> str:
    if config_path is None:
        return "the packaged paper case (configs/paper.toml)"
    return f"`{os.path.relpath(Path(config_path).resolve(), ROOT)}`"


def _walls_text(cfg) -> str:
    """The chute's walls, for the report's case line: the half-pipe's radius, or each mesh file
    (path from the repository, facets, bounds, the first 12 hex digits of its sha256)."""
    if cfg.chute.walls != "mesh":
        return f"radius {cfg.chute.radius:g} m"
    from jaxchute.mesh import load_meshes

    parts = []
    for p in load_meshes(cfg.chute.mesh).provenance():
        path = os.path.relpath(p["file"], ROOT)
        lo, hi = (", ".join(f"{v:.4g}" for v in b) for b in (p["lower"], p["upper"]))
        parts.append(f"`{path}` ({p['n_triangles']} facets, ({lo}) .. ({hi}) m, sha256 {p['sha256'][:12]})")
    return "mesh walls " + ", ".join(parts) + "; no rim rule: lost = out of the chute's box"


def report(
    cfg, overrides, angles, seeds, runs: Path, out: Path, fig_dir: Path, argv, bead_runs=None, config_path=None
) -> int:
    data = load_all(cfg, angles, seeds, runs)
    missing = [run_name(c, a, s) for a in angles for s in seeds for c in CODES if (c, a, s) not in data]
    have_angles = [a for a in angles if all((c, a, s) in data for c in CODES for s in seeds)]
    results = {a: compare_angle(data, cfg, a, seeds) for a in have_angles}
    written = figures(data, cfg, have_angles, seeds, results, fig_dir) if have_angles else []
    names = [s.name for s in cfg.species]
    head, dirty = git_state()
    rel = lambda p: os.path.relpath(p, out.parent)  # noqa: E731
    L = []
    L.append("# jaxchute against LIGGGHTS on the same exported cases")
    L.append("")
    L.append(
        f"Written by `{('python -m experiments.tools.liggghts_crosscheck ' + ' '.join(argv)).strip()}` on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; jaxchute at git {head}"
        + (f" with uncommitted changes in {', '.join(dirty)}" if dirty else "")
        + "."
    )
    L.append("")
    ins = cfg.insertion
    L.append(
        f"**Case**: {_case_name(config_path)} with `{' '.join('--set ' + o for o in overrides)}`: "
        f"{ins.n_particles} particles ({', '.join(f'{s.name} {s.diameter * 1e3:g} mm' for s in cfg.species)}, "
        f"mass fractions {', '.join(f'{s.mass_fraction:g}' for s in cfg.species)}) at {ins.mass_rate:g} kg/s "
        f"entering at {list(ins.velocity)} m/s through z = {cfg.chute.insertion_z:g} m; chute {cfg.chute.length:g} m "
        f"long, {_walls_text(cfg)}; dt {cfg.run.dt:g} s, jaxchute in {cfg.run.precision}; angles "
        f"{', '.join(f'{a:g}' for a in angles)} deg; seeds {', '.join(map(str, seeds))}. Runs cached in "
        f"`{os.path.relpath(runs, ROOT)}/`."
    )
    L.append("")
    L.append(
        "Three runs per angle and seed, one process at a time: **LIGGGHTS** 3.8 serial on the deck "
        "`jaxchute export-liggghts` writes (`jaxchute.liggghts.write_deck`), **replay** = jaxchute "
        "replaying the inflow that LIGGGHTS run recorded (`insertion.replay`, same particles, release "
        "times and positions), **own** = jaxchute with its own seeded insertion (a different random inflow)."
    )
    L.append("")
    if missing:
        L.append(f"**Missing runs** (not in the cache; rerun without --report-only): {', '.join(missing)}")
        L.append("")
    L.append("How the codes are compared:")
    L.append("")
    L.append(
        f"- per-run scalars; the yardstick is the **seed spread** (max - min over the seeds) of LIGGGHTS and of "
        f"jaxchute's own insertion: *allowed* = the larger of the two. replay - LIGGGHTS is the mean over seeds "
        f"of the paired difference (same inflow); own - LIGGGHTS the difference of the seed means. Verdict `ok` "
        f"when abs(difference) <= allowed; `ok (> spread, < 3 SE)` when it is above the spread of {len(seeds)} "
        f"seeds but within 3 combined standard errors (SE of a particle mean: std/sqrt(n) per run; of the "
        f"counts: sqrt(lost); of S and S_w: their sd over {N_PERMUTATIONS} permutations of the species labels "
        f"among the same exits, the statistic's sampling noise at this particle count; combined over the "
        f"seeds and the two codes); `DIFFERS` otherwise."
    )
    L.append(
        f"- exit times per species: two-sample KS statistic D (scipy `ks_2samp`, smallest p-value over the "
        f"pairs, 5% critical value {KS_C_ALPHA:.3f} sqrt((n+m)/(nm))) for replay vs LIGGGHTS (same seed), own vs "
        f"LIGGGHTS (all seed pairs), and within each code between seeds (the yardstick). The same for "
        f"residence times (exit - release), which takes out the inflow's timing."
    )
    L.append(
        f"- mean-velocity series (per species, per component, every {cfg.run.record_every} steps, the "
        f"released particles in the chute): RMS difference over the samples where both runs hold at least "
        f"{MIN_FRACTION:.0%} of the particles in the chute; yardstick: the seed-to-seed RMS of each code. "
        f"For own vs LIGGGHTS also with own's series moved in time by the difference of the species' mean "
        f"release times (the two insertions release at different times)."
    )
    L.append(
        f"- exit bins of {cfg.analysis.bin_width:g} s from each run's first exit: phi_large per bin, S (Eq. 5), "
        f"S_w and their noise floors ({N_PERMUTATIONS} label permutations), with phi_bar = the run's inserted "
        f"large volume fraction (LIGGGHTS draws species at random: it varies between its seeds)."
    )
    L.append("")
    if not results:
        L.append("No angle has all its runs yet.")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text("\n".join(L) + "\n", encoding="utf-8")
        return 1
    # ---- summary table
    L.append("## Summary")
    L.append("")
    hdr = ["angle", "exited L / R / O", "lost L / R / O"]
    for n in names:
        hdr += [f"KS D exit {n}: R-L / O-L / L-L / O-O (crit)"]
    for n in names:
        hdr += [f"exit speed {n}: L / R / O (m/s)"]
    hdr += ["S_w: L / R / O", "S: L / R / O", "flags"]
    L.append("| " + " | ".join(hdr) + " |")
    L.append("|" + "---|" * len(hdr))
    all_flags = {}
    for angle, res in results.items():
        rows = {r["key"]: r for r in res["rows"]}
        flags = []
        for r in res["rows"]:
            if r["key"] in ("phi_bar", "S_floor", "S_w_floor") or r["key"].startswith(("t_release_", "y_release_")):
                continue
            for side, d, se in (("replay", r["d_replay"], r["se_replay"]), ("own", r["d_own"], r["se_own"])):
                if _verdict(d, r["allowed"], se) == "**DIFFERS**":
                    flags.append(f"{side}: {r['label']}")
        for row in res["ks"]:
            yard = max(row["liggghts_seeds"][0], row["own_seeds"][0])
            for side in ("replay", "own"):
                d = row[f"{side}_vs_liggghts"][0]
                if math.isfinite(d) and d > yard and d > row[f"{side}_vs_liggghts"][2]:
                    flags.append(f"{side}: KS D of {row['what']} time, {row['species']}")
        for row in res["rms"]:
            yard = max(row["liggghts_seeds"], row["own_seeds"])
            for side in ("replay", "own"):
                if row[f"{side}_vs_liggghts"] > yard:
                    note = ""
                    if side == "own":
                        note = (
                            " (within it once shifted by the release-time difference)"
                            if row["own_vs_liggghts_shifted"] <= yard
                            else " (also once shifted)"
                        )
                    flags.append(
                        f"{side}: series {row['component']} {row['species']} "
                        f"({row[f'{side}_vs_liggghts'] / yard:.2f} x the seed RMS){note}"
                    )
        all_flags[angle] = flags

        def three(key, fmt=_f):
            r = rows[key]
            return " / ".join(fmt(r["mean"][c]) for c in CODES)

        cells = [
            f"{angle:g}",
            three("exited", lambda x: _f(x, 1) if not float(x).is_integer() else str(int(x))),
            three("lost", lambda x: _f(x, 1) if not float(x).is_integer() else str(int(x))),
        ]
        for row in res["ks"]:
            if row["what"] != "exit":
                continue
            cells.append(
                f"{row['replay_vs_liggghts'][0]:.3f} / {row['own_vs_liggghts'][0]:.3f} / "
                f"{row['liggghts_seeds'][0]:.3f} / {row['own_seeds'][0]:.3f} ({row['replay_vs_liggghts'][2]:.3f})"
            )
        for n in names:
            cells.append(three(f"speed_{n}", lambda x: f"{x:.3f}"))
        cells += [
            three("S_w", lambda x: f"{x:.3f}"),
            three("S", lambda x: f"{x:.3f}"),
            str(len(flags)) if flags else "none",
        ]
        L.append("| " + " | ".join(cells) + " |")
    L.append("")
    L.append(
        f"L = LIGGGHTS, R = jaxchute replaying LIGGGHTS's inflow, O = jaxchute's own insertion; means over "
        f"the {len(seeds)} seeds. KS D: R-L mean over seeds (paired), O-L mean over all seed pairs, L-L and O-O "
        f"between the seeds of one code; crit: the 5% critical value of one pair. flags: differences larger "
        f"than both codes' seed spread and (for particle means) than 3 SE, listed below the tables."
    )
    L.append("")
    L += short_table(cfg, results, seeds)
    # ---- per angle
    for angle, res in results.items():
        L.append(f"## {angle:g} degrees")
        L.append("")
        L.append(
            "| quantity | unit | LIGGGHTS | spread | replay | replay - LIGGGHTS (paired) | own | spread | "
            "own - LIGGGHTS | allowed | 3 SE (R / O) | verdict replay | verdict own |"
        )
        L.append("|" + "---|" * 13)
        for r in res["rows"]:
            info = r["key"] in ("phi_bar",) or r["key"].startswith(("t_release_", "y_release_"))
            vr = "(inflow)" if info else _verdict(r["d_replay"], r["allowed"], r["se_replay"])
            vo = "(inflow)" if info else _verdict(r["d_own"], r["allowed"], r["se_own"])
            if r["key"] in ("S_floor", "S_w_floor"):
                vr = vo = "(reference)"
            L.append(
                f"| {r['label']} | {r['unit']} | {_f(r['mean']['liggghts'])} | {_f(r['spread']['liggghts'])} | "
                f"{_f(r['mean']['replay'])} | {_f(r['d_replay'])} | {_f(r['mean']['own'])} | "
                f"{_f(r['spread']['own'])} | {_f(r['d_own'])} | {_f(r['allowed'])} | "
                f"{_f(3 * r['se_replay'])} / {_f(3 * r['se_own'])} | {vr} | {vo} |"
            )
        _captioned_table(
            L,
            "Exit and residence times, two-sample KS (D, smallest p over the pairs):",
            [
                "times",
                "species",
                "replay vs LIGGGHTS",
                "own vs LIGGGHTS",
                "LIGGGHTS seeds",
                "own seeds",
                "replay seeds",
                "5% crit (one pair)",
                "pooled own vs pooled LIGGGHTS",
            ],
        )
        for row in res["ks"]:

            def c(name):
                d, p, _, n = row[name]
                return "-" if not n else f"{d:.3f} (p {p:.2g})"

            pd, pp, pc = row["pooled_own_vs_liggghts"]
            L.append(
                f"| {row['what']} | {row['species']} | {c('replay_vs_liggghts')} | {c('own_vs_liggghts')} | "
                f"{c('liggghts_seeds')} | {c('own_seeds')} | {c('replay_seeds')} | "
                f"{row['replay_vs_liggghts'][2]:.3f} | {pd:.3f} (p {pp:.2g}, crit {pc:.3f}) |"
            )
        _captioned_table(
            L,
            "Mean-velocity series, RMS difference (m/s):",
            [
                "species",
                "component",
                "replay vs LIGGGHTS",
                "own vs LIGGGHTS",
                "own vs LIGGGHTS, own shifted by the release-time difference",
                "LIGGGHTS seeds",
                "own seeds",
                "replay seeds",
            ],
        )
        for row in res["rms"]:
            L.append(
                f"| {row['species']} | {row['component']} | "
                + " | ".join(
                    f"{row[k]:.4f}"
                    for k in (
                        "replay_vs_liggghts",
                        "own_vs_liggghts",
                        "own_vs_liggghts_shifted",
                        "liggghts_seeds",
                        "own_seeds",
                        "replay_seeds",
                    )
                )
                + " |"
            )
        L.append("")
        if all_flags[angle]:
            L.append("Flagged (beyond both codes' seed spread): " + "; ".join(all_flags[angle]) + ".")
        else:
            L.append("Nothing flagged at this angle.")
        L.append("")
        L.append(f"![velocity series at {angle:g} deg]({rel(fig_dir / f'velocity_{angle:g}deg.png')})")
        L.append("")
    L.append("## Figures")
    L.append("")
    for name, caption in (
        ("exit_time_cdf.png", "exit-time distributions per species"),
        ("phi_bins.png", "phi_large per exit-time bin"),
        ("scalars_vs_angle.png", "S, S_w, exit speeds and residence times per run"),
        ("in_chute_and_lost.png", f"particles in the chute and {lost_label(cfg)}"),
        (
            "inflow.png",
            "the inflows: LIGGGHTS's insert/stream (also what the replay runs get) and jaxchute's own insertion",
        ),
    ):
        L.append(f"![{caption}]({rel(fig_dir / name)})")
        L.append("")
    if bead_runs is not None:
        L += bead_section(bead_runs, fig_dir, rel)
    # ---- cost
    L.append("## Cost of the runs")
    L.append("")
    L.append("| run | wall s | CPU s |")
    L.append("|---|---|---|")
    tot = {c: [0.0, 0.0] for c in CODES}
    for angle in angles:
        for seed in seeds:
            for code in CODES:
                run = data.get((code, angle, seed))
                if run is None or "wall_s" not in run:
                    continue
                tot[code][0] += run["wall_s"]
                tot[code][1] += run["cpu_s"]
                L.append(f"| {run_name(code, angle, seed)} | {run['wall_s']:.0f} | {run['cpu_s']:.0f} |")
    for code in CODES:
        L.append(f"| **all {LABEL[code]}** | {tot[code][0]:.0f} | {tot[code][1]:.0f} |")
    L.append(f"| **all runs** | {sum(v[0] for v in tot.values()):.0f} | {sum(v[1] for v in tot.values()):.0f} |")
    L.append("")
    L.append(
        "Wall times are on this 2-core machine while other jobs shared it; CPU s is user + system of the child "
        "process (jaxchute's includes its start-up and compilation)."
    )
    L.append("")
    # the findings (written by hand after reading the numbers) survive a regeneration
    notes = ""
    if out.is_file():
        old = out.read_text(encoding="utf-8")
        if NOTES_BEGIN in old and NOTES_END in old:
            notes = old[old.index(NOTES_BEGIN) + len(NOTES_BEGIN) : old.index(NOTES_END)].strip("\n")
    L.append(NOTES_BEGIN)
    L.append(
        notes
        or "## Findings\n\n(none written yet: this block between the markers is kept when the report is regenerated)"
    )
    L.append(NOTES_END)
    L.append("")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(L) + "\n", encoding="utf-8")
    log(f"wrote {out} and {len(written)} figures in {fig_dir}")
    return 0


# --------------------------------------------------------------------------------------------
# Main.
# --------------------------------------------------------------------------------------------


def _floats(text):
    return [float(x) for x in text.split(",") if x.strip()]


def _ints(text):
    return [int(x) for x in text.split(",") if x.strip()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config", nargs="?", default=None, help="a TOML case (default: the packaged paper case)")
    p.add_argument("--angles", type=_floats, default=[15.0, 30.0, 45.0, 60.0])
    p.add_argument("--seeds", type=_ints, default=[0, 1])
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=None,
        metavar="K=V",
        help=f"config override (repeatable; default {' '.join(DEFAULT_OVERRIDES)})",
    )
    p.add_argument("--runs", default=str(ROOT / "runs" / "crosscheck"), help="cache of the runs")
    p.add_argument("--out", default=str(RESULTS / "liggghts_crosscheck.md"))
    p.add_argument("--figures", default=str(RESULTS / "liggghts_crosscheck"))
    p.add_argument("--no-bead", action="store_true", help="leave out the single-bead check")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--runs-only", action="store_true", help="run what is missing, write no report")
    g.add_argument("--report-only", action="store_true", help="report on the cached runs, run nothing")
    args = p.parse_args(argv)
    overrides = DEFAULT_OVERRIDES if args.overrides is None else args.overrides
    if len(args.seeds) < 2:
        p.error("--seeds: at least two seeds (the seed-to-seed spread is the yardstick)")
    if shutil.which("liggghts") is None and not args.report_only:
        p.error("liggghts is not on PATH")
    cfg = load_config(args.config, overrides)
    runs = Path(args.runs) / case_tag(cfg, overrides)
    runs.mkdir(parents=True, exist_ok=True)
    (runs / "case.toml").write_text(config_to_toml(cfg), encoding="utf-8")
    t0 = time.perf_counter()
    if not args.report_only:
        run_all(cfg, args.config, overrides, args.angles, args.seeds, runs)
        if not args.no_bead:
            run_beads(Path(args.runs))
        log(f"runs done in {time.perf_counter() - t0:.0f} s")
    if args.runs_only:
        return 0
    from_report = report(
        cfg,
        overrides,
        args.angles,
        args.seeds,
        runs,
        Path(args.out),
        Path(args.figures),
        argv if argv is not None else sys.argv[1:],
        None if args.no_bead else Path(args.runs) / bead_case()[1],
        config_path=args.config,
    )
    return from_report


if __name__ == "__main__":
    sys.exit(main())
