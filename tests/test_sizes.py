"""Size distributions by mass (jaxchute/sizes.py) and the draw of the inflow's particles
(insertion.draw_particles): drawn diameters against the theory of each truncated distribution
(mass-weighted mean and standard deviation, the number CDF by a Kolmogorov-Smirnov test), the
bounds, the mass fractions of several species, the config's keys and checks, and the draw of
species of one diameter unchanged (the same random numbers as before distributions existed)."""

import math

import numpy as np
import pytest

from jaxchute import sizes
from jaxchute.config import (
    Config,
    ConfigError,
    Species,
    config_from_dict,
    config_to_toml,
    is_large,
    load_config,
    validate,
)
from jaxchute.config import tomllib as toml
from jaxchute.footprint import memory_estimate
from jaxchute.insertion import draw_particles, make_inflow, species_counts
from jaxchute.model import build

N_DRAW = 200_000  # particles per distribution: the standard errors below are ~0.2 % of sigma
SE = 5.0  # tolerances are 5 standard errors: a correct draw fails by chance with p < 1e-6
NORMAL = {"name": "n", "distribution": "normal", "diameter": 0.003, "sigma": 0.0003, "mass_fraction": 0.4}
LOGNORMAL = {"name": "ln", "distribution": "lognormal", "diameter": 0.0035, "sigma": 0.0006, "mass_fraction": 0.3}
UNIFORM = {"name": "u", "distribution": "uniform", "bounds": [0.0015, 0.0025], "mass_fraction": 0.3}
THREE = {"species": [UNIFORM, NORMAL, LOGNORMAL]}


def Phi(x):
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def phi(x):
    return math.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)


def _species(table):
    return config_from_dict({"species": [{**table, "mass_fraction": 1.0}]}).species[0]


def _weighted(d):
    """(mean, std, standard error of the mean, of the variance) of d weighted by mass (d^3);
    the errors by the delta method of a ratio estimator, with n_eff = (sum w)^2 / sum w^2."""
    w = d**3
    W = w.sum()
    mean = np.sum(w * d) / W
    dev2 = (d - mean) ** 2
    var = np.sum(w * dev2) / W
    return mean, math.sqrt(var), math.sqrt(np.sum(w**2 * dev2)) / W, math.sqrt(np.sum(w**2 * (dev2 - var) ** 2)) / W


def _check_moments(d, mean, std):
    m, s, se_mean, se_var = _weighted(d)
    assert abs(m - mean) < SE * se_mean, (m, mean, se_mean)
    assert abs(s**2 - std**2) < SE * se_var, (s, std, se_var)


def _lognormal_moment(mu, s, lo, hi, k):
    """E[d^k] of a log-normal(mu, s) truncated to [lo, hi] (closed form)."""
    a, b = (math.log(lo) - mu) / s, (math.log(hi) - mu) / s
    return math.exp(k * mu + 0.5 * (k * s) ** 2) * (Phi(b - k * s) - Phi(a - k * s)) / (Phi(b) - Phi(a))


def test_normal_by_mass_mean_and_std():
    s = _species(NORMAL)
    assert s.bounds == pytest.approx((0.003 - 3 * 0.0003, 0.003 + 3 * 0.0003), rel=1e-15)  # +-3 sigma, as LIGGGHTS
    d = sizes.draw_diameters(s, np.random.default_rng(1), N_DRAW)
    assert d.min() >= s.bounds[0] and d.max() <= s.bounds[1]
    # a normal truncated at +-3 sigma: mean mu, variance sigma^2 (1 - 2 * 3 phi(3) / (2 Phi(3) - 1))
    _check_moments(d, 0.003, 0.0003 * math.sqrt(1 - 6 * phi(3) / (2 * Phi(3) - 1)))


