"""The two packaged vessels against LIGGGHTS on the same STL (issue 27, part 4), 2026-12-24.

    python -m experiments.studies.vessels_crosscheck [--runs runs/vessels] [--only hopper,drum]

For configs/hopper.toml and configs/drum.toml, each with particle snapshots every 2000 steps:
export-liggghts writes the deck (the meshes as given, the plug's removal, the drum's move/mesh),
LIGGGHTS (Debian's `liggghts`) runs it and jaxchute runs the config, each from its own inflow
(insert/stream's packets, the same mass rate, face and velocity), cached in --runs (a folder
that holds `lig_NAME/` and `jax_NAME.h5`: delete them to run again). Then (jaxchute/vessels.py):

- hopper: the steady discharge rate (kg/s, the 20-80 % of the mass that leaves) of both codes
  against Beverloo's W = C rho_b sqrt(g) (D0 - k d)^2.5 (C = 0.58, k = 1.4, rho_b = 0.6 rho_p
  (a random packing), d the Sauter mean diameter of the inflow), the time the first and half of
  the mass leave after the plug is pulled, and the fines' share of what leaves per 0.1 s;
- drum: per snapshot after the drum has turned for `--settle` s, the dynamic angle of repose,
  the free surface's speed and the radial segregation index, their means and spread over the
  frames per code, and the index against time (the figure).

Writes experiments/results/vessels_crosscheck.md and vessels_crosscheck.png.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from experiments import common
from jaxchute import vessels
from jaxchute.config import load_config
from jaxchute.liggghts import read_exits, read_snapshots, write_deck

CONFIGS = {"hopper": common.ROOT / "configs" / "hopper.toml", "drum": common.ROOT / "configs" / "drum.toml"}
SETS = ["run.snapshot_every=2000"]
PACKING = 0.6  # the bed's solid fraction in Beverloo's bulk density (random packing of spheres, 0.58-0.64)


def run_both(name: str, runs: Path) -> tuple[Path, Path]:
    """(LIGGGHTS's folder, jaxchute's results file) of `name`, run where missing."""
    cfg = load_config(CONFIGS[name], SETS)
    lig, jax = runs / f"lig_{name}", runs / f"jax_{name}.h5"
    if not (lig / "log.liggghts").is_file() or "FINISHED" not in (lig / "log.liggghts").read_text():
        write_deck(cfg, cfg.chute.angle_deg, cfg.insertion.seed, lig)
        common.log(f"LIGGGHTS {name}")
        common.timed(["liggghts", "-in", "in.chute"], lig, lig / "out.txt")
    if not jax.is_file():
        common.log(f"jaxchute {name}")
        cmd = [sys.executable, "-m", "jaxchute", "run", str(CONFIGS[name]), "--out", str(jax)]
        common.timed(cmd + [a for s in SETS for a in ("--set", s)], common.ROOT, runs / f"jax_{name}.log")
    return lig, jax


def _mass(cfg, diameter):
    return cfg.material.density * math.pi / 6 * np.asarray(diameter, float) ** 3


def hopper_rows(cfg, lig: Path, jax: Path) -> tuple[list[dict], dict]:
    from jaxchute.results import load_results

    r = load_results(jax).runs[0]
    exits = {
        "jaxchute": (np.asarray(r.exit_time), np.asarray(r.exit_diameter), np.asarray(r.exit_species)),
    }
    e = read_exits(lig)
    exits["LIGGGHTS"] = (e["time"], e["diameter"], e["species"])
    diameters = np.concatenate([d for _, d, _ in exits.values()])
    d32 = float(np.sum(diameters**3) / np.sum(diameters**2))
    from jaxchute.mesh import load_meshes

    plug = next(m for m in cfg.mesh_motion if m.remove_at > 0)
    lower, upper = load_meshes([plug.file]).bounds()
    orifice = float(upper[0] - lower[0])  # the plug's disc spans the orifice
    w_beverloo = vessels.beverloo(PACKING * cfg.material.density, orifice, d32)
    rows, shares = [], {}
    edges = plug.remove_at + np.arange(0.0, cfg.run.t_end - plug.remove_at + 1e-9, 0.1)
    for code, (t, d, species) in exits.items():
        m = _mass(cfg, d)
        order = np.argsort(t)
        t, m, small = t[order], m[order], species[order] == 0
        first = np.cumsum(m) / np.sum(m) <= 0.5  # the first half of the mass out
        rows.append(
            {
                "code": code,
                "beads out": len(t),
                "rate (kg/s)": vessels.discharge_rate(t, m),
                "first out after the plug (s)": float(t[0] - plug.remove_at) if len(t) else math.nan,
                "half the mass out (s)": float(t[np.argmin(first)] - plug.remove_at) if len(t) else math.nan,
                "fines' share, first half": float(np.sum(m[first & small]) / np.sum(m[first])),
                "fines' share, second half": float(np.sum(m[~first & small]) / np.sum(m[~first])),
            }
        )
        shares[code] = vessels.fines_share(t, m, small, edges)
    rows.append(
        {"code": f"Beverloo (C 0.58, k 1.4, rho_b {PACKING} rho_p, d32 {d32 * 1e3:.2f} mm)", "rate (kg/s)": w_beverloo}
    )
    return rows, {"edges": edges, "shares": shares}


def drum_series(cfg, lig: Path, jax: Path, settle: float) -> dict:
    """Per code: (times, repose angle deg, surface speed m/s, radial index) of the frames from
    the drum's start plus `settle`."""
    from jaxchute.results import load_results

    start = next(m.start for m in cfg.mesh_motion) + settle
    frames = {"LIGGGHTS": read_snapshots(lig, cfg.run.dt)}
    snaps = load_results(jax).runs[0].snapshots
    frames["jaxchute"] = [
        {
            "time": float(t),
            "position": np.asarray(snaps[f"{k:05d}"]["position"]),
            "velocity": np.asarray(snaps[f"{k:05d}"]["velocity"]),
            "diameter": 2 * np.asarray(snaps[f"{k:05d}"]["radius"]),
            "species": np.asarray(snaps[f"{k:05d}"]["species"]),
        }
        for k, t in enumerate(np.asarray(snaps["time"]))
    ]
    out = {}
    for code, fs in frames.items():
        rows = []
        for f in fs:
            if f["time"] < start:
                continue
            inside = np.hypot(f["position"][:, 0], f["position"][:, 1]) < 0.025  # in the drum (not waiting)
            p, v, r, small = (
                f["position"][inside, :2],
                f["velocity"][inside],
                f["diameter"][inside] / 2,
                f["species"][inside] == 0,
            )
            rows.append(
                (
                    f["time"],
                    vessels.repose_angle(p, r),
                    vessels.surface_speed(p, v, r),
                    vessels.radial_segregation(p, small),
                )
            )
        out[code] = np.array(rows)
    return out


