"""jaxchute optimise: projected Adam stays inside its bounds and finds known minima of
synthetic objectives; the penalty; the CLI writes /optimisation as interface.md says."""

from pathlib import Path

import h5py
import numpy as np
import pytest

from jaxchute.cli import main
from jaxchute.optimise import descend, penalised

SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.toml"


def test_descend_finds_an_interior_minimum():
    # J = (theta - 37)^2 / 10 from three starts, one of them on a bound
    def evaluate(a):
        return (a - 37.0) ** 2 / 10, (a - 37.0) / 5

    angles, J, dJ, final = descend(evaluate, [15.0, 30.0, 60.0], (15.0, 60.0), 60, 2.0)
    assert angles.shape == (60, 3) and J.shape == dJ.shape == (60, 3)
    # Adam moves ~one step size per iteration whatever the gradient's size, and its momentum
    # carries it a few steps past a minimum: at the end the step is 0.2 deg (a tenth of 2), so
    # the iterate lies within a few final steps of the minimum (starting 8 to 23 deg away)
    np.testing.assert_allclose(final, 37.0, atol=0.5)
    assert np.all((angles >= 15.0) & (angles <= 60.0))


@pytest.mark.parametrize("noise", [0.01, 0.1])
def test_descend_never_leaves_its_bounds(noise):
    rng = np.random.default_rng(0)

    def evaluate(a):  # S_w-like: falls with the angle, derivatives noisy (of either sign)
        return -a / 100, -0.01 + noise * rng.standard_normal(a.shape)

    angles, J, dJ, final = descend(evaluate, [20.0, 50.0, 59.0], (15.0, 60.0), 80, 3.0)
    assert np.all((angles >= 15.0) & (angles <= 60.0)) and np.all((final >= 15.0) & (final <= 60.0))
    if noise <= 0.01:  # signal-to-noise 1 per iteration: every track ends pressed to the upper bound
        assert np.all(angles[-10:] > 55.0)


def test_descend_holds_an_angle_with_no_derivative():
    angles, *_, final = descend(
        lambda a: (np.full_like(a, np.nan), np.full_like(a, np.nan)), [30.0], (15.0, 60.0), 3, 2.0
    )
    np.testing.assert_array_equal(final, [30.0])


def test_penalty_only_above_the_cap():
    value = {"objective": 0.05, "mean_exit_speed": 2.5}
    gradient = {"objective": -0.001, "mean_exit_speed": 0.05}
    assert penalised(value, gradient, 0.0, 10.0) == (0.05, -0.001)
    assert penalised(value, gradient, 3.0, 10.0) == (0.05, -0.001)
    J, dJ = penalised(value, gradient, 2.0, 10.0)
    np.testing.assert_allclose([J, dJ], [0.05 + 10 * 0.25, -0.001 + 2 * 10 * 0.5 * 0.05])


# The short chute of tests/test_estimators.py: every particle leaves within ~0.07 s
CASE = [
    "--set",
    "run.t_end=0.1",
    "--set",
    "chute.length=0.07",
    "--set",
    "insertion.n_particles=60",
    "--set",
    "run.dt=2e-5",
]


@pytest.mark.parametrize(
    "estimator, per_iteration", [("smoothed", 2 * 2), pytest.param("pathwise", 2, marks=pytest.mark.slow)]
)
def test_cli_writes_the_optimisation_group(estimator, per_iteration, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = [
        "optimise",
        str(SMALL),
        "--init",
        "40",
        "--bounds",
        "35,55",
        "--steps",
        "2",
        "--seeds",
        "0,1",
        "--out",
        "opt.h5",
        *CASE,
        "--set",
        f'optimise.estimator="{estimator}"',
        "--set",
        "optimise.n_perturbations=1",
        "--set",
        "optimise.max_exit_speed=0.5",
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "best angle" in out and "wrote opt.h5" in out
    with h5py.File(tmp_path / "opt.h5") as f:
        g = f["optimisation"]
        for name in ("angle_deg", "objective", "gradient"):
            assert g[name].shape == (2,)
            assert np.all(np.isfinite(g[name][:]))
        assert g["angle_deg"][0] == 40.0 and 35.0 <= g["angle_deg"][1] <= 55.0
        assert g.attrs["n_simulations"] == 2 * per_iteration == len(f["runs"])
        assert g.attrs["best_angle_deg"] in g["angle_deg"][:]
        # the cap (0.5 m/s, below these exit speeds) adds its penalty to J
        assert np.all(g["objective"][:] > g["value_objective"][:])
    assert main(["plot", "opt.h5", "--out", "figures"]) == 0
    assert capsys.readouterr().out.split() == [str(Path("figures") / "optimisation_opt.png")]


def test_cli_rejects_an_init_outside_the_bounds(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["optimise", "--init", "70", "--bounds", "15,60"]) == 2
    err = capsys.readouterr().err
    assert "--init 70.0" in err and "15.0,60.0" in err


@pytest.mark.parametrize(
    "setting, allowed",
    [
        ('optimise.estimator="adjoint"', '"smoothed", "pathwise"'),
        ("optimise.learning_rate=0", "learning_rate > 0"),
        ("optimise.n_perturbations=0", "n_perturbations >= 1"),
    ],
)
def test_cli_names_a_bad_optimise_setting(setting, allowed, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["optimise", "--set", setting]) == 2
    err = capsys.readouterr().err
    assert setting.split("=")[0] in err and allowed in err and "Traceback" not in err
