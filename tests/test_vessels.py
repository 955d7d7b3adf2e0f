"""The vessels' observables (jaxchute/vessels.py) on beds and discharges whose answer is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jaxchute import vessels


def test_the_discharge_rate_of_a_steady_stream_is_its_rate():
    """A constant stream of 0.09 kg/s with a slow start and a tail: the 20-80 % window sees
    the steady rate exactly (a straight line)."""
    t = np.concatenate(
        [np.sqrt(np.linspace(0, 1, 50)) * 0.1, 0.1 + np.arange(1, 901) * 0.001, 1.0 + np.linspace(0, 0.5, 50) ** 2]
    )
    mass = np.full(t.shape, 9e-5)
    assert vessels.discharge_rate(t, mass) == pytest.approx(0.09, rel=1e-9)
    assert math.isnan(vessels.discharge_rate(t[:2], mass[:2]))


def test_beverloo_is_its_formula():
    """W = C rho_b sqrt(g) (D0 - k d)^2.5 (Beverloo et al. 1961): 0.58 * 1500 * sqrt(9.81) *
    (0.02 - 1.4 * 0.0027)^2.5."""
    expected = 0.58 * 1500 * math.sqrt(9.81) * (0.02 - 1.4 * 0.0027) ** 2.5
    assert vessels.beverloo(1500.0, 0.02, 0.0027) == pytest.approx(expected, rel=1e-12)
    assert vessels.beverloo(1500.0, 0.003, 0.0027) == 0.0  # an orifice smaller than k d: no flow


def test_the_fines_share_per_bin():
    t = np.array([0.1, 0.2, 0.3, 1.1, 1.2])
    mass = np.array([1.0, 3.0, 1.0, 2.0, 2.0])
    small = np.array([True, False, True, False, False])
    share = vessels.fines_share(t, mass, small, np.array([0.0, 1.0, 2.0, 3.0]))
    np.testing.assert_allclose(share[:2], [2 / 5, 0.0])
    assert math.isnan(share[2])


def _bed(angle_deg, n=4000, seed=0):
    """Beads of 1.5 mm radius filling the drum's cross-section (radius 25 mm) below a plane free
    surface through the axis inclined by angle_deg (rising along +x)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.025, 0.025, (20 * n, 2))
    inside = (np.hypot(p[:, 0], p[:, 1]) < 0.0235) & (p[:, 1] < np.tan(np.radians(angle_deg)) * p[:, 0])
    return p[inside][:n]


@pytest.mark.parametrize("angle", [20.0, 35.0])
def test_the_repose_angle_of_a_plane_surface(angle):
    """The free surface's slope of a bed cut by a plane at `angle`: within 1 degree (the columns'
    tops lie up to a column's width below the plane's line, at random)."""
    position = _bed(angle)
    assert vessels.repose_angle(position, np.full(len(position), 0.0015)) == pytest.approx(angle, abs=1.0)


def test_radial_segregation_of_a_core_and_of_a_mixed_bed():
    """Fines in the inner half of the bed's distances: a clear positive index; fines drawn at
    random: zero within the sampling noise (4000 beads: ~0.02)."""
    position = _bed(30.0)
    distance = np.linalg.norm(position - position.mean(axis=0), axis=1)
    core = distance < np.median(distance)
    assert vessels.radial_segregation(position, core) > 0.5
    mixed = np.random.default_rng(1).random(len(position)) < 0.5
    assert abs(vessels.radial_segregation(position, mixed)) < 0.03
