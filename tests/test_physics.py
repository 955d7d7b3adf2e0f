"""The checks with known answers of physics.md, against theory and against LIGGGHTS 3.8's runs
(../shared/reference/liggghts), all in float64 through the engine's own step."""
import csv
from pathlib import Path

import numpy as np
import pytest

from jaxchute import validation

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "liggghts"


def _liggghts(name):
    path = REFERENCE / name
    if not path.is_file():
        pytest.skip(f"LIGGGHTS reference {path} not found (../shared beside the repository)")
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def collisions():
    return {v: validation.collision(v, dt=1e-5) for v in (0.1, 1.0, 3.0)}


@pytest.mark.parametrize("v_rel", [0.1, 1.0, 3.0])
def test_restitution_matches_input_and_liggghts(collisions, v_rel):
    result = collisions[v_rel]
    # Theory: rebound/approach = e = 0.9 for this damping model, up to the time-step error
    # (LIGGGHTS itself is 0.1 % off at dt = 1e-5): 1 % as the issue asks.
    assert result["restitution"] == pytest.approx(0.9, rel=1e-2)
    row = next(r for r in _liggghts("collision.csv")
               if float(r["v_rel_nominal_mps"]) == v_rel and float(r["dt_s"]) == 1e-5)
    # Same law, same Verlet and same dt as LIGGGHTS: the only difference left is round-off
    # and LIGGGHTS's printed digits (8), so 1e-5 relative is generous; 1 % is the bound.
    assert result["restitution"] == pytest.approx(float(row["e_measured"]), rel=1e-5)
    assert result["contact_time"] == pytest.approx(float(row["t_contact_s"]), rel=1e-4)


@pytest.mark.parametrize("v_rel", [0.1, 1.0, 3.0])
def test_momentum_is_conserved_to_round_off(collisions, v_rel):
    mass = 2500.0 * 4 / 3 * np.pi * validation.RADIUS**3
    # each pair force is computed from both sides with bit-identical, opposite results
    assert collisions[v_rel]["momentum_change"] <= 1e-15 * mass * v_rel


@pytest.mark.parametrize("v_rel", [0.1, 1.0, 3.0])
def test_elastic_contact_time_matches_hertz(v_rel):
    result = validation.collision(v_rel, dt=1e-6, restitution=1.0, friction=0.0)
    # Hertz's 2.87 (m*^2/(R* E*^2 v0))^(1/5) is itself rounded to 3 digits (2.868...): 2 %.
    assert result["contact_time"] == pytest.approx(result["hertz_contact_time"], rel=2e-2)
    # e = 1, mu = 0: velocity Verlet's energy error over a contact resolved by ~400 steps is
    # O((dt/t_c)^2) ~ 1e-5; the bound is 1e-4.
    before, after = result["kinetic_energy_before"], result["kinetic_energy_after"]
    assert abs(after - before) <= 1e-4 * before


@pytest.mark.parametrize("angle, mu, case", [(15, 0.3, "a15_mu0.3_prim"), (30, 0.3, "a30_mu0.3_prim"),
                                            (30, 0.05, "a30_mu0.05_prim")])
def test_sphere_on_incline(angle, mu, case):
    result = validation.incline(angle, mu)
    theory = result["rolling"] if result["rolls"] else result["sliding"]
    # Theory within 1 % (the bound; LIGGGHTS's lever arm R - dn/2 costs 3e-4 when rolling).
    assert result["acceleration"] == pytest.approx(theory, rel=1e-2)
    if not result["rolls"]:
        assert result["spin_acceleration"] == pytest.approx(result["sliding_spin"], rel=1e-2)
    rows = [r for r in _liggghts("incline.csv") if r["case"] == case]
    t = np.array([float(r["t_s"]) for r in rows])
    vz = np.array([float(r["vz_mps"]) for r in rows])
    late = t > 0.05
    liggghts = np.polyfit(t[late], vz[late], 1)[0]
    # Same law and lever arm as LIGGGHTS: agreement to 1e-4 relative (LIGGGHTS's rolling
    # shortfall from theory, 3e-4, must be reproduced, not averaged away).
    assert result["acceleration"] == pytest.approx(liggghts, rel=1e-4)
