"""jaxchute calibrate: the energy distance against scipy and theory, the smoothed estimator's
fit of gradient and curvature and the standard errors on synthetic objectives, the observed
files' and parameters' checks, the CLI's argument errors, and a recovery of the wall friction
on a tiny case through the CLI with its /calibration group."""

import math

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from cases import SMALL

from jaxchute import calibrate as cal
from jaxchute.cli import main
from jaxchute.config import ConfigError, load_config

# ------------------------------------------------------------------------------------------
# The objective.
# ------------------------------------------------------------------------------------------


def test_energy_distance_is_scipys_squared():
    rng = np.random.default_rng(3)
    x, y = rng.normal(0.2, 0.01, 40), rng.normal(0.21, 0.02, 25)
    wx = rng.uniform(0.5, 2.0, 40)
    for xp in (np, jnp):
        np.testing.assert_allclose(
            float(cal.energy_distance_squared(x, y, xp=xp)), scipy.stats.energy_distance(x, y) ** 2, rtol=1e-12
        )
        np.testing.assert_allclose(
            float(cal.energy_distance_squared(x, y, wx=wx, xp=xp)),
            scipy.stats.energy_distance(x, y, u_weights=wx) ** 2,
            rtol=1e-12,
        )


def test_energy_distance_of_point_masses_and_of_a_shift():
    # two point masses a, b: D^2 = 2|a - b| - 0 - 0
    assert float(cal.energy_distance_squared([0.3], [0.5])) == pytest.approx(0.4)
    # a sample against itself shifted by d: D^2 = 2 E|X - X' - d| - 2 E|X - X'|, 0 at d = 0 and
    # growing both ways (the n ties X_i - X_i make a kink of slope 2/n there: a finite sample's
    # V-statistic); away from ties the AD derivative agrees with a central difference
    x = np.sort(np.random.default_rng(0).uniform(0, 1, 30))
    f = lambda d: cal.energy_distance_squared(jnp.asarray(x) + d, jnp.asarray(x), xp=jnp)  # noqa: E731
    assert float(f(0.0)) == pytest.approx(0.0, abs=1e-15)
    assert float(f(-1e-4)) > 0 and float(f(1e-4)) > 0
    assert float(jax.grad(f)(1e-9)) == pytest.approx(2 / 30, rel=1e-6)  # the kink's right slope
    h, d0 = 1e-7, 3e-4  # below the smallest gap of 30 uniform samples (~1e-3)
    assert float(jax.grad(f)(d0)) == pytest.approx(float(f(d0 + h) - f(d0 - h)) / (2 * h), rel=1e-5)


def test_distance_sums_the_species_and_censors_nothing_itself():
    obs = cal.Observed(np.array([0.20, 0.22, 0.30, 0.31]), np.array([0, 0, 1, 1]))
    # the observation itself: 0
    assert cal.distance(obs.exit_time, obs.species, obs, 2) == pytest.approx(0.0, abs=1e-15)
    # species 1 shifted by 0.1 s: only its term, 2 E|X - Y| - E|X - X'| - E|Y - Y'| over its std
    sim = obs.exit_time + np.array([0, 0, 0.1, 0.1])
    y = obs.exit_time[2:]
    expected = (
        2 * np.mean(np.abs(y[:, None] + 0.1 - y[None, :])) - 2 * np.mean(np.abs(y[:, None] - y[None, :]))
    ) / np.std(y)
    assert cal.distance(sim, obs.species, obs, 2) == pytest.approx(expected)


def test_series_term_is_the_relative_mean_square():
    obs = cal.Observed(np.array([0.2]), np.array([0]), np.array([0.0, 0.1, 0.2]), np.array([1.0, 2.0, 1.0]))
    sim_series = (np.array([0.0, 0.2]), np.array([1.0, 1.0]))  # interpolated: 1, 1, 1
    assert cal.distance(obs.exit_time, obs.species, obs, 1, sim_series, 2.0) == pytest.approx(2.0 * (1 / 3) / 2.0)


# ------------------------------------------------------------------------------------------
# The smoothed estimator's fit and the standard errors (no runs: synthetic objectives).
# ------------------------------------------------------------------------------------------


