#!/usr/bin/env python3
"""The STL meshes of a rotating drum (issue 27), in the domain's frame (x, y across the axis,
y up; z along the axis; metres).

    python -m experiments.tools.make_vessel_stl [--out configs/meshes] [--radius 0.025] [--depth 0.02] [--segments 48]

writes, as ASCII STL:

  drum_shell.stl  the cylinder x^2 + y^2 = radius^2 from z = 0 to z = depth, `segments` flat
                  strips around (each a rectangle split by one diagonal);
  drum_ends.stl   its two end caps z = 0 and z = depth, each a fan of `segments` triangles
                  from the axis, whose outer edges are the shell's edges (conforming).

The polygon is inscribed: its flats lie radius (1 - cos(pi / segments)) inside the circle
(0.05 % of the radius at 48). configs/drum.toml turns both about the z axis. The output is
deterministic; rerun to regenerate the committed files.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from jaxchute.mesh import write_stl


def drum(radius: float, depth: float, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """(shell (2 S, 3, 3), ends (2 S, 3, 3)) m: the cylinder's strips and its two caps."""
    angle = 2 * np.pi * np.arange(segments + 1) / segments
    rim = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    rim[-1] = rim[0]  # the polygon closes on its first vertex exactly
    shell, ends = [], []
    for k in range(segments):
        (x0, y0), (x1, y1) = rim[k], rim[k + 1]
        a, b, c, d = [x0, y0, 0.0], [x1, y1, 0.0], [x1, y1, depth], [x0, y0, depth]
        shell += [[a, b, c], [a, c, d]]
        ends += [[[0.0, 0.0, 0.0], b, a], [[0.0, 0.0, depth], d, c]]
    return np.array(shell), np.array(ends)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="configs/meshes")
    p.add_argument("--radius", type=float, default=0.025)
    p.add_argument("--depth", type=float, default=0.02)
    p.add_argument("--segments", type=int, default=48)
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shell, ends = drum(args.radius, args.depth, args.segments)
    write_stl(out / "drum_shell.stl", shell, name="drum_shell")
    write_stl(out / "drum_ends.stl", ends, name="drum_ends")
    print(f"{out / 'drum_shell.stl'}: {len(shell)} facets; {out / 'drum_ends.stl'}: {len(ends)} facets")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
