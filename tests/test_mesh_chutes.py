"""The packaged mesh chutes (configs/rectangular.toml, configs/v_chute.toml; issue 26, part 3):
their STL files are what experiments/tools/make_chute_stl.py writes, each config loads and builds
with its insertion face clear of the facets (and a face lowered into the walls is refused), and
one sphere feels the walls where the geometry puts them: rolling down the rectangle's floor and
along its side wall at 5/7 g sin(theta), and down the V's groove, where it touches both planes
and rolls on a lever arm of R / sqrt(2), at 5/9 g sin(theta)."""

import dataclasses
import importlib
import math
from pathlib import Path

import numpy as np
import pytest

import jaxchute
from jaxchute import chute, validation
from jaxchute.config import ConfigError, config_to_toml, load_config, replace
from jaxchute.model import build

jaxchute.configure()  # float64, as validation.incline

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
RECT, V = CONFIGS / "rectangular.toml", CONFIGS / "v_chute.toml"
R = validation.RADIUS
THETA = 30.0
T_END, DT = 0.03, 1e-5


@pytest.fixture
def script(monkeypatch):
    """experiments/tools/make_chute_stl.py, imported as its scripts run: from the repository root."""
    monkeypatch.syspath_prepend(str(ROOT))
    return importlib.import_module("experiments.tools.make_chute_stl")


def test_the_committed_meshes_are_what_the_script_writes(tmp_path, script):
    assert script.main(["--out", str(tmp_path)]) == 0
    for path in sorted(tmp_path.glob("*.stl")):
        assert path.read_bytes() == (CONFIGS / "meshes" / path.name).read_bytes(), path.name


@pytest.mark.parametrize(
    "path, facets, lower, upper",
    [
        (RECT, (156, 2), (-0.025, -0.025, 0.0), (0.025, 0.045, 1.3)),
        (V, (104, 1), (-0.085, -0.035, 0.0), (0.085, 0.05, 1.3)),
    ],
)
def test_each_mesh_config_loads_and_builds_with_a_clear_face(path, facets, lower, upper, script):
    cfg = load_config(path)
    assert cfg.chute.walls == "mesh" and all(Path(m).is_file() for m in cfg.chute.mesh)
    model = build(cfg)
    m = model.domain.mesh.mesh
    assert m.counts == facets and model.domain.rim_radius == math.inf
    lo, hi = m.bounds()
    np.testing.assert_allclose(lo, lower, atol=1e-8)
    np.testing.assert_allclose(hi, upper, atol=1e-8)
    assert hi[2] == pytest.approx(cfg.chute.length)  # the walls end at the exit plane
    # every triangle LIGGGHTS-friendly: no angle below 20 degrees
    assert script.smallest_angle_deg(m.triangles) > 20.0


@pytest.mark.parametrize("path, face_y", [(RECT, [-0.030, 0.030]), (V, [-0.020, 0.030])])
def test_a_face_lowered_into_the_walls_is_refused(path, face_y):
    # the rectangle's floor is at y = -0.025; the V's planes at x = 0.021 are at y = -0.014
    with pytest.raises(ConfigError, match="cuts the insertion face"):
        build(load_config(path, [f"insertion.face_y={face_y}"]))


def _sphere_model(path):
    """validation.incline's one sphere (R = 1.5 mm, friction 0.3) on the walls of `path`."""
    base = validation._config(1, DT, 0.9, 0.3, "float64")
    return build(dataclasses.replace(base, chute=load_config(path).chute))


def _acceleration(model, position, gravity):
    """The sphere's acceleration down the chute (least-squares slope of v_z after the first
    quarter of the run, as validation.incline's) and its largest move across and up (m)."""
    x, v, _, _ = validation._trajectory(
        model, validation._inflow([position], [[0.0, 0.0, 0.0]]), gravity, int(round(T_END / DT))
    )
    t = DT * np.arange(1, len(v) + 1)
    late = t > T_END / 4
    # without its wall it would fall g t^2 / 2 = 4 mm in the run's 0.03 s
    return np.polyfit(t[late], v[late, 0, 2], 1)[0], np.max(np.abs(x[:, 0, :2] - np.asarray(position)[:2]))


