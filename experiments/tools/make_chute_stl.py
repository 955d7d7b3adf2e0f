#!/usr/bin/env python3
"""The STL meshes of two chutes beside the study's half-pipe (issue 26, part 3).

    python -m experiments.tools.make_chute_stl [--out configs/meshes] [--segment 0.05]

writes, in the chute frame (x across, y up, z downstream; metres), as ASCII STL:

  rectangular_walls.stl  a flat floor at y = -0.025 between x = -0.025 and 0.025 (50 mm wide)
                         and two vertical side walls at x = +-0.025 up to y = 0.045, from z = 0
                         to the exit z = 1.3;
  rectangular_end.stl    its closed top end: the rectangle x in [-0.025, 0.025],
                         y in [-0.025, 0.045] in the plane z = 0;
  v_walls.stl            a V of 90 degrees' opening: the planes y = -0.035 + abs(x), each at
                         45 degrees, meeting in the line x = 0, y = -0.035, up to y = 0.05
                         (abs(x) <= 0.085), from z = 0 to 1.3;
  v_end.stl              its closed end: the triangle of that cross-section in the plane z = 0.

configs/rectangular.toml and configs/v_chute.toml use them (paths relative to the config). The
V's bottom is at y = -0.035, 10 mm below the half-pipe's and the rectangle's floor, so that the
paper's insertion face (x in [-0.021, 0.021], y in [-0.010, 0.030] at z = 0.3) stays clear of its
walls: its lower corners are 2.8 mm from the planes, more than the largest radius (1.5 mm); with
the bottom at -0.025 a 90-degree V would cut that face.

Along z each wall is cut into strips of `--segment` (0.05 m; 26 along the 1.3 m chute), each
strip a rectangle split by one diagonal, so every triangle is conforming with its neighbours
(shared edges end to end, the end wall's edges are the walls' edges at z = 0) and its smallest
angle is at least 35 degrees (rectangle) or 22 degrees (V): LIGGGHTS 3.8's mesh/surface warns
below 0.5 degrees and refuses very thin triangles. The files are committed (small); rerun this
script to regenerate them (the output is deterministic).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from experiments.common import ROOT
from jaxchute.mesh import write_stl

LENGTH = 1.3  # m, the paper's chute; the exit is the plane z = LENGTH
RECT_HALF_WIDTH = 0.025  # m
RECT_FLOOR = -0.025  # m, as the half-pipe's lowest point
RECT_TOP = 0.045  # m, 15 mm above the insertion face's top (y = 0.030)
V_BOTTOM = -0.035  # m
V_TOP = 0.05  # m
SEGMENT = 0.05  # m, strip length along z


def strips(a, b, length: float = LENGTH, segment: float = SEGMENT) -> np.ndarray:
    """The band swept by the cross-section segment a -> b ((x, y) points) from z = 0 to
    `length`, as 2 triangles per strip of at most `segment` along z: (2 n, 3, 3)."""
    n = max(1, math.ceil(length / segment - 1e-9))
    z = np.linspace(0.0, length, n + 1)
    (ax, ay), (bx, by) = a, b
    tris = []
    for z0, z1 in zip(z[:-1], z[1:]):
        p00, p01 = (ax, ay, z0), (ax, ay, z1)
        p10, p11 = (bx, by, z0), (bx, by, z1)
        tris += [(p00, p10, p11), (p00, p11, p01)]
    return np.asarray(tris, dtype=np.float64)


def rectangular(segment: float = SEGMENT) -> dict[str, np.ndarray]:
    w, f, t = RECT_HALF_WIDTH, RECT_FLOOR, RECT_TOP
    walls = np.concatenate(
        [
            strips((-w, f), (w, f), segment=segment),  # floor
            strips((-w, t), (-w, f), segment=segment),  # side wall x = -w
            strips((w, f), (w, t), segment=segment),  # side wall x = +w
        ]
    )
    end = np.array([[(-w, f, 0), (w, f, 0), (w, t, 0)], [(-w, f, 0), (w, t, 0), (-w, t, 0)]], dtype=np.float64)
    return {"rectangular_walls": walls, "rectangular_end": end}


def v_chute(segment: float = SEGMENT) -> dict[str, np.ndarray]:
    b, t = V_BOTTOM, V_TOP
    h = t - b  # the half-width at the top: 45-degree planes
    walls = np.concatenate([strips((-h, t), (0.0, b), segment=segment), strips((0.0, b), (h, t), segment=segment)])
    end = np.array([[(0.0, b, 0), (h, t, 0), (-h, t, 0)]], dtype=np.float64)
    return {"v_walls": walls, "v_end": end}


def smallest_angle_deg(triangles: np.ndarray) -> float:
    """The smallest interior angle over all triangles (degrees)."""
    worst = 180.0
    for k in range(3):
        u = triangles[:, (k + 1) % 3] - triangles[:, k]
        v = triangles[:, (k + 2) % 3] - triangles[:, k]
        cos = np.sum(u * v, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
        worst = min(worst, float(np.degrees(np.arccos(np.clip(cos, -1, 1))).min()))
    return worst


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "configs" / "meshes"), help="output folder")
    p.add_argument("--segment", type=float, default=SEGMENT, help="strip length along z (m)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, triangles in {**rectangular(args.segment), **v_chute(args.segment)}.items():
        path = out / f"{name}.stl"
        write_stl(path, triangles, name, ascii=True)
        lo, hi = triangles.reshape(-1, 3).min(axis=0), triangles.reshape(-1, 3).max(axis=0)
        print(
            f"{path}: {len(triangles)} facets, bounds {np.round(lo, 4).tolist()} .. {np.round(hi, 4).tolist()} m, "
            f"smallest angle {smallest_angle_deg(triangles):.1f} deg"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
