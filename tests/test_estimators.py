"""The angle-derivative estimators of jaxchute.estimators: the forward-mode run from t = 0
equals central finite differences of whole runs (float64), its damping shrinks the tangents and
leaves the path alone, and the smoothed estimator is unbiased for the Gaussian-smoothed curve."""

from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxchute import estimators as est
from jaxchute.chunk import TangentDamping, damp_tangent, local_groups, zero_tangent
from jaxchute.config import load_config
from jaxchute.state import FLOWING, WAITING, State
from jaxchute.sweep import run_cases

# A very short chute (2 cm from the insertion face to the exit) at 45 degrees, 60 particles,
# dt 2e-5 s: the whole run takes ~3500 steps (0.07 s) and every particle leaves, so the set of
# exits is fixed and the pathwise derivative of the run is short enough to be exact and finite.
SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.toml"
# The column inflow: the case (and the central difference's error below) was measured with it.
OVERRIDES = [
    'run.precision="float64"',
    "run.dt=2e-5",
    "run.t_end=0.1",
    "chute.length=0.07",
    "insertion.n_particles=60",
    'insertion.mode="column"',
]
ANGLE = 45.0
H = 1e-4  # deg; the central difference's relative error on this case is ~1e-7 (measured at h and h/10)


@pytest.fixture(scope="module")
def config():
    return load_config(SMALL, OVERRIDES)


@pytest.fixture(scope="module")
def exact(config):
    return est.tangent_run(config, [(ANGLE, 0)], damping=0.0)[0]


@pytest.fixture(scope="module")
def differences(config):
    plus, minus = run_cases(config, [(ANGLE + H, 0), (ANGLE - H, 0)])
    return plus, minus


def test_forward_mode_run_is_the_plain_run(config, exact, differences):
    (plain,) = run_cases(config, [(ANGLE, 0)])
    assert exact.results.n_exited == plain.n_exited == 60 and exact.results.completed
    np.testing.assert_array_equal(exact.results.exit_time, plain.exit_time)


def test_forward_mode_equals_central_differences(config, exact, differences):
    plus, minus = differences
    assert plus.n_exited == minus.n_exited == 60
    # every particle's exit time: the same order in the three runs, derivative within 1e-4
    fd_time = (plus.exit_time - minus.exit_time) / (2 * H)
    np.testing.assert_allclose(exact.d_exit_time, fd_time, rtol=1e-4, atol=1e-4 * np.abs(fd_time).max())
    value, derivative = est.derivatives_of(exact, config)
    fp, fm = est.scalars_of(plus, config), est.scalars_of(minus, config)
    for name in est.SCALARS:
        fd = (fp[name] - fm[name]) / (2 * H)
        assert abs(derivative[name]) > 1e-6, name  # a real slope, far above the FD noise
        np.testing.assert_allclose(derivative[name], fd, rtol=1e-4, err_msg=name)
        np.testing.assert_allclose(value[name], est.scalars_of(exact.results, config)[name], rtol=1e-12)


def _state(position, velocity, rest, status, pairs, walls):
    """A State of N particles (position, velocity (N, 3)); spin, force and torque `rest`; contact
    histories of ones, `pairs` per particle row and `walls` per particle."""
    n = position.shape[0]
    return State(
        position=position,
        velocity=velocity,
        spin=rest,
        force=rest,
        torque=rest,
        pair={"history": jnp.ones((n, pairs, 3))},
        wall={"history": jnp.ones((n, walls, 3))},
        status=status,
        exit_time=jnp.zeros(n),
        exit_velocity=jnp.zeros((n, 3)),
        exit_position=jnp.zeros((n, 3)),
        step=jnp.zeros((), jnp.int32),
        n_rebuilds=jnp.zeros((), jnp.int32),
        fault_step=jnp.zeros((), jnp.int32),
        fault_particle=jnp.zeros((), jnp.int32),
        fault_speed=jnp.zeros(()),
        contact_peak=jnp.zeros((), jnp.int32),
        wall_peak=jnp.zeros((), jnp.int32),
        list_peak=jnp.zeros((), jnp.int32),
        facets=jnp.zeros((n, 0), jnp.int32),
        facet_reference=jnp.zeros((n, 3)),
        facet_peak=jnp.zeros((), jnp.int32),
        facet_pair_peak=jnp.zeros((), jnp.int32),
        facet_spill_peak=jnp.zeros((), jnp.int32),
    )


