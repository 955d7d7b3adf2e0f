"""experiments/tools/make_vessel_stl.py: the committed drum and hopper meshes are what it writes,
and the drum's ringed end caps (`--drum-caps rings`) close the shell's rim as the fans do."""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def script(monkeypatch):
    """experiments/tools/make_vessel_stl.py, imported as its scripts run: from the repository root."""
    monkeypatch.syspath_prepend(str(ROOT))
    return importlib.import_module("experiments.tools.make_vessel_stl")


def test_the_committed_meshes_are_what_the_script_writes(tmp_path, script, capsys):
    assert script.main(["--out", str(tmp_path)]) == 0
    for name in ("drum_shell", "drum_ends", "hopper_walls", "hopper_plug"):
        assert (tmp_path / f"{name}.stl").read_bytes() == (ROOT / "configs" / "meshes" / f"{name}.stl").read_bytes()


def _normals(triangles):
    return np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])


def test_ringed_caps_close_the_rim_with_no_crowded_vertex(script):
    """Each ringed cap covers the rim's 48-gon (its area), faces out of the drum (-z at z = 0,
    +z at the far end) as the fan does, uses the shell's rim vertices as its outer edge, and no
    vertex is shared by more than 7 of its triangles (the fan's centre: 48), none thinner than 10
    degrees."""
    radius, depth, segments = 0.05, 0.04, 48
    shell, fan = script.drum(radius, depth, segments)
    shell_r, rings = script.drum(radius, depth, segments, "rings")
    assert np.array_equal(shell, shell_r)
    polygon = 0.5 * segments * radius**2 * np.sin(2 * np.pi / segments)
    rim = {tuple(np.round(v, 12)) for v in shell.reshape(-1, 3)}
    for z, sign in ((0.0, -1.0), (depth, 1.0)):
        cap, fan_cap = (t[np.all(np.isclose(t[:, :, 2], z), axis=1)] for t in (rings, fan))
        n = _normals(cap)
        assert np.all(np.sign(n[:, 2]) == sign) and np.all(np.sign(_normals(fan_cap)[:, 2]) == sign)
        assert 0.5 * np.sum(np.abs(n[:, 2])) == pytest.approx(polygon, rel=1e-12)
        vertices, count = np.unique(np.round(cap.reshape(-1, 3), 12), axis=0, return_counts=True)
        outer = {tuple(v) for v in vertices if np.hypot(v[0], v[1]) > 0.99 * radius}
        assert outer == {v for v in rim if v[2] == z} and count.max() == 7
        edges = [np.linalg.norm(cap[:, (k + 1) % 3] - cap[:, k], axis=1) for k in range(3)]
        for k in range(3):  # the angle at each corner, from the side lengths
            a, b, c = edges[k], edges[(k + 2) % 3], edges[(k + 1) % 3]
            assert np.all(np.degrees(np.arccos((a**2 + b**2 - c**2) / (2 * a * b))) > 10.0)
    with pytest.raises(ValueError, match="caps"):
        script.drum(radius, depth, segments, "spiral")