def test_fit_recovers_gradient_and_curvature_of_a_quadratic():
    rng = np.random.default_rng(1)
    g, H = np.array([0.3, -1.2]), np.array([[4.0, 1.0], [1.0, 2.0]])
    f = lambda d: 5.0 + g @ d + 0.5 * d @ H @ d  # noqa: E731
    n_seeds, n_pairs = 3, 4
    h = 0.05 * rng.standard_normal((n_seeds * n_pairs, 2))
    values = []
    for j in range(n_seeds):
        values.append(f(np.zeros(2)))
        for m in range(n_pairs):
            values += [f(h[j * n_pairs + m]), f(-h[j * n_pairs + m])]
    value, gradient, hessian, cov = cal._fit(np.array(values), h, n_seeds, n_pairs)
    assert value == pytest.approx(5.0)
    np.testing.assert_allclose(gradient, g, rtol=1e-10)
    # f(u+h) + f(u-h) - 2 f(u) = h^T H h: the fitted H is the Hessian (0.5 * 2)
    np.testing.assert_allclose(hessian, H, rtol=1e-8)
    np.testing.assert_allclose(cov, 0.0, atol=1e-20)
    # the steps before the last run only the pairs: the same gradient, the pairs' mean (5 plus
    # the mean of h^T H h / 2 over the pairs), no curvature
    pairs = np.array([v for k, v in enumerate(values) if k % (1 + 2 * n_pairs)])
    value, gradient, hessian, cov = cal._fit(pairs, h, n_seeds, n_pairs, centre=False)
    assert value == pytest.approx(5.0 + np.mean([0.5 * x @ H @ x for x in h]), rel=1e-12)
    np.testing.assert_allclose(gradient, g, rtol=1e-10)
    assert np.all(np.isnan(hessian)) and hessian.shape == (2, 2)


def test_standard_errors_are_the_sandwich():
    est = cal.Estimate(np.zeros(1), 0.0, np.zeros(1), np.array([[4.0]]), np.array([[0.01]]), np.array([[0.03]]), 5, [])
    bounds = {"wall.friction": (0.0, 0.5)}
    # sqrt(0.04) / 4 in u, times the range 0.5
    np.testing.assert_allclose(cal.standard_errors(est, bounds, ["wall.friction"]), [0.2 / 4 * 0.5])
    flat = est._replace(hessian=np.array([[-1.0]]))
    assert math.isnan(cal.standard_errors(flat, bounds, ["wall.friction"])[0])


# ------------------------------------------------------------------------------------------
# Input checks.
# ------------------------------------------------------------------------------------------


@pytest.fixture
def config():
    return load_config(SMALL)


def test_read_observed_assigns_species_by_diameter(tmp_path, config):
    path = cal.write_exits(tmp_path / "exit.csv", np.array([0.3, 0.2]), np.array([7, 8]), np.array([0.003, 0.002]))
    obs = cal.read_observed(config, path)
    np.testing.assert_array_equal(obs.exit_time, [0.2, 0.3])
    np.testing.assert_array_equal(obs.species, [0, 1])
    series = cal.write_series(tmp_path / "vel.csv", [0.0, 0.1], [0.2, 0.5])
    obs = cal.read_observed(config, path, series)
    np.testing.assert_allclose(obs.series_vz, [0.2, 0.5])


@pytest.mark.parametrize(
    "text, parts",
    [
        ("t_exit_s,id\n0.1,1\n", ["row 1 (header)", "diameter_m"]),
        ("t_exit_s,id,diameter_m\n0.1,1,0.004\n", ["row 2", "0.004 m is no species' diameter", "small 0.002 m"]),
        ("t_exit_s,id,diameter_m\nabc,1,0.002\n", ["row 2, column t_exit_s", "'abc' is not a number"]),
        ("t_exit_s,id,diameter_m\n", ["no row"]),
    ],
)
def test_read_observed_names_row_and_column(tmp_path, config, text, parts):
    path = tmp_path / "exit.csv"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        cal.read_observed(config, path)
    for part in parts:
        assert part in str(e.value)


@pytest.mark.parametrize(
    "keys, bounds, parts",
    [
        (["material.density"], {}, ["'material.density'", "wall.friction"]),
        (["wall.friction", "wall.friction"], {}, ["twice"]),
        (["wall.friction"], {"material.friction": (0.1, 0.5)}, ["not among --params"]),
        (["material.restitution"], {"material.restitution": (0.5, 1.5)}, ["[0.001, 1]"]),
        (["wall.rolling_friction"], {}, ['rolling_model = "none"', "epsd2"]),
    ],
)
def test_check_parameters_refuses(config, keys, bounds, parts):
    with pytest.raises(ConfigError) as e:
        cal.check_parameters(config, keys, bounds)
    for part in parts:
        assert part in str(e.value)


