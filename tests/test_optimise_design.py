"""`jaxchute optimise --params` (issue 31, part 1): several config keys at once. The CLI's
errors (one line, exit 2, nothing run), the estimator's gradient on smooth synthetic functions,
the penalties' derivative, and a 2-key optimisation on the tiny chute writing /optimisation by
config key inside its bounds."""

import h5py
import numpy as np
import pytest
from cases import SMALL

from jaxchute import estimators as est
from jaxchute import parameters
from jaxchute.cli import build_parser, main
from jaxchute.config import ConfigError, load_config
from jaxchute.optimise import penalised
from jaxchute.results import run_config

# tests/test_optimise.py's short chute: every particle leaves within ~0.07 s
CASE = []
for setting in ("run.t_end=0.1", "chute.length=0.07", "insertion.n_particles=60", "run.dt=2e-5"):
    CASE += ["--set", setting]


def test_parsing_keeps_the_angle_form_and_takes_keys():
    p = build_parser()
    a = p.parse_args(["optimise", "--bounds", "20,50", "--init", "35"])
    assert (a.params, a.bounds, a.init, a.bounds_by_key, a.init_by_key) == (None, (20.0, 50.0), 35.0, None, None)
    a = p.parse_args(
        [
            "optimise",
            "--params",
            "chute.angle_deg,wall.friction",
            "--bounds",
            "chute.angle_deg=20,50",
            "--bounds",
            "wall.friction=0.1,0.6",
            "--init",
            "wall.friction=0.2",
        ]
    )
    assert a.params == ["chute.angle_deg", "wall.friction"] and a.bounds is None and a.init is None
    assert a.bounds_by_key == [("chute.angle_deg", (20.0, 50.0)), ("wall.friction", (0.1, 0.6))]
    assert a.init_by_key == [("wall.friction", 0.2)]


