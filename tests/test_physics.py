"""The checks with known answers of physics.md, against theory and against LIGGGHTS 3.8's runs
(tests/data/liggghts), all in float64 through the engine's own step."""

import csv
from pathlib import Path

import numpy as np
import pytest

from jaxchute import validation
from jaxchute.validation import TOLERANCES as TOL

REFERENCE = Path(__file__).resolve().parent / "data" / "liggghts"  # LIGGGHTS's runs (tests/data/README.md)


def _liggghts(name):
    path = REFERENCE / name
    if not path.is_file():
        pytest.skip(f"LIGGGHTS reference {path} not found (tests/data/README.md)")
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def collisions():
    return {v: validation.collision(v, dt=1e-5) for v in (0.1, 1.0, 3.0)}


@pytest.mark.parametrize("v_rel", [0.1, 1.0, 3.0])
def test_restitution_matches_input_and_liggghts(collisions, v_rel):
    result = collisions[v_rel]
    # each tolerance is justified where it is defined, in validation.TOLERANCES
    assert result["restitution"] == pytest.approx(0.9, rel=TOL["restitution_vs_theory"])
    row = next(
        r for r in _liggghts("collision.csv") if float(r["v_rel_nominal_mps"]) == v_rel and float(r["dt_s"]) == 1e-5
    )
    assert result["restitution"] == pytest.approx(float(row["e_measured"]), rel=TOL["collision_vs_liggghts"])
    assert result["contact_time"] == pytest.approx(float(row["t_contact_s"]), rel=TOL["collision_vs_liggghts"])


@pytest.mark.parametrize("v_rel", [0.1, 1.0, 3.0])
def test_momentum_is_conserved_to_round_off(collisions, v_rel):
    mass = 2500.0 * 4 / 3 * np.pi * validation.RADIUS**3
    # each pair force is computed from both sides with bit-identical, opposite results
    assert collisions[v_rel]["momentum_change"] <= 1e-15 * mass * v_rel


@pytest.mark.parametrize("v_rel", [0.1, 1.0, 3.0])
def test_elastic_contact_time_matches_hertz(v_rel):
    result = validation.collision(v_rel, dt=1e-6, restitution=1.0, friction=0.0)
    assert result["contact_time"] == pytest.approx(result["hertz_contact_time"], rel=TOL["contact_time_vs_hertz"])
    before, after = result["kinetic_energy_before"], result["kinetic_energy_after"]
    assert abs(after - before) <= TOL["elastic_energy"] * before


@pytest.mark.parametrize(
    "angle, mu, case", [(15, 0.3, "a15_mu0.3_prim"), (30, 0.3, "a30_mu0.3_prim"), (30, 0.05, "a30_mu0.05_prim")]
)
def test_sphere_on_incline(angle, mu, case):
    result = validation.incline(angle, mu)
    theory = result["rolling"] if result["rolls"] else result["sliding"]
    assert result["acceleration"] == pytest.approx(theory, rel=TOL["incline_vs_theory"])
    if not result["rolls"]:
        assert result["spin_acceleration"] == pytest.approx(result["sliding_spin"], rel=TOL["incline_vs_theory"])
    rows = [r for r in _liggghts("incline.csv") if r["case"] == case]
    t = np.array([float(r["t_s"]) for r in rows])
    vz = np.array([float(r["vz_mps"]) for r in rows])
    late = t > 0.05
    liggghts = np.polyfit(t[late], vz[late], 1)[0]
    assert result["acceleration"] == pytest.approx(liggghts, rel=TOL["incline_vs_liggghts"])


def _liggghts_slope(name, case, t_after=0.05):
    rows = [r for r in _liggghts(name) if r["case"] == case]
    assert rows, f"{case} not in {name}"
    t = np.array([float(r["t_s"]) for r in rows])
    vz = np.array([float(r["vz_mps"]) for r in rows])
    return np.polyfit(t[t > t_after], vz[t > t_after], 1)[0]


@pytest.mark.parametrize(
    "model, angle, mu, mu_r",
    [("epsd2", 15, 0.3, 0.05), ("epsd2", 30, 0.3, 0.1), ("cdt", 15, 0.3, 0.05), ("cdt", 30, 0.3, 0.1)],
)
def test_sphere_rolls_against_rolling_resistance(model, angle, mu, mu_r):
    """Once the resisting torque mu_r R |Fn| is mobilised, a = 5/7 g (sin theta - mu_r cos theta)
    (validation.incline); LIGGGHTS 3.8's own runs of in.incline_rolling give the same slope."""
    result = validation.incline(angle, mu, rolling_friction=mu_r, rolling_model=model)
    assert result["rolls"]
    assert result["acceleration"] == pytest.approx(result["rolling"], rel=TOL["incline_vs_theory"])
    # and not the free rolling: the resistance is seen (it takes 17-19 % of the acceleration
    # here, against the 1 % tolerance above)
    free = 5 / 7 * result["g"] * np.sin(np.deg2rad(angle))
    assert abs(result["acceleration"] - free) > 3 * TOL["incline_vs_theory"] * free
    liggghts = _liggghts_slope("incline_rolling.csv", f"{model}_a{angle}_mu{mu}_mur{mu_r}")
    assert result["acceleration"] == pytest.approx(liggghts, rel=TOL["incline_vs_liggghts"])


def test_rolling_resistance_holds_a_sphere_where_mu_r_exceeds_tan_theta():
    """epsd2 with mu_r = 0.3 > tan 15 deg: the torque never reaches its cap and the sphere stays."""
    angle = 15
    result = validation.incline(angle, 0.3, rolling_friction=0.3, rolling_model="epsd2")
    scale = result["g"] * np.sin(np.deg2rad(angle))  # the free acceleration down the slope
    assert result["rolling"] == 0.0
    assert abs(result["acceleration"]) <= TOL["incline_at_rest"] * scale
    liggghts = _liggghts_slope("incline_rolling.csv", "epsd2_a15_mu0.3_mur0.3")
    assert abs(result["acceleration"] - liggghts) <= TOL["incline_at_rest"] * scale