def test_damping_scales_the_tangent_and_not_the_state():
    x = jnp.arange(6.0).reshape(2, 3)
    state = _state(x, 2 * x, x, jnp.zeros(2, jnp.int32), pairs=1, walls=2)
    f = lambda s: damp_tangent(s, 0.25)
    out, tangent = jax.jvp(f, (state,), (zero_tangent(state).set(velocity=jnp.ones((2, 3)), exit_time=jnp.ones(2)),))
    np.testing.assert_array_equal(out.velocity, state.velocity)
    np.testing.assert_allclose(tangent.velocity, 0.25)
    np.testing.assert_allclose(tangent.exit_time, 1.0)  # exit records are never damped


def test_fluctuation_damping_keeps_the_local_mean_tangent():
    # six particles, two species, bins of 0.1 m along z: bin 0 holds particles 0, 1 (species 0)
    # and 2 (species 1), bin 1 holds 3 and 4 (species 0); particle 5 waits (not flowing)
    rng = np.random.default_rng(0)
    z = jnp.array([0.01, 0.05, 0.09, 0.12, 0.18, 0.02])
    position = jnp.stack([jnp.zeros(6), jnp.zeros(6), z], axis=1)
    status = jnp.array([FLOWING] * 5 + [WAITING], jnp.int32)
    zeros = jnp.zeros((6, 3))
    state = _state(position, zeros, zeros, status, pairs=2, walls=1)
    model = SimpleNamespace(domain=SimpleNamespace(exit_at=0.2), n_species=2)
    particles = SimpleNamespace(species=jnp.array([0, 0, 1, 0, 0, 1]))
    d = {k: jnp.asarray(rng.standard_normal((6, 3))) for k in ("position", "velocity", "spin", "force", "torque")}
    d_state = zero_tangent(state).set(**d, pair={"history": jnp.ones((6, 2, 3))})
    keep = 0.3
    members = {"fluctuation": [[0, 1, 2], [3, 4]], "species_fluctuation": [[0, 1], [2], [3, 4]]}
    for mode, groups in members.items():
        damping = TangentDamping(mode, 0.1)
        out, tangent = jax.jvp(
            lambda s: damp_tangent(s, keep, *local_groups(damping, model, s, particles)), (state,), (d_state,)
        )
        for k in d:
            np.testing.assert_array_equal(getattr(out, k), getattr(state, k))  # the state itself unchanged
            before, after = np.asarray(d[k]), np.asarray(getattr(tangent, k))
            for g in groups:
                mean = before[g].mean(axis=0)
                np.testing.assert_allclose(after[g].mean(axis=0), mean, rtol=1e-12, atol=1e-15)  # kept
                np.testing.assert_allclose(after[g] - mean, keep * (before[g] - mean), rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(after[5], keep * before[5], rtol=1e-12)  # not flowing: damped whole
        np.testing.assert_allclose(tangent.pair["history"], keep)  # contact histories: damped whole
    # one bin (bin length 0): the whole chute's flowing particles share one mean
    damping = TangentDamping("fluctuation", 0.0)
    _, tangent = jax.jvp(
        lambda s: damp_tangent(s, keep, *local_groups(damping, model, s, particles)), (state,), (d_state,)
    )
    v, after = np.asarray(d["velocity"]), np.asarray(tangent.velocity)
    np.testing.assert_allclose(after[:5] - v[:5].mean(0), keep * (v[:5] - v[:5].mean(0)), rtol=1e-12, atol=1e-15)


def test_fluctuation_mode_without_damping_is_the_exact_derivative(config, exact):
    # at damping 0 (keep = 1) the local means change nothing: the exact jvp, to rounding
    local = load_config(
        SMALL, [*OVERRIDES, 'optimise.tangent_damping_mode="species_fluctuation"', "optimise.tangent_damping_bin=0.01"]
    )
    (run,) = est.tangent_run(local, [(ANGLE, 0)], damping=0.0)
    np.testing.assert_array_equal(run.results.exit_time, exact.results.exit_time)
    scale = np.abs(exact.d_exit_time).max()
    np.testing.assert_allclose(run.d_exit_time, exact.d_exit_time, rtol=1e-9, atol=1e-9 * scale)
    np.testing.assert_allclose(
        run.d_exit_velocity, exact.d_exit_velocity, rtol=1e-9, atol=1e-9 * np.abs(exact.d_exit_velocity).max()
    )


@pytest.mark.slow
def test_damped_run_keeps_the_path_and_shrinks_the_derivative(config, exact):
    # damping at 1e4/s forgets the angle after ~0.1 ms (5 steps): the exit times' derivatives
    # (built over the ~0.07 s of flight) must shrink by far more than 10x; the path is the same.
    # Both rates in one batch: the undamped case of the batch is the run alone.
    undamped, damped = est.tangent_run(config, [(ANGLE, 0), (ANGLE, 0)], damping=[0.0, 1e4])
    np.testing.assert_array_equal(damped.results.exit_time, exact.results.exit_time)
    np.testing.assert_array_equal(undamped.d_exit_time, exact.d_exit_time)  # a case alone or in a batch
    assert np.abs(damped.d_exit_time).max() < 0.1 * np.abs(exact.d_exit_time).max()


def test_smoothed_estimator_is_unbiased_for_the_smoothed_curve(config, monkeypatch):
    # f(theta) = (theta - 40)^3 / 100: the smoothed curve's slope at theta is
    # f'(theta) + sigma^2 f'''(theta) / 2 = 3 (theta - 40)^2 / 100 + sigma^2 * 3 / 100
    def fake_run_cases(config, cases, progress=False, batch_size=None, **_):
        return [SimpleNamespace(angle=a) for a, _ in cases]

    monkeypatch.setattr(est.sw, "run_cases", fake_run_cases)
    monkeypatch.setattr(
        est,
        "scalars_of",
        lambda r, c: {"objective": (r.angle - 40) ** 3 / 100, "mean_exit_speed": 0.02 * r.angle, "throughput": 0.1},
    )
    sigma = 2.0
    e = est.smoothed(config, 30.0, seeds=range(50), sigma=sigma, n_pairs=200, rng=np.random.default_rng(1))
    expected = 3 * 10**2 / 100 + sigma**2 * 3 / 100
    assert e.n_simulations == 50 * 200 * 2
    # 1e4 samples: the estimate lies within 4 standard errors of the truth, and the error is honest
    assert abs(e.gradient["objective"] - expected) < 4 * e.error["objective"]
    assert e.error["objective"] < 0.02 * expected
    # a linear scalar: every pair's secant is its slope, so the estimate is exact, whatever the draws
    np.testing.assert_allclose(e.gradient["mean_exit_speed"], 0.02, rtol=1e-9)
    few = est.smoothed(config, 30.0, seeds=[0], sigma=sigma, n_pairs=3, rng=np.random.default_rng(2))
    np.testing.assert_allclose(few.gradient["mean_exit_speed"], 0.02, rtol=1e-9)
    assert few.error["mean_exit_speed"] < 1e-9


def test_alpha_blend_weights_by_variance_and_falls_back_when_biased():
    # agreeing estimates: inverse-variance weights (alpha = 4 / (4 + 1) for errors 1 and 2)
    g, se, alpha = est.alpha_blend((1.0, 1.0), (2.0, 2.0))
    assert alpha == pytest.approx(0.8)
    assert g == pytest.approx(0.8 * 1.0 + 0.2 * 2.0)
    assert se == pytest.approx(np.sqrt(0.8**2 * 1 + 0.2**2 * 4))  # 0.894: below either error
    # a first-order estimate 10 combined errors away (a damped, biased one): the zero-order alone
    assert est.alpha_blend((0.0, 0.001), (0.03, 0.003)) == (0.03, 0.003, 0.0)
    # no error measured for the first-order one (one seed): the zero-order alone
    assert est.alpha_blend((0.03, float("nan")), (0.03, 0.003)) == (0.03, 0.003, 0.0)
