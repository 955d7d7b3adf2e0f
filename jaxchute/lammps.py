"""A LAMMPS deck of a periodic chute (`jaxchute export-lammps`): the same bed, walls and contact
law in LAMMPS's GRANULAR package, to benchmark against and to check the physics.

    write_deck(config, bed, out_dir, n_steps, dump_every) -> in.periodic (and data.periodic)

The law: `pair_style granular` with `hertz/material E e nu tangential mindlin NULL x_t mu damping
tsuji` is jaxchute's (LIGGGHTS's) Hertz-Mindlin with history:
- normal: F = 4/3 E* a delta (a = sqrt(R* delta)) and E* mixed as LIGGGHTS does;
- normal damping: LAMMPS's tsuji is alpha(e_L) sqrt(m* k_n), k_n = 4/3 E* a; LIGGGHTS's is
  2 sqrt(5/6) |beta(e)| sqrt(m* 2 E* a), beta = ln e / sqrt(ln^2 e + pi^2): they are equal when
  alpha(e_L) = sqrt(5) |beta(e)|, and the deck gives LAMMPS the e_L that solves this
  (`tsuji_restitution`), not e itself;
- tangential: k_t = 8 G* a (NULL: from E and nu, as LIGGGHTS's G*), damping x_t times the normal
  one with x_t = sqrt(4 G* / E*) (LIGGGHTS's gamma_t / gamma_n = sqrt(S_t / S_n)), Coulomb cap
  mu |F_n|; LAMMPS tests the cap on the spring and damping force together and keeps the damping
  while sliding, LIGGGHTS the spring alone: the one difference of the laws;
- a frozen base sphere counts with infinite mass (`fix freeze`, LAMMPS's m* = the other's mass),
  as jaxchute's FROZEN particles; the floor is `fix wall/gran` on the plane y = floor.
Particles start at the bed's places and velocities with zero spin and no contact history.
Types: 1..S the species, S + 1 the base.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from jaxchute import chute, contact, periodic_bed, sizes
from jaxchute.config import Config, ConfigError

TSUJI = (1.2728, -4.2783, 11.087, -22.348, 27.467, -18.022, 4.8218)  # alpha(e), LAMMPS pair_granular.cpp


def tsuji_alpha(e: float) -> float:
    """LAMMPS's tsuji damping factor alpha of a restitution e (Tsuji's fit)."""
    return sum(c * e**k for k, c in enumerate(TSUJI))


def liggghts_alpha(e: float) -> float:
    """alpha of LIGGGHTS's Hertz damping of restitution e in LAMMPS's tsuji form: sqrt(5) |beta|,
    beta = ln e / sqrt(ln^2 e + pi^2) (contact.damping_beta, here in float64 on the host)."""
    log_e = math.log(e)
    return math.sqrt(5.0) * abs(log_e / math.sqrt(log_e**2 + math.pi**2))


def tsuji_restitution(e: float) -> float:
    """The restitution e_L to give LAMMPS's tsuji damping so that its damping is LIGGGHTS's at
    restitution e (bisection: alpha falls from 1.27 at 0 to 3e-4 at 1)."""
    target = liggghts_alpha(e)
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if tsuji_alpha(mid) > target else (lo, mid)
    return 0.5 * (lo + hi)


def tangential_damping_factor(youngs_modulus: float, poisson_ratio: float) -> float:
    """x_t = gamma_t / gamma_n = sqrt(4 G* / E*) of a contact of one material with itself."""
    e_star = contact.effective_youngs_modulus(youngs_modulus, poisson_ratio, youngs_modulus, poisson_ratio)
    g_star = contact.effective_shear_modulus(youngs_modulus, poisson_ratio, youngs_modulus, poisson_ratio)
    return math.sqrt(4.0 * g_star / e_star)


def _law(c) -> str:
    """pair_coeff / wall/gran arguments of a contact ([material] or [wall])."""
    x_t = tangential_damping_factor(c.youngs_modulus, c.poisson_ratio)
    e_l = tsuji_restitution(c.restitution)
    return (
        f"hertz/material {c.youngs_modulus:.10g} {e_l:.10g} {c.poisson_ratio:.10g} "
        f"tangential mindlin NULL {x_t:.10g} {c.friction:.10g} damping tsuji"
    )


def check_exportable(config: Config) -> None:
    """What a LAMMPS deck of this project cannot express: refused in one line."""
    if not config.periodic.enabled:
        raise ConfigError("periodic.enabled = false: export-lammps writes the periodic chute; allowed: true")
    m, w = config.material, config.wall
    if (m.youngs_modulus, m.poisson_ratio) != (w.youngs_modulus, w.poisson_ratio):
        raise ConfigError(
            f"wall.youngs_modulus = {w.youngs_modulus:g}, wall.poisson_ratio = {w.poisson_ratio:g}: LAMMPS's "
            f"wall/gran mixes the particles' E and nu with themselves; allowed: [material]'s "
            f"({m.youngs_modulus:g}, {m.poisson_ratio:g})"
        )
    if m.rolling_model != "none":
        raise ConfigError(
            f'material.rolling_model = "{m.rolling_model}": LAMMPS\'s rolling models are not '
            f'LIGGGHTS\'s; allowed: "none"'
        )


def write_data(path, config: Config, bed) -> Path:
    """data.periodic: the box, the bed's spheres (base first, type S + 1) and their velocities."""
    lo, hi, _ = periodic_bed.box(config)
    n_species = len(config.species)
    frozen = np.arange(len(bed)) < periodic_bed.n_base(config)
    types = np.where(frozen, n_species + 1, np.asarray(bed.species) + 1)
    lines = [
        "LAMMPS data file of a jaxchute periodic chute (jaxchute export-lammps)",
        "",
        f"{len(bed)} atoms",
        f"{n_species + 1} atom types",
        "",
        f"{lo[0]:.10g} {hi[0]:.10g} xlo xhi",
        f"{lo[1]:.10g} {hi[1]:.10g} ylo yhi",
        f"{lo[2]:.10g} {hi[2]:.10g} zlo zhi",
        "",
        "Atoms # sphere",
        "",
    ]
    density = config.material.density
    lines += [
        f"{i + 1} {t} {d:.10g} {density:.10g} {x:.12g} {y:.12g} {z:.12g}"
        for i, (t, d, (x, y, z)) in enumerate(zip(types, bed.diameter, bed.position))
    ]
    lines += ["", "Velocities", ""]
    lines += [f"{i + 1} {vx:.12g} {vy:.12g} {vz:.12g} 0 0 0" for i, (vx, vy, vz) in enumerate(bed.velocity)]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def write_deck(config: Config, bed, out_dir, n_steps: int, dump_every: int = 0) -> Path:
    """in.periodic and data.periodic in `out_dir` for `n_steps` steps of the bed `bed` (an Inflow:
    periodic_bed.inflow, continued, tiled); with `dump_every`, dump.periodic holds the flowing spheres'
    id, type, diameter, position and velocity every that many steps."""
    check_exportable(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_data(out / "data.periodic", config, bed)
    _, _, floor = periodic_bed.box(config)
    theta = math.radians(config.chute.angle_deg)
    n_species = len(config.species)
    skin = sizes.smallest(config.species) / 2  # as jaxchute's (domain.SKIN_PER_RADIUS)
    dump = (
        [
            f"dump flow flow custom {dump_every} dump.periodic id type diameter x y z vx vy vz",
            "dump_modify flow sort id format float %.12g",
        ]
        if dump_every
        else []
    )
    n_base = periodic_bed.n_base(config)
    deck = [
        f"# The periodic chute of jaxchute (export-lammps): {len(bed)} spheres, {n_base} of them the",
        f"# frozen base (type {n_species + 1}), at {config.chute.angle_deg:g} deg; x across the flow, y normal to the",
        "# floor, z along the flow, as jaxchute's frame. The law: see jaxchute/lammps.py.",
        "units si",
        "atom_style sphere",
        "atom_modify map array",
        "boundary p f p",
        "newton off",
        "comm_modify vel yes",
        "read_data data.periodic",
        f"neighbor {skin:.10g} bin",
        "neigh_modify delay 0",
        "pair_style granular",
        f"pair_coeff * * {_law(config.material)}",
        f"group base type {n_species + 1}",
        "group flow subtract all base",
        "fix freeze base freeze",
        "fix integrate flow nve/sphere",
        f"fix gravity flow gravity {chute.GRAVITY:g} vector 0 {-math.cos(theta):.15g} {math.sin(theta):.15g}",
        f"fix floor flow wall/gran granular {_law(config.wall)} yplane {floor:.10g} NULL",
        f"timestep {config.run.dt:.10g}",
        "thermo 1000",
        "thermo_modify lost ignore",
        *dump,
        f"run {int(n_steps)}",
    ]
    path = out / "in.periodic"
    path.write_text("\n".join(deck) + "\n")
    return path


def read_dump(path) -> list[dict]:
    """The frames of dump.periodic: per frame the step and (N,) id, type, diameter (m), (N, 3)
    position (m) and velocity (m/s)."""
    frames, lines = [], Path(path).read_text().splitlines()
    k = 0
    while k < len(lines):
        step = int(lines[k + 1])
        n = int(lines[k + 3])
        table = np.array([row.split() for row in lines[k + 9 : k + 9 + n]], float).reshape(n, 9)
        frames.append(
            {
                "step": step,
                "id": table[:, 0].astype(int),
                "type": table[:, 1].astype(int),
                "diameter": table[:, 2],
                "position": table[:, 3:6],
                "velocity": table[:, 6:9],
            }
        )
        k += 9 + n
    return frames


def loop_time(log_text: str) -> tuple[float, int, int]:
    """(seconds, steps, atoms) of the last `Loop time of S on P procs for N steps with M atoms`."""
    rows = [line.split() for line in log_text.splitlines() if line.startswith("Loop time of")]
    if not rows:
        raise ValueError("no 'Loop time of' line in the LAMMPS log")
    row = rows[-1]
    return float(row[3]), int(row[8]), int(row[11])