def test_lognormal_by_mass_mean_and_std():
    s = _species(LOGNORMAL)
    mu, sd = sizes.lognormal_parameters(0.0035, 0.0006)
    # untruncated, these are the mean and std by mass: exp(mu + s^2/2) and its sqrt(e^s^2 - 1)
    assert math.exp(mu + sd**2 / 2) == pytest.approx(0.0035, rel=1e-14)
    assert math.exp(mu + sd**2 / 2) * math.sqrt(math.expm1(sd**2)) == pytest.approx(0.0006, rel=1e-12)
    lo, hi = s.bounds
    assert (lo, hi) == pytest.approx((math.exp(mu - 3 * sd), math.exp(mu + 3 * sd)), rel=1e-15)
    d = sizes.draw_diameters(s, np.random.default_rng(2), N_DRAW)
    assert d.min() >= lo and d.max() <= hi
    m1, m2 = (_lognormal_moment(mu, sd, lo, hi, k) for k in (1, 2))
    _check_moments(d, m1, math.sqrt(m2 - m1**2))
    # by number, d^-3 q3: the mean particle volume is 1 / E_mass[d^-3]
    assert sizes.mean_cube(s) == pytest.approx(1 / _lognormal_moment(mu, sd, lo, hi, -3), rel=1e-10)


def test_uniform_by_mass_mean_and_std():
    s = _species(UNIFORM)
    assert s.diameter == 0.002  # the mean by mass, the middle of the bounds
    d = sizes.draw_diameters(s, np.random.default_rng(3), N_DRAW)
    assert d.min() >= 0.0015 and d.max() <= 0.0025
    _check_moments(d, 0.002, 0.001 / math.sqrt(12))
    # by number the density is ~ d^-3: E_num[d^3] = 2 lo^2 hi^2 / (lo + hi)
    assert sizes.mean_cube(s) == pytest.approx(2 * 0.0015**2 * 0.0025**2 / 0.004, rel=1e-12)


@pytest.mark.parametrize("table", [NORMAL, LOGNORMAL, UNIFORM, {**NORMAL, "bounds": [0.0028, 0.004]}])
def test_number_distribution_kolmogorov_smirnov(table):
    """The drawn diameters follow the number CDF F(d) = int_lo^d q3/x^3 / int_lo^hi q3/x^3
    (numerical quadrature of the config's q3, independent of the draw's rejection sampling)."""
    stats = pytest.importorskip("scipy.stats")
    integrate = pytest.importorskip("scipy.integrate")
    s = _species(table)
    lo, hi = s.bounds
    if s.distribution == "normal":
        q3 = lambda x: phi((x - s.diameter) / s.sigma)
    elif s.distribution == "lognormal":
        mu, sd = sizes.lognormal_parameters(s.diameter, s.sigma)
        q3 = lambda x: phi((math.log(x) - mu) / sd) / x
    else:
        q3 = lambda x: 1.0
    total = integrate.quad(lambda x: q3(x) / x**3, lo, hi, epsabs=0, epsrel=1e-12)[0]
    cdf = np.vectorize(
        lambda d: integrate.quad(lambda x: q3(x) / x**3, lo, min(max(d, lo), hi), epsrel=1e-10)[0] / total
    )
    d = sizes.draw_diameters(s, np.random.default_rng(4), 5000)
    # seeded, so the p-value is one number; a draw by mass instead of by number gives p < 1e-30
    assert stats.kstest(d, cdf).pvalue > 1e-3


def test_asymmetric_bounds_truncate_the_normal():
    s = _species({**NORMAL, "bounds": [0.0028, 0.004]})
    d = sizes.draw_diameters(s, np.random.default_rng(5), N_DRAW)
    assert d.min() >= 0.0028 and d.max() <= 0.004
    a, b = (0.0028 - 0.003) / 0.0003, (0.004 - 0.003) / 0.0003
    z = Phi(b) - Phi(a)
    mean = 0.003 + 0.0003 * (phi(a) - phi(b)) / z  # the truncated normal's moments
    var = 0.0003**2 * (1 + (a * phi(a) - b * phi(b)) / z - ((phi(a) - phi(b)) / z) ** 2)
    _check_moments(d, mean, math.sqrt(var))
    assert sizes.mean_by_mass(s, lambda x: x) == pytest.approx(mean, rel=1e-12)


def test_three_species_mass_fractions_and_bounds():
    cfg = config_from_dict(THREE)
    n = 60_000
    species, d = draw_particles(cfg, np.random.default_rng(6), n)
    counts = np.bincount(species, minlength=3)
    np.testing.assert_array_equal(counts, species_counts(cfg, n))
    mass = d**3
    for k, s in enumerate(cfg.species):
        lo, hi = s.bounds
        assert d[species == k].min() >= lo and d[species == k].max() <= hi
        # the fraction's spread: the species' summed mass varies by sqrt(n_k) std(d^3) (counts
        # are fixed), and the counts round by at most one particle
        se = math.sqrt(counts[k]) * mass[species == k].std() / mass.sum()
        assert abs(mass[species == k].sum() / mass.sum() - s.mass_fraction) < SE * se + hi**3 / mass.sum()