# ------------------------------------------------------------------------------------------
# The command line.
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "extra, parts",
    [
        ([], ["--exits", "--angle", "--params"]),  # argparse: the required arguments
        (
            ["--exits", "missing.csv", "--angle", "60", "--params", "wall.friction"],
            ["--exits missing.csv: no such file"],
        ),
        (["--exits", "e.csv", "--angle", "60", "--params", "wall.fiction"], ["'wall.fiction'", "allowed"]),
        (
            ["--exits", "e.csv", "--angle", "60", "--params", "wall.friction", "--bounds", "wall.friction=0.5,0.1"],
            ["LO < HI"],
        ),
        (["--exits", "e.csv", "--angle", "60", "--params", "wall.friction", "--bounds", "0.1,0.5"], ["KEY=LO,HI"]),
        (["--exits", "e.csv", "--angle", "95", "--params", "wall.friction"], ["--angle 95.0", "angle_deg"]),
        (
            [
                "--exits",
                "e.csv",
                "--angle",
                "60",
                "--params",
                "wall.friction",
                "--bounds",
                "wall.friction=0.1,0.5",
                "--bounds",
                "wall.friction=0.2,0.5",
            ],
            ["given twice"],
        ),
        (
            ["--exits", "e.csv", "--angle", "60", "--params", "wall.friction", "--inflow", "none.csv"],
            ["--inflow none.csv"],
        ),
        (["--exits", "e.csv", "--angle", "60", "--params", "wall.friction", "--out", "e.csv"], ["--out e.csv exists"]),
    ],
)
def test_cli_argument_errors(extra, parts, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    cal.write_exits(tmp_path / "e.csv", np.array([0.2]), np.array([1]), np.array([0.002]))
    assert main(["calibrate", str(SMALL), *extra]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("jaxchute: error:") and "Traceback" not in err
    for part in parts:
        assert part in err, err


def test_calibration_group_attributes(tmp_path):
    from jaxchute.results import load_group, write_results

    est = cal.Estimate(np.zeros(1), 0.1, np.zeros(1), np.eye(1), np.zeros((1, 1)), np.zeros((1, 1)), 5, [])
    fit = cal.Fit(
        ["wall.friction"],
        {"wall.friction": (0.05, 1.0)},
        np.array([[0.7], [0.5]]),
        np.array([0.3, 0.1]),
        np.array([[1.0], [0.5]]),
        np.array([0.5]),
        np.array([0.02]),
        10,
        np.array([5, 10]),
        est,
    )
    write_results(tmp_path / "c.h5", [], "test", extra_groups={"calibration": fit.group()})
    g = load_group(tmp_path / "c.h5", "calibration")
    assert g["keys"] == "wall.friction" and g["wall.friction"] == 0.5 and g["wall.friction.se"] == 0.02
    assert g["n_simulations"] == 10
    np.testing.assert_array_equal(g["path"], [[0.7], [0.5]])
    np.testing.assert_array_equal(g["lower"], [0.05])


# The first case of experiments/studies/calibration_study.py: small.toml's 0.2 m of chute at 60 degrees,
# where the beads slide (mu < 2/7 tan 60 = 0.49) and the wall friction sets their deceleration;
# 60 particles, all out by ~0.25 s; float32. (With dt = 2e-5 s, or 40 particles, the seed-to-seed
# scatter of the exit times was as large as the change from 0.3 to 0.5 and 8 steps ended 0.2
# away, with an SE of 0.46 that said so.)
TINY_60 = ['material.rolling_model="epsd2"', "run.t_end=0.4", "insertion.n_particles=60"]


@pytest.mark.slow
def test_cli_recovers_the_wall_friction(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    sets = [x for s in TINY_60 for x in ("--set", s)]
    cfg = load_config(SMALL, [*TINY_60, "chute.angle_deg=60"])
    truth = cal.run_points(cfg, ["wall.friction"], [[0.3]], [100])[0].results
    cal.write_exits("obs.csv", np.asarray(truth.exit_time), np.arange(truth.n_exited), np.asarray(truth.exit_diameter))
    argv = [
        "calibrate",
        str(SMALL),
        "--exits",
        "obs.csv",
        "--angle",
        "60",
        "--params",
        "wall.friction",
        "--bounds",
        "wall.friction=0.05,1.0",
        "--steps",
        "8",
        "--seeds",
        "0,1",
        "--out",
        "cal.h5",
        *sets,
        "--set",
        "wall.friction=0.7",
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "wall.friction" in out and "wrote cal.h5" in out and "calibration_cal.png" in out
    with h5py.File(tmp_path / "cal.h5") as f:
        g = f["calibration"]
        fitted, se = g.attrs["wall.friction"], g.attrs["wall.friction.se"]
        assert g.attrs["n_simulations"] == 7 * 2 * 4 + 2 * (1 + 2 * 3) and len(f["runs"]) == 2
        assert g["path"].shape == (8, 1) and g["path"][0, 0] == pytest.approx(0.7)
    # from 0.7, 0.4 away: within a tenth of the truth after 8 steps (the step is 0.15 of the
    # range, 0.14 in mu, decaying to a tenth: the optimiser can travel the way and settle; the
    # observation's own noise, the SE, is ~0.06 on this case)
    assert abs(fitted - 0.3) < 0.1 and math.isfinite(se), (fitted, se)
    assert (tmp_path / "calibration_cal.png").is_file()