def _table(rows) -> str:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        cells = [f"{r[k]:.4g}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", default=str(common.ROOT / "runs" / "vessels"))
    p.add_argument("--only", default="hopper,drum")
    p.add_argument("--settle", type=float, default=0.3, help="s of turning before the drum's frames count")
    args = p.parse_args(argv)
    runs = Path(args.runs)
    runs.mkdir(parents=True, exist_ok=True)
    head, dirty = common.git_state()
    text = [
        "# The vessels against LIGGGHTS on the same STL",
        "",
        f"`python -m experiments.studies.vessels_crosscheck --runs {args.runs}` at commit {head}"
        + (f" (changed: {', '.join(dirty)})" if dirty else "")
        + "; one seed (0) per code, each from its own inflow; the runs' CPU seconds in the last table.",
        "",
    ]
    figure = {}
    for name in args.only.split(","):
        cfg = load_config(CONFIGS[name], SETS)
        lig, jax = run_both(name, runs)
        if name == "hopper":
            rows, shares = hopper_rows(cfg, lig, jax)
            text += ["## Hopper (configs/hopper.toml)", "", _table(rows), ""]
            text += ["Fines' share of the mass leaving per 0.1 s after the plug is pulled:", ""]
            share_rows = [
                {"from (s)": float(a - shares["edges"][0]), **{c: float(s[i]) for c, s in shares["shares"].items()}}
                for i, a in enumerate(shares["edges"][:-1])
                if not all(math.isnan(s[i]) for s in shares["shares"].values())  # past the last exit: none
            ]
            text += [_table(share_rows), ""]
        else:
            series = drum_series(cfg, lig, jax, args.settle)
            rows = []
            for code, s in series.items():
                if len(s) == 0:
                    continue
                rows.append(
                    {
                        "code": code,
                        "frames": len(s),
                        "repose angle (deg)": float(np.nanmean(s[:, 1])),
                        "its spread (deg)": float(np.nanstd(s[:, 1])),
                        "surface speed (m/s)": float(np.nanmean(s[:, 2])),
                        "radial index, first frame": float(s[0, 3]),
                        "radial index, last frame": float(s[-1, 3]),
                    }
                )
            text += ["## Drum (configs/drum.toml)", "", _table(rows), ""]
            figure = series
    text += ["## What each run cost (CPU seconds of its whole process, /usr/bin/time's user time)", ""]
    cost = []
    for name in args.only.split(","):
        for code, path in (("LIGGGHTS", runs / f"lig_{name}" / "time.txt"), ("jaxchute", runs / f"jax_{name}.log")):
            line = next((x for x in path.read_text().splitlines()[::-1] if "s user" in x), "") if path.is_file() else ""
            cost.append({"case": name, "code": code, "wall and CPU": line or "not timed"})
    text += [_table(cost), ""]
    common.write_report(common.RESULTS / "vessels_crosscheck.md", "\n".join(text))
    if figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
        for code, s in figure.items():
            if len(s):
                axes[0].plot(s[:, 0], s[:, 1], label=code)
                axes[1].plot(s[:, 0], s[:, 3], label=code)
        axes[0].set(xlabel="t (s)", ylabel="dynamic angle of repose (deg)")
        axes[1].set(xlabel="t (s)", ylabel="radial segregation index")
        axes[0].legend()
        fig.tight_layout()
        fig.savefig(common.RESULTS / "vessels_crosscheck.png", dpi=120)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
