#!/usr/bin/env python3
"""The STL meshes of a rotating drum and a conical hopper (issue 27), in the domain's frame
(metres; the axis along z for both).

    python -m experiments.tools.make_vessel_stl [--out configs/meshes] [--segments 48] [--drum-caps fan]

writes, as ASCII STL:

  drum_shell.stl  the cylinder x^2 + y^2 = radius^2 from z = 0 to z = depth, `segments` flat
                  strips around (each a rectangle split by one diagonal);
  drum_ends.stl   its two end caps z = 0 and z = depth, each a fan of `segments` triangles
                  from the axis, whose outer edges are the shell's edges (conforming); with
                  --drum-caps rings, each cap in rings of S, S/2, ... vertices (ringed_cap: no
                  vertex where 48 triangles meet, the fan's centre, whose candidate facets set
                  the mesh contacts' room per bead: docs/measurements.md, the 10^4-bead drum).

  hopper_walls.stl  a bin of radius 30 mm from z = 0 (closed by a cap) to z = 60 mm, then a cone
                    of half-angle 30 degrees (from the axis) down to the orifice of radius 10 mm
                    (D0 = 20 mm, 6.7 large beads) at z = 94.6 mm; gravity along +z;
  hopper_plug.stl   the disc closing the orifice (removed at a time: configs/hopper.toml).

Each polygon is inscribed: its flats lie radius (1 - cos(pi / segments)) inside the circle
(0.2 % of the radius at 48). configs/drum.toml turns the drum about the z axis. The output is
deterministic; rerun to regenerate the committed files.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from jaxchute.mesh import write_stl


def drum(radius: float, depth: float, segments: int, caps: str = "fan") -> tuple[np.ndarray, np.ndarray]:
    """(shell (2 S, 3, 3), ends (., 3, 3)) m: the cylinder's strips and its two caps, each a fan
    of S triangles from the axis (`caps` "fan") or `ringed_cap`'s rings ("rings")."""
    if caps not in ("fan", "rings"):
        raise ValueError(f"caps = {caps!r}; allowed: 'fan' or 'rings'")
    angle = 2 * np.pi * np.arange(segments + 1) / segments
    rim = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    rim[-1] = rim[0]  # the polygon closes on its first vertex exactly
    shell, ends = [], []
    for k in range(segments):
        (x0, y0), (x1, y1) = rim[k], rim[k + 1]
        a, b, c, d = [x0, y0, 0.0], [x1, y1, 0.0], [x1, y1, depth], [x0, y0, depth]
        shell += [[a, b, c], [a, c, d]]
        if caps == "fan":
            ends += [[[0.0, 0.0, 0.0], b, a], [[0.0, 0.0, depth], d, c]]
    if caps == "rings":
        far = ringed_cap(radius, depth, segments)
        near = ringed_cap(radius, 0.0, segments)[:, ::-1]  # the cap at z = 0 faces -z
        ends = np.concatenate([near, far])
    return np.array(shell), np.array(ends)


def ringed_cap(radius: float, z: float, segments: int) -> np.ndarray:
    """The disc of `radius` at height z (normal +z) whose rim is the S-gon of the drum's shell,
    in rings: S vertices at the rim, S/2 at half the radius, and so on while the count is even
    and above 6, the innermost ring a fan from the axis. Each band joins a ring of n vertices
    to one of 2n (three triangles per inner edge): no vertex is shared by more than 7 triangles
    (the fan's centre by as many as the innermost ring's vertices), where a fan of S has S."""
    counts = [segments]
    while counts[-1] % 2 == 0 and counts[-1] > 6:
        counts.append(counts[-1] // 2)
    rings = [_ring(radius / 2**j, z, n) for j, n in enumerate(counts)]
    centre = np.array([0.0, 0.0, z])
    inner = rings[-1]
    out = [[centre, inner[i], inner[i + 1]] for i in range(counts[-1])]
    for outer, ring in zip(rings[:-1], rings[1:]):
        for i in range(len(ring) - 1):
            out += [
                [ring[i], outer[2 * i], outer[2 * i + 1]],
                [ring[i], outer[2 * i + 1], ring[i + 1]],
                [ring[i + 1], outer[2 * i + 1], outer[2 * i + 2]],
            ]
    return np.array(out)


def _ring(radius: float, z: float, segments: int) -> np.ndarray:
    angle = 2 * np.pi * np.arange(segments + 1) / segments
    ring = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.full(segments + 1, z)], axis=1)
    ring[-1] = ring[0]
    return ring


def _band(lower: np.ndarray, upper: np.ndarray) -> list:
    """The strips between two rings of vertices (each a quadrilateral split by one diagonal)."""
    out = []
    for k in range(len(lower) - 1):
        a, b, c, d = lower[k], lower[k + 1], upper[k + 1], upper[k]
        out += [[a, b, c], [a, c, d]]
    return out


def _disc(ring: np.ndarray) -> list:
    centre = np.array([0.0, 0.0, ring[0, 2]])
    return [[centre, ring[k + 1], ring[k]] for k in range(len(ring) - 1)]


def hopper(
    bin_radius: float = 0.03,
    bin_height: float = 0.06,
    orifice_radius: float = 0.01,
    half_angle_deg: float = 30.0,
    segments: int = 48,
) -> tuple[np.ndarray, np.ndarray]:
    """(walls, plug) m: the cap, bin and cone of a hopper along +z, and the orifice's disc."""
    cone = (bin_radius - orifice_radius) / np.tan(np.radians(half_angle_deg))
    top, shoulder = _ring(bin_radius, 0.0, segments), _ring(bin_radius, bin_height, segments)
    orifice = _ring(orifice_radius, bin_height + cone, segments)
    walls = _disc(top) + _band(top, shoulder) + _band(shoulder, orifice)
    return np.array(walls), np.array(_disc(orifice))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="configs/meshes")
    p.add_argument("--radius", type=float, default=0.025)
    p.add_argument("--depth", type=float, default=0.02)
    p.add_argument("--segments", type=int, default=48)
    p.add_argument("--drum-caps", choices=("fan", "rings"), default="fan", help="the drum's end caps (ringed_cap)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shell, ends = drum(args.radius, args.depth, args.segments, args.drum_caps)
    write_stl(out / "drum_shell.stl", shell, name="drum_shell")
    write_stl(out / "drum_ends.stl", ends, name="drum_ends")
    walls, plug = hopper(segments=args.segments)
    write_stl(out / "hopper_walls.stl", walls, name="hopper_walls")
    write_stl(out / "hopper_plug.stl", plug, name="hopper_plug")
    for name, t in (("drum_shell", shell), ("drum_ends", ends), ("hopper_walls", walls), ("hopper_plug", plug)):
        print(f"{out / name}.stl: {len(t)} facets")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
