"""The smooth objectives of jaxchute.objective: each equals its hard version (observables.py) as
the smoothing goes to zero, on hand-built exits and on a real small run's; they are smooth."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxchute import engine as sim
from jaxchute import objective as obj
from jaxchute.config import load_config
from jaxchute.observables import exit_bins, segregation_intensity, segregation_intensity_weighted, sphere_volume

jax.config.update("jax_enable_x64", True)

SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.toml"
PHI_BAR = 0.7


def _exits(t, diameter, large, exited=None, velocity=None):
    t = jnp.asarray(t, jnp.float64)
    n = t.shape[0]
    exited = np.ones(n, bool) if exited is None else np.asarray(exited)
    velocity = np.zeros((n, 3)) if velocity is None else velocity
    return obj.Exits(
        jnp.where(exited, t, jnp.nan),
        jnp.asarray(velocity, jnp.float64),
        jnp.asarray(exited),
        jnp.asarray(sphere_volume(diameter)),
        jnp.asarray(large),
        jnp.asarray(PHI_BAR),
    )


def _hard(t, diameter, large, bin_width):
    bins = exit_bins(t, sphere_volume(diameter), large, bin_width)
    return segregation_intensity(bins, PHI_BAR), segregation_intensity_weighted(bins, PHI_BAR), bins.n_bins


@pytest.fixture(scope="module")
def hand_built():
    """40 exits over 0.37 s with an empty bin in the middle, two bins of one particle each."""
    rng = np.random.default_rng(3)
    t = np.concatenate([rng.uniform(0.1003, 0.1497, 18), [0.1612], rng.uniform(0.2508, 0.3493, 20), [0.4675]])
    large = rng.random(t.size) < 0.6
    diameter = np.where(large, 0.003, 0.002)
    return rng.permutation(t), diameter, large


# Relative differences below 1e-12 at smoothing 1e-9 s: the nearest exit is 3e-4 s (3e5 sigma)
# from an edge, so every membership is 0 or 1 to float64 precision and only the soft first exit
# (within sigma log(n) = 4e-9 s of the min, moving no exit across an edge) differs.
@pytest.mark.parametrize("bin_width", [0.05, 0.1])
def test_smooth_equals_hard_in_the_limit_on_hand_built_exits(hand_built, bin_width):
    t, diameter, large = hand_built
    s_hard, sw_hard, n_bins = _hard(t, diameter, large, bin_width)
    assert 0.05 < sw_hard < s_hard  # the single-particle bins weigh in S, not in S_w
    exits = _exits(t, diameter, large)
    for extra in (0, 3):  # bins past the last exit are empty and weigh nothing
        s = obj.segregation_intensity(exits, bin_width, 1e-9, n_bins + extra)
        sw = obj.segregation_intensity_weighted(exits, bin_width, 1e-9, n_bins + extra)
        assert float(s) == pytest.approx(s_hard, rel=1e-12)
        assert float(sw) == pytest.approx(sw_hard, rel=1e-12)


def test_the_smooth_values_converge_as_the_smoothing_shrinks(hand_built):
    t, diameter, large = hand_built
    s_hard, sw_hard, n_bins = _hard(t, diameter, large, 0.05)
    exits = _exits(t, diameter, large)
    errors = [
        [abs(float(f(exits, 0.05, sigma, n_bins)) - hard) for sigma in (1e-2, 1e-3, 1e-4, 1e-5)]
        for f, hard in ((obj.segregation_intensity, s_hard), (obj.segregation_intensity_weighted, sw_hard))
    ]
    for e in errors:
        assert e[0] > 1e-3  # the default smoothing visibly smooths
        assert e[-1] < 1e-8 and all(a >= b for a, b in zip(e, e[1:]))


@pytest.mark.slow
def test_a_fixed_start_holds_the_grid(hand_built):
    t, diameter, large = hand_built
    s_hard, sw_hard, n_bins = _hard(t, diameter, large, 0.05)
    exits = _exits(t, diameter, large)
    sw = obj.segregation_intensity_weighted(exits, 0.05, 1e-9, n_bins, t0=float(t.min()))
    assert float(sw) == pytest.approx(sw_hard, rel=1e-12)
    # the grid of a given t0 does not move with the exits: d S_w / d t_p is the same with and
    # without moving the first exit only when t0 is fixed
    g = jax.grad(lambda tt: obj.segregation_intensity_weighted(exits._replace(time=tt), 0.05, 1e-3, n_bins, t0=0.1))(
        exits.time
    )
    first = int(np.argmin(t))
    g_soft = jax.grad(lambda tt: obj.segregation_intensity_weighted(exits._replace(time=tt), 0.05, 1e-3, n_bins))(
        exits.time
    )
    assert abs(float(g[first] - g_soft[first])) > 1e-3


def test_particles_that_did_not_exit_count_nowhere(hand_built):
    t, diameter, large = hand_built
    s_hard, sw_hard, n_bins = _hard(t, diameter, large, 0.05)
    exited = np.concatenate([np.ones(t.size, bool), np.zeros(5, bool)])
    exits = _exits(
        np.concatenate([t, np.full(5, np.nan)]),
        np.concatenate([diameter, np.full(5, 0.003)]),
        np.concatenate([large, np.ones(5, bool)]),
        exited,
    )
    f = lambda tt: obj.segregation_intensity_weighted(exits._replace(time=tt), 0.05, 1e-9, n_bins)  # noqa: E731
    time = jnp.where(exits.exited, exits.time, 0.0)
    assert float(f(time)) == pytest.approx(sw_hard, rel=1e-12)
    assert np.all(np.isfinite(np.asarray(jax.grad(f)(time))))


def test_the_derivative_is_smooth_and_matches_finite_differences(hand_built):
    t, diameter, large = hand_built
    _, _, n_bins = _hard(t, diameter, large, 0.05)
    exits = _exits(t, diameter, large)
    shift = jnp.asarray(np.random.default_rng(0).normal(size=t.size))
    for f in (obj.segregation_intensity, obj.segregation_intensity_weighted):
        g = lambda a: f(exits._replace(time=exits.time + a * shift), 0.05, 0.01, n_bins)  # noqa: E731
        _, d = jax.jvp(g, (0.0,), (1.0,))
        # h = 1e-7 s: the derivative is a sum of per-exit terms of order 1/sigma that cancel to 1e-2,
        # so the truncation error (h/sigma)^2 x 100 / 1e-2 ~ 1e-8 relative; round-off 1e-16 / h ~ 1e-9
        h = 1e-7
        fd = (g(h) - g(-h)) / (2 * h)
        assert abs(float(d)) > 1e-2
        assert float(d) == pytest.approx(float(fd), rel=1e-6)


def test_speed_and_time_to_empty():
    t = np.array([0.3, 0.5, 0.45, 0.2])
    velocity = np.array([[0, 0, 1.0], [0.3, 0.4, 0], [0, 0, 2.0], [9.0, 9.0, 9.0]])
    exits = _exits(t, np.full(4, 0.002), np.ones(4, bool), exited=[True, True, True, False], velocity=velocity)
    assert float(obj.mean_exit_speed(exits)) == pytest.approx((1.0 + 0.5 + 2.0) / 3, rel=1e-14)
    assert float(obj.time_to_empty(exits, 1e-6)) == pytest.approx(0.5, rel=1e-10)
    assert 0.5 < float(obj.time_to_empty(exits, 0.01)) < 0.5 + 0.01 * np.log(3)
    assert float(obj.soft_min_time(exits, 1e-6)) == pytest.approx(0.3, rel=1e-10)
    with pytest.raises(ValueError, match="mean_exit_speed"):
        obj.objective("segregation", 0.05, 0.01, 4)


@pytest.mark.slow
def test_smooth_equals_hard_on_a_real_run():
    """The small chute of tests/test_run.py, one seed at 45 degrees: its S and S_w of engine.collect."""
    config = load_config(
        SMALL,
        [
            'run.precision="float64"',
            "run.dt=2e-5",
            "run.t_end=0.12",
            "run.record_every=500",
            "chute.length=0.09",
            "analysis.bin_width=0.01",
        ],
    )
    r = sim.simulate(config, angle_deg=45.0, seed=0)
    assert r.n_exited > 30
    diameters = np.array([s.diameter for s in config.species])
    large = r.exit_species == len(diameters) - 1
    exits = _exits(r.exit_time, diameters[r.exit_species], large)._replace(
        phi_bar=jnp.asarray(r.extra_attrs["phi_bar"])
    )
    n_bins = obj.bins_needed(r.exit_time, 0.01)
    assert n_bins >= 3
    gap = np.min(
        np.abs((r.exit_time - r.exit_time.min()) / 0.01 - np.round((r.exit_time - r.exit_time.min()) / 0.01))[1:]
    )
    # sigma = 1e-9 s is far below the nearest exit's distance to an inner edge (gap * 0.01 s)
    assert gap * 0.01 > 1e-6
    s = obj.segregation_intensity(exits, 0.01, 1e-9, n_bins)
    sw = obj.segregation_intensity_weighted(exits, 0.01, 1e-9, n_bins)
    assert float(s) == pytest.approx(r.segregation_intensity, rel=1e-10)
    assert float(sw) == pytest.approx(r.segregation_intensity_weighted, rel=1e-10)
    speed = np.linalg.norm(r.exit_velocity, axis=1).mean()
    v = jnp.asarray(r.exit_velocity)
    assert float(obj.mean_exit_speed(exits._replace(velocity=v))) == pytest.approx(speed, rel=1e-12)


def test_every_declared_smooth_twin_tends_to_its_hard_value(hand_built):
    """Each observable of OBSERVABLES with a smooth twin: objective(name) at smoothing 1e-9 s
    equals the declaration's hard value on the same exits."""
    from jaxchute.observables import OBJECTIVES, OBSERVABLES, HostExits

    t, diameter, large = hand_built
    velocity = np.random.default_rng(4).normal(size=(t.size, 3))
    host = HostExits(t, diameter, large, PHI_BAR, 0.05, velocity=velocity, n_permutations=0)
    exits = _exits(t, diameter, large, velocity=velocity)
    twins = [o for o in OBSERVABLES if o.smooth]
    assert [o.name for o in twins] == list(OBJECTIVES) and len(twins) >= 4
    for o in twins:
        smooth = float(obj.objective(o.name, 0.05, 1e-9, host.bins.n_bins)(exits))
        assert smooth == pytest.approx(o.hard(host), rel=1e-8), o.name
    with pytest.raises(ValueError, match="one of segregation_intensity"):
        obj.objective("segregation_noise_floor", 0.05, 1e-9, 4)