def test_species_of_one_diameter_draw_as_before():
    """The paper case's draw is the permutation of the counts and nothing else: the inflow of
    every existing config (and so its runs) is unchanged."""
    cfg = load_config()
    rng, old = np.random.default_rng(11), np.random.default_rng(11)
    species, d = draw_particles(cfg, rng, 2000)
    # 0.3 / 0.7 by mass of 2 and 3 mm beads: 2000 * (0.3 / 2^3) / (0.3 / 2^3 + 0.7 / 3^3) = 1182.1
    expected = old.permutation(np.repeat([0, 1], [1182, 818]))
    np.testing.assert_array_equal(species, expected)
    np.testing.assert_array_equal(d, np.array([0.002, 0.003])[expected])
    assert rng.bit_generator.state == old.bit_generator.state


def test_inflow_of_a_distribution_is_seeded_and_carries_the_expected_mass():
    cfg = config_from_dict({**THREE, "insertion": {"n_particles": 1000, "mode": "column"}})  # a column 2 cm deep
    a, b, c = make_inflow(cfg, seed=0), make_inflow(cfg, seed=0), make_inflow(cfg, seed=1)
    np.testing.assert_array_equal(a.diameter, b.diameter)
    assert not np.array_equal(np.sort(a.diameter), np.sort(c.diameter))
    # the column's depth, and so the release of the last particle, follows the expected mass
    expected_mass = 2500 * math.pi / 6 * sum(k * sizes.mean_cube(s) for k, s in zip(species_counts(cfg), cfg.species))
    depth = 0.1 * expected_mass / 0.1
    for f in (a, c):
        assert depth - 2 * f.diameter.max() < f.release_time.max() * 0.1 < depth


def test_stream_packets_of_a_distribution_carry_the_mass_rate():
    """insert/stream's packets hold mass_rate * period on average (its counts follow the expected
    particle masses): the full packets' mean mass against it, within 4 standard errors of that
    mean (packet to packet, ~20 packets)."""
    from jaxchute.insertion import insert_stream, stream_packets

    cfg = config_from_dict({**THREE, "insertion": {"n_particles": 10000}})
    inserted = insert_stream(cfg, np.random.default_rng(3))
    steps, where = np.unique(inserted.insert_step, return_inverse=True)
    mass = np.bincount(where, weights=2500 * math.pi / 6 * inserted.diameter**3)[:-1]  # the last is partial
    insert_every, _ = stream_packets(cfg)
    expected = cfg.insertion.mass_rate * insert_every * cfg.run.dt
    assert len(mass) >= 15
    assert abs(mass.mean() - expected) <= 4 * mass.std(ddof=1) / math.sqrt(len(mass))


def test_largest_possible_diameter_sets_the_cutoff_and_smallest_the_skin():
    cfg = config_from_dict({**THREE, "insertion": {"n_particles": 100}})
    lo, hi = 0.0015, cfg.species[2].bounds[1]
    assert (sizes.smallest(cfg.species), sizes.largest(cfg.species)) == (lo, hi)
    grid = build(cfg).domain.grid
    assert grid.skin == pytest.approx(lo / 2, rel=1e-15)
    assert grid.cutoff == pytest.approx(hi + lo / 2, rel=1e-15)
    # the memory estimate's cells follow the same cutoff: the bounds as two species of one
    # diameter give the same cells where the mean masses (the column) agree to within a cell
    ends = config_from_dict(
        {
            "species": [
                {"name": "lo", "diameter": lo, "mass_fraction": 0.5},
                {"name": "hi", "diameter": hi, "mass_fraction": 0.5},
            ],
            "insertion": {"n_particles": 100},
        }
    )
    assert memory_estimate(cfg)["cells"] == pytest.approx(memory_estimate(ends)["cells"], rel=0.05)