TWO = ["--params", "chute.angle_deg,wall.friction", "--bounds", "chute.angle_deg=20,50"]


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--params", "wall.fricton", "--bounds", "wall.fricton=0,1"], "wall.fricton: no such config key"),
        (["--params", "chute.radius", "--bounds", "chute.radius=0.02,0.03"], "chute.radius: not taken per case"),
        (["--params", "insertion.seed", "--bounds", "insertion.seed=0,9"], "cannot move per case"),
        (TWO, "--params wall.friction has no --bounds"),
        ([*TWO, "--bounds", "wall.friction=0.6,0.1"], "with LO < HI"),
        ([*TWO, "--bounds", "wall.friction=0.1,0.6", "--init", "wall.friction=0.9"], "lies outside --bounds"),
        ([*TWO, "--bounds", "wall.friction=0.1,0.6", "--bounds", "wall.friction=0.1,0.5"], "given twice"),
        ([*TWO, "--bounds", "wall.friction=0.1,0.6", "--bounds", "20,50"], "names no key"),
        ([*TWO, "--bounds", "wall.friction=0.1,0.6", "--init", "30"], "names no key"),
        ([*TWO, "--bounds", "wall.friction=0.1,0.6", "--bounds", "material.friction=0,1"], "not among --params"),
        (["--bounds", "wall.friction=0.1,0.6"], "needs --params"),
        (["--init", "wall.friction=0.3"], "needs --params"),
        (["--params", "wall.restitution", "--bounds", "wall.restitution=0,0.9"], "the corner wall.restitution=0"),
        (["--params", "wall.rolling_friction", "--bounds", "wall.rolling_friction=0,0.1"], "rolling model"),
        (
            [*TWO, "--bounds", "wall.friction=0.1,0.6", "--set", 'optimise.estimator="pathwise"'],
            "angle-only",
        ),
        (["--params", "insertion.mass_rate", "--bounds", "insertion.mass_rate=0.05,20"], "too small to carry"),
    ],
)
def test_bad_designs_are_one_line_and_exit_2(argv, says, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["optimise", str(SMALL), *argv, "--out", "o.h5"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxchute: error: ") and err.count("\n") == 1 and says in err, err
    assert not any(tmp_path.iterdir())  # nothing written


def test_check_design_starts_at_the_config_or_the_middle():
    cfg = load_config(SMALL, ["chute.angle_deg=30", "wall.friction=0.3"])
    bounds, starts = parameters.check_design(
        cfg,
        ["chute.angle_deg", "wall.friction", "insertion.velocity.z"],
        {"chute.angle_deg": (35, 55), "wall.friction": (0.1, 0.5), "insertion.velocity.z": (0.1, 0.4)},
    )
    assert starts == {"chute.angle_deg": 45.0, "wall.friction": 0.3, "insertion.velocity.z": 0.3}
    at = parameters.config_at(cfg, {"insertion.velocity.z": 0.2, "wall.friction": 0.4})
    assert at.insertion.velocity == (0.0, 0.0, 0.2) and at.wall.friction == 0.4
    assert parameters.values_of(at, ["insertion.velocity.z", "wall.friction"]) == [0.2, 0.4]
    with pytest.raises(ConfigError, match="chute.length: not taken per case"):
        parameters.check_keys(["chute.length"])


def test_the_secant_gradient_is_exact_for_a_quadratic():
    """Antithetic differences of a quadratic f(u) = a.u + u^T B u are h . grad f(u) exactly, so
    the least-squares fit over P or more directions returns the gradient to rounding."""
    rng = np.random.default_rng(3)
    a, B = rng.standard_normal(3), rng.standard_normal((3, 3))
    f = lambda u: a @ u + u @ B @ u  # noqa: E731
    u = np.array([0.4, 0.5, 0.6])
    points, offsets = est.antithetic_points(u, 2, 0.1, 3, rng)
    assert points.shape == (2, 3, 2, 3) and offsets.shape == (6, 3)
    flat = points.reshape(-1, 3)
    values = [{name: f(x) for name in est.SCALARS} for x in flat]
    value, gradient, error = est.fit_pairs(values, offsets)
    np.testing.assert_allclose(gradient["objective"], a + (B + B.T) @ u, rtol=1e-10)
    np.testing.assert_allclose(error["objective"], 0.0, atol=1e-10)
    np.testing.assert_allclose(value["objective"], np.mean([f(x) for x in flat]))


def test_the_secant_gradient_and_its_error_on_a_noisy_function():
    """With noise the fitted gradient scatters about the true one by its standard error: over
    400 repeats of 4 seeds x 2 pairs in 2 keys (8 pairs, 6 degrees of freedom), the share of
    components within 2 SE is P(|t_6| < 2) = 0.908, and the mean is unbiased."""
    rng = np.random.default_rng(7)
    g_true = np.array([1.0, -2.0])
    hits, estimates = 0, []
    for _ in range(400):
        points, offsets = est.antithetic_points([0.5, 0.5], 4, 0.1, 2, rng)
        flat = points.reshape(-1, 2)
        f = flat @ g_true + np.sin(3 * flat[:, 0]) * 0.01 + 0.01 * rng.standard_normal(len(flat))
        g, se = est.secant_gradient(f[0::2] - f[1::2], offsets)
        # the sine's slope at 0.5, within the tolerance of the smoothing's O(sigma^2) bias
        truth = g_true + np.array([0.03 * np.cos(1.5), 0.0])
        hits += np.sum(np.abs(g - truth) < 2 * se)
        estimates.append(g)
    assert 0.88 < hits / 800 < 0.94
    np.testing.assert_allclose(np.mean(estimates, axis=0), g_true + [0.03 * np.cos(1.5), 0.0], atol=0.01)


def test_too_few_directions_give_the_projection_and_no_error():
    g, se = est.secant_gradient([0.2], [[0.1, 0.0]])
    np.testing.assert_allclose(g, [1.0, 0.0])
    assert np.all(np.isnan(se))


def test_the_penalties_derivative_matches_finite_differences():
    """J = f + w (v - cap)^2_+ + w_q (floor - Q)^2_+ on smooth f, v, Q of x (2 keys): dJ
    from the scalars' derivatives equals the central difference of J, on each side of both
    limits."""

    def scalars(x):
        value = {"objective": np.sin(x[0]) + x[1] ** 2, "mean_exit_speed": 2 * x[0] + x[1], "throughput": x[0] * x[1]}
        grad = {
            "objective": np.array([np.cos(x[0]), 2 * x[1]]),
            "mean_exit_speed": np.array([2.0, 1.0]),
            "throughput": np.array([x[1], x[0]]),
        }
        return value, grad

    def J(x):
        return penalised(*scalars(x), 2.5, 10.0, 0.6, 100.0)[0]

    for x in ([1.0, 0.4], [1.2, 0.7], [0.9, 0.8]):  # speed above or below its cap, throughput below or above
        x = np.array(x)
        _, dJ = penalised(*scalars(x), 2.5, 10.0, 0.6, 100.0)
        fd = [(J(x + e) - J(x - e)) / 2e-6 for e in np.eye(2) * 1e-6]
        np.testing.assert_allclose(dJ, fd, rtol=1e-6, atol=1e-8)
    value, grad = scalars(np.array([1.0, 0.4]))
    assert penalised(value, grad, 0.0, 10.0, 0.0, 100.0)[0] == value["objective"]  # no limits: f alone


def test_a_two_key_optimisation_writes_each_key_and_stays_in_bounds(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    bounds = {"chute.angle_deg": (35.0, 55.0), "wall.friction": (0.1, 0.5)}
    argv = [
        "optimise",
        str(SMALL),
        "--params",
        "chute.angle_deg,wall.friction",
        "--bounds",
        "chute.angle_deg=35,55",
        "--bounds",
        "wall.friction=0.1,0.5",
        "--init",
        "chute.angle_deg=54.5",  # one step from the upper bound: the projection holds it inside
        "--steps",
        "2",
        "--seeds",
        "0",
        "--out",
        "design.h5",
        *CASE,
        "--set",
        "optimise.n_perturbations=2",
        "--set",
        "optimise.max_exit_speed=0.5",
        "--set",
        "optimise.min_throughput=1.0",  # far above these runs' ~0.1 kg/s: the floor's penalty acts
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "wrote design.h5" in out and "best chute.angle_deg" in out
    with h5py.File(tmp_path / "design.h5") as f:
        g = f["optimisation"]
        assert g.attrs["keys"] == "chute.angle_deg,wall.friction"
        assert g.attrs["n_simulations"] == 2 * 2 * 2 == len(f["runs"])  # 2 iterations of 2 pairs
        for key, (lo, hi) in bounds.items():
            path = g[key][:]
            assert path.shape == (2,) and np.all((lo <= path) & (path <= hi))
            assert g.attrs[f"{key}.lower"] == lo and g.attrs[f"{key}.upper"] == hi
            assert lo <= g.attrs[f"{key}.final"] <= hi and g.attrs[f"{key}.best"] in path
            assert np.all(np.isfinite(g[f"{key}.gradient"][:]))
        assert g["chute.angle_deg"][0] == 54.5 and g["wall.friction"][0] == 0.3  # the config's
        J, f_alone, q = g["objective"][:], g["value_objective"][:], g["value_throughput"][:]
        assert np.all((q > 0) & (q < 1.0)) and np.all(f_alone < J)  # both limits penalise
        # every perturbed run inside the bounds, each of its own angle and wall friction
        for run in f["runs"].values():
            assert 35.0 <= run.attrs["angle_deg"] <= 55.0
            assert 0.1 <= run_config(run.attrs["config_toml"]).wall.friction <= 0.5
    assert main(["plot", "design.h5", "--out", "figures"]) == 0


def test_variants_take_their_own_inflow_and_materials():
    """sweep.run_variants: cases of their own mass rate and wall friction in one batch; each
    runs its own inflow (its exits' release times are its inflow's, not the other's) and its
    Results carry its own config. In the column mode: this stream's 60 particles fit one of
    insert/stream's packets (80 at 0.05 kg/s), released alike at any higher rate."""
    from jaxchute import sweep
    from jaxchute.insertion import make_inflow

    cfg = load_config(SMALL, [s for s in CASE if s != "--set"] + ["chute.angle_deg=45", 'insertion.mode="column"'])
    variants = [
        (parameters.config_at(cfg, {"insertion.mass_rate": rate, "wall.friction": mu}), 0)
        for rate, mu in ((0.02, 0.2), (0.04, 0.4))
    ]
    results = sweep.run_variants(cfg, variants)
    inflows = [make_inflow(case, seed=0).release_time for case, _ in variants]
    for k, ((case, _), r) in enumerate(zip(variants, results)):
        assert run_config(r.config_toml) == case and r.n_exited > 10

        def gap(release):
            return np.max(np.min(np.abs(r.exit_release_time[:, None] - release[None, :]), axis=1))

        assert gap(inflows[k]) < 1e-6 and gap(inflows[1 - k]) > 1e-4
    assert np.max(inflows[0]) > 1.9 * np.max(inflows[1])  # the column twice as deep at half the rate


def test_throughput_of_a_constant_stream():
    """objective.throughput: n equal masses leaving evenly over T give M / T (their times'
    variance is T^2 (1 - 1/n^2) / 12), whatever the order; fewer than two exits give NaN."""
    import jax.numpy as jnp

    from jaxchute import objective as obj

    n, T, density = 1000, 0.4, 2500.0
    t = 0.3 + (np.arange(n) + 0.5) * T / n
    exits = obj.Exits(
        jnp.asarray(np.random.default_rng(0).permutation(t)),
        jnp.zeros((n, 3)),
        jnp.ones(n, bool),
        jnp.full(n, 1e-9),
        jnp.zeros(n, bool),
        jnp.asarray(0.5),
    )
    M = n * density * 1e-9
    np.testing.assert_allclose(float(obj.throughput(exits, density)), M / T / np.sqrt(1 - 1 / n**2), rtol=1e-5)
    one = exits._replace(exited=jnp.arange(n) == 0)
    assert np.isnan(float(obj.throughput(one, density)))


@pytest.mark.slow
def test_an_interrupted_design_resumes_to_the_same_results(tmp_path, monkeypatch, capsys):
    """tests/test_optimise_resume.py's check for --params: a Ctrl-C in the second iteration,
    then `jaxchute resume`, gives the results of an optimisation that never stopped, bit for bit."""
    from jaxchute import checkpoint as ck

    monkeypatch.chdir(tmp_path)
    argv = [
        "optimise",
        str(SMALL),
        "--params",
        "insertion.mass_rate,wall.friction",
        "--bounds",
        "insertion.mass_rate=0.01,0.03",
        "--bounds",
        "wall.friction=0.1,0.5",
        "--steps",
        "2",
        "--seeds",
        "0",
        *CASE,
        "--set",
        "chute.angle_deg=45",
        "--set",
        "optimise.n_perturbations=1",
    ]
    assert main([*argv, "--out", "whole.h5"]) == 0
    real, calls = est.smoothed_design, {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(est, "smoothed_design", interrupted)
    assert main([*argv, "--out", "cut.h5"]) == 130
    meta, state = ck.load(tmp_path / "cut.h5.checkpoint")
    assert meta["params"] == ["insertion.mass_rate", "wall.friction"] and state["descent"]["iteration"] == 1
    monkeypatch.setattr(est, "smoothed_design", real)
    capsys.readouterr()
    assert main(["resume", "cut.h5.checkpoint"]) == 0
    with h5py.File(tmp_path / "whole.h5") as a, h5py.File(tmp_path / "cut.h5") as b:
        ga, gb = a["optimisation"], b["optimisation"]
        assert sorted(ga) == sorted(gb) and dict(ga.attrs) == dict(gb.attrs)
        for name in ga:
            np.testing.assert_array_equal(ga[name][()], gb[name][()], err_msg=name)
        assert len(a["runs"]) == len(b["runs"]) == 4