def test_a_sphere_rolls_on_the_rectangular_floor_and_along_its_side_wall():
    model = _sphere_model(RECT)
    g, theta = chute.GRAVITY, math.radians(THETA)
    rolling = 5 / 7 * g * math.sin(theta)
    # on the floor y = -0.025, gravity as the chute's (0, -cos, sin)
    a, moved = _acceleration(model, [0.0, -0.025 + R, 0.3], [0.0, -g * math.cos(theta), g * math.sin(theta)])
    assert a == pytest.approx(rolling, rel=1e-2)
    assert moved < 1e-4  # held by the floor: no fall, no drift across
    # against the side wall x = -0.025, gravity turned onto it (no floor under the sphere)
    a, moved = _acceleration(model, [-0.025 + R, 0.0, 0.3], [-g * math.cos(theta), 0.0, g * math.sin(theta)])
    assert a == pytest.approx(rolling, rel=1e-2)
    assert moved < 1e-4


def test_a_sphere_rolls_down_the_v_groove_on_both_planes():
    model = _sphere_model(V)
    g, theta = chute.GRAVITY, math.radians(THETA)
    # resting in the groove (bottom line x = 0, y = -0.035), touching both 45-degree planes:
    # I = 2/5 m R^2 about a lever arm R / sqrt(2) gives a = g sin / (1 + 4/5); it rolls where
    # 4/9 tan(theta) <= 2 mu cos(45) (theta <= 43.7 degrees at mu = 0.3)
    gravity = [0.0, -g * math.cos(theta), g * math.sin(theta)]
    a, moved = _acceleration(model, [0.0, -0.035 + R * math.sqrt(2), 0.3], gravity)
    assert a == pytest.approx(5 / 9 * g * math.sin(theta), rel=1e-2)
    assert a < 0.9 * 5 / 7 * g * math.sin(theta)  # not the flat floor's rolling
    assert moved < 1e-4


@pytest.mark.parametrize("own_mesh, slides", [("rectangular_walls.stl", True), ("rectangular_end.stl", False)])
def test_a_mesh_of_its_own_material_takes_its_friction_and_the_others_the_walls(own_mesh, slides):
    """[[mesh_material]] friction = 0.05 on the rectangle's floor and sides: the sphere slides,
    a = g (sin - mu cos) (sliding where tan(theta) > 7/2 mu); on its end wall only: the floor
    keeps [wall]'s 0.3 and the sphere rolls, a = 5/7 g sin. Tolerance 1e-2 as validation.py's
    against theory."""
    base = _sphere_model(RECT).case
    config = replace(base, mesh_material=[{"file": str(CONFIGS / "meshes" / own_mesh), "friction": 0.05}])
    assert config.mesh_material[0].restitution == config.wall.restitution  # the keys left out: [wall]'s
    g, theta = chute.GRAVITY, math.radians(THETA)
    a, moved = _acceleration(build(config), [0.0, -0.025 + R, 0.3], [0.0, -g * math.cos(theta), g * math.sin(theta)])
    expected = g * (math.sin(theta) - 0.05 * math.cos(theta)) if slides else 5 / 7 * g * math.sin(theta)
    assert a == pytest.approx(expected, rel=1e-2)
    assert moved < 1e-4


def test_mesh_materials_name_a_mesh_of_the_chute_once(tmp_path):
    walls, end = (str(CONFIGS / "meshes" / f"rectangular_{p}.stl") for p in ("walls", "end"))
    base = load_config(RECT)
    with pytest.raises(ConfigError, match=r"mesh_material.0.file = .* is not one of chute.mesh"):
        replace(base, mesh_material=[{"file": str(tmp_path / "other.stl")}])
    with pytest.raises(ConfigError, match=r"mesh_material.1.file = .* repeats mesh_material.0.file"):
        replace(base, mesh_material=[{"file": walls}, {"file": walls, "friction": 0.1}])
    with pytest.raises(ConfigError, match=r"unknown key mesh_material.0.density"):
        replace(base, mesh_material=[{"file": end, "density": 1.0}])
    with pytest.raises(ConfigError, match=r"mesh_material.0.friction = -1"):
        replace(base, mesh_material=[{"file": end, "friction": -1}])
    on_the_command_line = load_config(RECT, [f'mesh_material.0.file="{end}"', "mesh_material.0.friction=0.1"])
    own = replace(base, mesh_material=[{"file": end, "friction": 0.1}])
    assert on_the_command_line == own
    (tmp_path / "own.toml").write_text(config_to_toml(own))
    assert "[[mesh_material]]" in config_to_toml(own) and load_config(tmp_path / "own.toml") == own