def test_round_trip_and_overrides():
    cfg = config_from_dict(THREE)
    assert config_from_dict(toml.loads(config_to_toml(cfg))) == cfg
    by_hand = Species("n", 0.003, 1.0, distribution="normal", sigma=0.0003)  # bounds left to their default
    assert (
        validate(Config(species=(by_hand,))).species
        == config_from_dict({"species": [{**NORMAL, "mass_fraction": 1.0}]}).species
    )
    c = load_config(
        overrides=[
            'species.1.distribution="lognormal"',
            "species.1.sigma=0.0002",
            "species.1.bounds=[0.0025, 0.0036]",
        ]
    )
    assert c.species[1].distribution == "lognormal" and c.species[1].bounds == (0.0025, 0.0036)


def test_large_diameter_threshold():
    cfg = config_from_dict({**THREE, "analysis": {"large_diameter": 0.0025}})
    np.testing.assert_array_equal(
        is_large(cfg, [0, 1, 2, 1], [0.0024, 0.0025, 0.003, 0.0021]), [False, True, True, False]
    )
    two = load_config(overrides=["analysis.large_diameter=0.0025"])
    species, d = draw_particles(two, np.random.default_rng(0), 100)
    np.testing.assert_array_equal(is_large(two, species, d), is_large(load_config(), species, d))


@pytest.mark.parametrize(
    "species, analysis, parts",
    [
        ([{**NORMAL, "mass_fraction": 1.0, "sigma": 0.0}], {}, ["species.0.sigma", "sigma > 0"]),
        ([{**NORMAL, "mass_fraction": 1.0, "sigma": 0.0011}], {}, ["species.0.sigma", "not positive", "bounds"]),
        (
            [{k: v for k, v in NORMAL.items() if k != "sigma"} | {"mass_fraction": 1.0}],
            {},
            ["species.0.sigma", "missing"],
        ),
        ([{**NORMAL, "mass_fraction": 1.0, "bounds": [0.0031, 0.004]}], {}, ["species.0.bounds", "lo <= diameter"]),
        ([{**NORMAL, "mass_fraction": 1.0, "bounds": [-0.001, 0.004]}], {}, ["species.0.bounds", "0 < lo"]),
        ([{**NORMAL, "mass_fraction": 1.0, "bounds": [0.004, 0.002]}], {}, ["species.0.bounds", "lo < hi"]),
        ([{**NORMAL, "mass_fraction": 1.0, "distribution": "gamma"}], {}, ["species.0.distribution", '"lognormal"']),
        ([{"name": "a", "diameter": 0.002, "mass_fraction": 1.0, "sigma": 1e-4}], {}, ["species.0.sigma", "constant"]),
        ([{**UNIFORM, "mass_fraction": 1.0, "sigma": 1e-4}], {}, ["species.0.sigma", "no meaning"]),
        ([{**UNIFORM, "mass_fraction": 1.0, "diameter": 0.0021}], {}, ["species.0.diameter", "(lo + hi) / 2"]),
        ([{"name": "u", "distribution": "uniform", "mass_fraction": 1.0}], {}, ["species.0.bounds", "missing"]),
        (None, {"large_diameter": 0.0025, "large_species": "large"}, ["large_species", "large_diameter", "one of"]),
        (None, {"large_diameter": 0.0035}, ["analysis.large_diameter", "0.0035", "<= 0.003"]),
        (None, {"large_diameter": 0.002}, ["analysis.large_diameter", "0.002 < large_diameter"]),
    ],
)
def test_bad_distributions_are_refused_in_one_line(species, analysis, parts):
    d = {"analysis": analysis} if species is None else {"species": species, "analysis": analysis}
    with pytest.raises(ConfigError) as e:
        config_from_dict(d)
    message = str(e.value)
    assert "\n" not in message
    for p in parts:
        assert p in message, (p, message)


def test_time_step_and_chute_checks_use_the_bounds():
    wide = {**NORMAL, "mass_fraction": 1.0, "bounds": [0.0003, 0.004]}
    with pytest.raises(ConfigError, match=r"run.dt.*species.0.bounds\[0\] = 0.0003"):
        config_from_dict({"species": [wide]})
    with pytest.raises(ConfigError, match=r"chute.radius.*species.0.bounds\[1\] = 0.0039"):
        config_from_dict({"species": [{**NORMAL, "mass_fraction": 1.0}], "chute": {"radius": 0.0035}})
