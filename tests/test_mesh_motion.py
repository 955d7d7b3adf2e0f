"""Moving meshes, meshes removed at a time, gravity as a vector and the outlet plane
(jaxchute/mesh.py `Motion`, config [[mesh_motion]], [gravity], [outlet]), against theory.

A sphere set down on a plate that slides under it (a belt, or a turntable) is dragged by
sliding friction until it rolls without slipping on the plate: its angular momentum about the
contact point is conserved, so it ends at 2/7 of the plate's speed (v = mu g t and
omega r = (5/2) mu g t meet the plate's u at t* = 2 u / (7 mu g)). Runs in float64.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxchute import contact, mesh, validation
from jaxchute.config import ConfigError, MeshMotion, load_config
from jaxchute.model import build, case_inputs

R = validation.RADIUS
FLOOR = -0.02  # m: the plate's height, clear of the insertion face (y >= -0.01 at z = 0.3)
G = 9.81
MU = 0.3


def _plate(path, half=0.05, z=(0.35, 0.9), y=FLOOR):
    """Two triangles of the plate y = `y` over |x| <= half, z in `z` (m)."""
    a, b, c, d = ([-half, y, z[0]], [half, y, z[0]], [half, y, z[1]], [-half, y, z[1]])
    mesh.write_stl(path, np.array([[a, b, c], [a, c, d]], float))
    return str(path)


def _model(plate, **motion):
    base = validation._config(1, 1e-5, 0.5, MU, "float64")
    cfg = dataclasses.replace(
        base,
        chute=dataclasses.replace(base.chute, walls="mesh", mesh=(plate,)),
        mesh_motion=(MeshMotion(file=plate, **motion),) if motion else (),
        run=dataclasses.replace(base.run, t_end=0.2),
    )
    return build(cfg)


def _run(model, position, n_steps, gravity=(0.0, -G, 0.0)):
    """Positions and velocities after every step (n_steps, 3) of one sphere released at rest."""
    x, v, _, _ = validation._trajectory(model, validation._inflow([position], [[0.0, 0.0, 0.0]]), gravity, n_steps)
    return x[:, 0], v[:, 0]


def _resting(x0=0.0, z0=0.5):
    """A sphere resting on the plate: its static Hertz overlap below it (m), from mg = k d^1.5."""
    e_star = contact.effective_youngs_modulus(5e6, 0.45, 5e6, 0.45)  # the wall of the sphere's material
    mass = 2500.0 * 4 / 3 * math.pi * R**3
    overlap = (3 * mass * G / (4 * e_star * math.sqrt(R))) ** (2 / 3)
    return [x0, FLOOR + R - overlap, z0]


def test_a_sphere_on_a_belt_ends_at_two_sevenths_of_its_speed(tmp_path):
    """The belt at u = 0.2 m/s along z: slipping ends at t* = 2u/(7 mu g) = 19.4 ms; from then
    on the sphere rolls at 2u/7. Tolerance 1 %: the elastic tangential spring leaves the speed
    oscillating about 2u/7 by well under that once it sticks (measured over the last 10 ms),
    and the lever r - overlap/2 differs from r by 1e-5 of it."""
    u = 0.2
    model = _model(_plate(tmp_path / "belt.stl"), velocity=(0.0, 0.0, u))
    dt = model.dt
    t_star = 2 * u / (7 * MU * G)
    x, v = _run(model, _resting(), int(round((t_star + 0.02) / dt)))
    late = v[-int(0.01 / dt) :, 2]
    assert np.mean(late) == pytest.approx(2 * u / 7, rel=1e-2)
    early = v[int(0.25 * t_star / dt), 2]  # still slipping: v = mu g t, to 5 % (the overlap's first steps)
    assert early == pytest.approx(MU * G * 0.25 * t_star, rel=5e-2)
    assert np.max(np.abs(v[:, 0])) < 1e-9  # nothing across the belt


def test_a_sphere_on_a_turntable_is_dragged_along_the_surface_under_it(tmp_path):
    """The plate turns at 30 rpm about the vertical axis through (0, FLOOR, 0.5); a sphere at
    rho = 3 cm from it sees the surface move at u = Omega rho along -z (Omega y x rho x). The
    plate turns 0.03 rad while it slips (t* = 3 ms): it ends at 2/7 of u along -z, to 2 %
    (the direction of the surface's velocity turns by that 0.03 rad and the sphere drifts
    0.1 mm in rho while it slips)."""
    omega = 2 * math.pi * 30 / 60
    rho = 0.03
    model = _model(_plate(tmp_path / "turntable.stl"), rpm=30.0, axis=(0.0, 1.0, 0.0), point=(0.0, FLOOR, 0.5))
    u = omega * rho
    t_star = 2 * u / (7 * MU * G)
    x, v = _run(model, _resting(x0=rho), int(round(3 * t_star / model.dt)))
    assert -v[-1, 2] == pytest.approx(2 * u / 7, rel=2e-2)
    assert abs(x[-1, 1] - x[0, 1]) < 1e-6  # it stays on the plate's surface


def test_a_plate_still_before_its_start(tmp_path):
    """Before `start` the belt is still: a resting sphere stays at rest (to 1e-6 m/s, the
    settling of its overlap)."""
    model = _model(_plate(tmp_path / "belt.stl"), velocity=(0.0, 0.0, 0.2), start=0.05)
    _, v = _run(model, _resting(), 2000)
    assert np.max(np.abs(v[:, 2])) < 1e-6


def test_a_plug_removed_at_its_time_lets_the_sphere_fall_freely(tmp_path):
    """The plate is removed at 10 ms: the sphere rests on it until then and falls freely
    after, v_y = -g (t - 10 ms) to 1e-6 relative (the step's own rounding: velocity Verlet is
    exact for a constant force)."""
    model = _model(_plate(tmp_path / "plug.stl"), remove_at=0.01)
    dt = model.dt
    x, v = _run(model, _resting(), 3000)
    t = dt * np.arange(1, 3001)
    before = t < 0.0099
    assert np.max(np.abs(v[before, 1])) < 1e-3  # resting (its overlap settles)
    after = t > 0.0101
    np.testing.assert_allclose(v[after, 1], -G * (t[after] - 0.01), rtol=0, atol=G * dt * 1.01)


def test_the_swept_bounds_hold_a_turning_mesh(tmp_path):
    """A mesh turning about an axis stays inside its swept box at every angle."""
    plate = mesh.load_meshes([_plate(tmp_path / "p.stl")])
    motion = mesh.Motion.of(MeshMotion(file="p", rpm=60.0, axis=(1.0, 1.0, 0.0), point=(0.0, 0.0, 0.3)))
    wall = mesh.MeshWall.of(plate, 0.002, [motion], duration=2.0)
    lo, hi = wall.bounds()
    for t in np.linspace(0.0, 1.0, 37):
        rotation, centre = motion.placement(t, jnp.float64)
        moved = (plate.triangles.reshape(-1, 3) - motion.point) @ np.asarray(rotation).T + np.asarray(centre)
        assert np.all(moved >= lo - 1e-12) and np.all(moved <= hi + 1e-12)


def test_rest_positions_carry_a_point_with_the_mesh(tmp_path):
    """A point fixed to a turning and sliding mesh keeps its rest position; the wall's velocity
    there is the time derivative of its place (central difference, 1e-7 relative)."""
    plate = mesh.load_meshes([_plate(tmp_path / "p.stl")])
    m = MeshMotion(file="p", rpm=45.0, axis=(0.0, 1.0, 0.2), point=(0.01, FLOOR, 0.5), velocity=(0.1, 0.0, 0.3))
    motion = mesh.Motion.of(m)
    wall = mesh.MeshWall.of(plate, 0.002, [motion], duration=1.0)
    x0 = np.array([0.02, FLOOR, 0.55])

    def place(t):
        rotation, centre = motion.placement(t, jnp.float64)
        return np.asarray(rotation) @ (x0 - motion.point) + np.asarray(centre)

    t, h = 0.37, 1e-6
    rest = mesh.rest_positions(wall, jnp.asarray(place(t))[None], t)
    np.testing.assert_allclose(np.asarray(rest)[0, 0], x0, atol=1e-14)
    omega, velocity = motion.rates(t, jnp.float64)
    expected = np.cross(np.asarray(omega), place(t) - np.asarray(motion.placement(t, jnp.float64)[1])) + np.asarray(
        velocity
    )
    np.testing.assert_allclose((place(t + h) - place(t - h)) / (2 * h), expected, rtol=1e-7)


def test_gravity_as_a_vector_replaces_the_angle(tmp_path):
    cfg = load_config("configs/small.toml", ["gravity.vector=[0.0, -9.81, 0.0]"])
    g = np.asarray(case_inputs(build(cfg), 30.0).gravity)
    np.testing.assert_array_equal(g, np.array([0.0, -9.81, 0.0], g.dtype))
    with pytest.raises(ConfigError, match=r"gravity.vector .* non-zero length"):
        load_config("configs/small.toml", ["gravity.vector=[0.0, 0.0, 0.0]"])
    with pytest.raises(ConfigError, match=r"gravity.vector"):
        load_config("configs/small.toml", ["gravity.vector=[0.0, 9.81]"])


def test_an_outlet_plane_records_where_and_when_particles_cross_it(tmp_path):
    """The plate is removed at 10 ms and the sphere falls through the outlet y = FLOOR - 0.02
    (normal -y): its exit time is 10 ms plus the free fall's sqrt(2 h / g) (to a step), and its
    exit position lies on the plane (to rounding)."""
    plate = _plate(tmp_path / "plug.stl")
    drop = 0.02
    base = validation._config(1, 1e-5, 0.5, MU, "float64")
    cfg = dataclasses.replace(
        base,
        chute=dataclasses.replace(base.chute, walls="mesh", mesh=(plate,)),
        mesh_motion=(MeshMotion(file=plate, remove_at=0.01),),
        run=dataclasses.replace(base.run, t_end=0.2),
        gravity=dataclasses.replace(base.gravity, vector=(0.0, -G, 0.0)),
        outlet=dataclasses.replace(base.outlet, point=(0.0, FLOOR - drop, 0.0), normal=(0.0, -1.0, 0.0)),
    )
    from jaxchute import driver

    model = build(cfg)
    start = _resting()
    inflow = validation._inflow([start], [[0.0, 0.0, 0.0]])
    (run,), _ = driver.run(model, [driver.Case(case_inputs(model, 0.0), inflow)], last_step=int(0.2 / model.dt))
    fall = start[1] - (FLOOR - drop)
    assert float(run.state.exit_time[0]) == pytest.approx(0.01 + math.sqrt(2 * fall / G), abs=2 * model.dt)
    np.testing.assert_allclose(float(run.state.exit_position[0, 1]), FLOOR - drop, atol=1e-12)


@pytest.mark.parametrize(
    "sets, words",
    [
        (['mesh_motion=[{file = "nowhere.stl"}]'], "is not one of chute.mesh"),
        (['mesh_motion.0.file="meshes/rectangular_walls.stl"', "mesh_motion.0.axis=[0, 0, 0]"], "non-zero length"),
        (['mesh_motion.0.file="meshes/rectangular_walls.stl"', "mesh_motion.0.start=-1"], "mesh_motion.0.start"),
        (["outlet.point=[0, 0, 1]"], "outlet.point"),
    ],
)
def test_bad_motion_and_outlet_keys_are_one_line(sets, words):
    import os

    here = os.getcwd()
    os.chdir("configs")
    try:
        with pytest.raises(ConfigError, match=words):
            load_config("rectangular.toml", sets)
    finally:
        os.chdir(here)


def test_a_sphere_in_a_turning_drum_stays_inside_it():
    """configs/drum.toml's drum (48 facets around, 25 mm) at 120 rpm with one sphere set at its
    bottom: friction drags it up the turning wall and it rocks about the bottom, never leaving
    the wall's surface: its distance from the axis stays R cos(pi/48) - r (the flats' inscribed
    radius) within 0.1 mm (the polygon's corners bulge 0.05 mm; the Hertz overlap is 1e-5 m)."""
    shell, ends = (str(Path("configs/meshes") / f) for f in ("drum_shell.stl", "drum_ends.stl"))
    base = validation._config(1, 1e-5, 0.5, MU, "float64")
    cfg = dataclasses.replace(
        base,
        chute=dataclasses.replace(base.chute, walls="mesh", mesh=(shell, ends), insertion_z=0.009, length=0.05),
        insertion=dataclasses.replace(base.insertion, face_x=(-0.012, 0.012), face_y=(-0.005, 0.015)),
        mesh_motion=tuple(MeshMotion(file=f, rpm=120.0) for f in (shell, ends)),
        run=dataclasses.replace(base.run, t_end=0.5),
    )
    model = build(cfg)
    inscribed = 0.025 * math.cos(math.pi / 48) - R
    x, v = _run(model, [0.0, -inscribed + 1e-5, 0.01], 20000)
    off_axis = np.hypot(x[:, 0], x[:, 1])
    assert np.max(np.abs(off_axis - inscribed)) < 1e-4
    assert np.max(np.abs(x[:, 0])) > 1e-3  # it was dragged up the wall (mm), not left at rest


def test_a_sweep_of_angles_is_refused_with_a_gravity_vector(tmp_path):
    """The angle does not enter a case with its own gravity: sweep says so in one line, exit 2."""
    import subprocess
    import sys

    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxchute",
            "sweep",
            "configs/small.toml",
            "--angles",
            "20,30",
            "--set",
            "gravity.vector=[0.0, -9.81, 0.0]",
            "--out",
            str(tmp_path / "s.h5"),
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and "gravity.vector" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_export_liggghts_writes_the_motions_the_plug_and_the_gravity(tmp_path):
    """The drum's deck turns both meshes with rotate/variable (omega 0 before the start, then
    2 pi rpm / 60), the hopper's makes its walls' fix again without the plug at remove_at, and
    each writes its gravity vector as the chute's at its angle (drum: 0 degrees, hopper: 90)."""
    from jaxchute.liggghts import write_deck

    here = Path("configs").resolve()
    drum = load_config(here / "drum.toml")
    deck = write_deck(drum, drum.chute.angle_deg, 0, tmp_path / "drum").read_text()
    omega = 2 * math.pi * 20.0 / 60.0
    assert f"variable omega_mesh0_drum_shell equal (step*dt>=0.8)*{omega!r}" in deck
    assert "fix rot_mesh0_drum_shell all move/mesh mesh mesh0_drum_shell rotate/variable origin 0.0 0.0 0.0" in deck
    assert deck.index("move/mesh mesh mesh1_drum_ends") < deck.index("fix walls  all wall/gran")  # before the walls
    assert "fix gravi all gravity 9.81 vector 0.0 -1.0 0.0" in deck
    hopper = load_config(here / "hopper.toml")
    deck = write_deck(hopper, hopper.chute.angle_deg, 0, tmp_path / "hopper").read_text()
    removal = deck.index(f"run {round(1.0 / hopper.run.dt)} upto\nunfix walls\n")
    assert "n_meshes 1 meshes mesh0_hopper_walls\nrun 0 post no\n" in deck[removal:]  # the new walls set up
    assert "vector 0.0 6.123233995736766e-17 1.0" in deck or "vector 0.0 -6.123233995736766e-17 1.0" in deck
    with pytest.raises(ConfigError, match="gravity.vector"):
        write_deck(load_config(here / "drum.toml", ["gravity.vector=[1.0, -9.81, 0.0]"]), 0.0, 0, tmp_path / "bad")
