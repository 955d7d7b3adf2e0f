"""Known-answer tests of jaxchute.observables (exit bins, S, S_w, noise floor)."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import jaxchute  # noqa: F401
except ImportError:  # not installed: run from the source tree
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxchute.observables import (
    ExitBins,
    exit_bins,
    noise_floor,
    segregation_intensity,
    segregation_intensity_weighted,
    sphere_volume,
    summarize_exits,
)

REFERENCE = Path(__file__).resolve().parent / "data"  # LIGGGHTS's runs (tests/data/README.md)


# ---------------------------------------------------------------- bin edges
def test_edges_start_at_first_exit_and_cover_last():
    t = np.array([0.63, 0.70, 0.81, 1.02])
    b = exit_bins(t, np.ones(4), np.ones(4, bool), 0.1)
    assert isinstance(b, ExitBins)
    np.testing.assert_allclose(b.edges, 0.63 + 0.1 * np.arange(5))
    assert b.n_bins == 4
    assert b.edges[-2] <= t.max() < b.edges[-1]
    np.testing.assert_array_equal(b.count, [2, 1, 0, 1])
    assert b.count.sum() == t.size


def test_last_exit_on_an_edge_gets_its_own_bin():
    # last exit exactly at t0 + 2 w: it opens a third bin instead of sitting on an open edge
    t = np.array([0.0, 0.25, 0.5])
    b = exit_bins(t, np.ones(3), np.zeros(3, bool), 0.25)
    np.testing.assert_array_equal(b.edges, [0.0, 0.25, 0.5, 0.75])
    np.testing.assert_array_equal(b.count, [1, 1, 1])  # inner edge -> upper bin


def test_edge_rounding_keeps_every_exit():
    rng = np.random.default_rng(3)
    w = 0.05
    t0 = 0.6362597
    t = t0 + w * rng.integers(0, 20, 500)  # many exits exactly on (rounded) edges
    t[0] = t0
    b = exit_bins(t, np.ones(t.size), rng.random(t.size) < 0.5, w)
    assert b.count.sum() == t.size
    assert b.edges[0] == t0 and b.edges[-2] <= t.max() < b.edges[-1]
    assert b.count[-1] > 0


def test_single_exit_and_explicit_t0():
    b = exit_bins([1.0], [2.0], [True], 0.05)
    np.testing.assert_allclose(b.edges, [1.0, 1.05])
    np.testing.assert_array_equal(b.count, [1])
    np.testing.assert_array_equal(b.phi_large, [1.0])
    b0 = exit_bins([0.12, 0.31], [1.0, 1.0], [True, False], 0.1, t0=0.0)
    np.testing.assert_allclose(b0.edges, [0.0, 0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(b0.count, [0, 1, 0, 1])


def test_exits_before_t0_are_left_out():
    b = exit_bins([0.05, 0.15, 0.25], [1, 1, 1], [1, 0, 1], 0.1, t0=0.1)
    np.testing.assert_allclose(b.edges, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(b.count, [1, 1])


def test_empty_input():
    b = exit_bins([], [], [], 0.05)
    assert b.n_bins == 0 and b.edges.shape == (0,)
    assert b.count.shape == b.volume.shape == b.phi_large.shape == (0,)
    b = exit_bins([], [], [], 0.05, t0=0.5)
    np.testing.assert_array_equal(b.edges, [0.5])
    assert math.isnan(segregation_intensity(b, 0.7))
    assert math.isnan(segregation_intensity_weighted(b, 0.7))
    assert all(math.isnan(x) for x in noise_floor([], [], [], 0.05, 0.7))
    s = summarize_exits([], [], [], 0.7, 0.05)
    assert math.isnan(s["segregation_intensity"]) and s["bins"].n_bins == 0


def test_bad_input():
    with pytest.raises(ValueError, match="same length"):
        exit_bins([0.1, 0.2], [1.0], [True, False], 0.05)
    with pytest.raises(ValueError, match="bin_width"):
        exit_bins([0.1], [1.0], [True], 0.0)
    with pytest.raises(ValueError, match="finite"):
        exit_bins([0.1, np.nan], [1.0, 1.0], [True, False], 0.05)


def test_bins_are_read_only():
    b = exit_bins([0.1, 0.2], [1.0, 1.0], [True, False], 0.05)
    with pytest.raises(ValueError):
        b.count[0] = 5


# ---------------------------------------------------------------- S and S_w known answers
@pytest.mark.parametrize("large", [True, False])
@pytest.mark.parametrize("phi_bar", [0.7, 0.3])
def test_one_species_only(large, phi_bar):
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0.5, 1.4, 300))
    d = np.full(t.size, 0.003 if large else 0.002)
    bins = exit_bins(t, sphere_volume(d), np.full(t.size, large), 0.05)
    phi = 1.0 if large else 0.0
    np.testing.assert_array_equal(bins.phi_large[bins.count > 0], phi)
    expect = abs(phi - phi_bar)
    assert segregation_intensity(bins, phi_bar) == pytest.approx(expect, abs=1e-15)
    assert segregation_intensity_weighted(bins, phi_bar) == pytest.approx(expect, abs=1e-15)
    # permuting labels of a single species changes nothing
    nf, nf_w = noise_floor(t, sphere_volume(d), np.full(t.size, large), 0.05, phi_bar, 20)
    assert nf == pytest.approx(expect) and nf_w == pytest.approx(expect)


def test_alternating_equal_volumes():
    # two exits per bin, one large one small, equal volumes: phi = 0.5 in every bin
    t = 0.01 + 0.1 * np.repeat(np.arange(6), 2) + np.tile([0.0, 0.05], 6)
    lg = np.tile([True, False], 6)
    bins = exit_bins(t, np.ones(t.size), lg, 0.1)
    np.testing.assert_array_equal(bins.count, 2)
    np.testing.assert_allclose(bins.phi_large, 0.5)
    assert segregation_intensity(bins, 0.7) == pytest.approx(0.2)
    assert segregation_intensity_weighted(bins, 0.7) == pytest.approx(0.2)
    assert segregation_intensity(bins, 0.5) == pytest.approx(0.0, abs=1e-15)


def test_all_large_first_then_all_small():
    # bins 0,1: large only (3 each); bins 2,3: small only (1 each). Volumes: large 8, small 1.
    t = np.array([0.0, 0.01, 0.02, 0.11, 0.12, 0.13, 0.21, 0.31])
    lg = np.array([1, 1, 1, 1, 1, 1, 0, 0], bool)
    v = np.where(lg, 8.0, 1.0)
    bins = exit_bins(t, v, lg, 0.1)
    np.testing.assert_array_equal(bins.count, [3, 3, 1, 1])
    np.testing.assert_allclose(bins.volume, [24, 24, 1, 1])
    np.testing.assert_array_equal(bins.phi_large, [1, 1, 0, 0])
    pb = 0.7
    assert segregation_intensity(bins, pb) == pytest.approx(math.sqrt((2 * 0.09 + 2 * 0.49) / 4))
    assert segregation_intensity_weighted(bins, pb) == pytest.approx(math.sqrt((48 * 0.09 + 2 * 0.49) / 50))
    # the perfectly segregated stream is far above the shuffled one
    nf, nf_w = noise_floor(t, v, lg, 0.1, pb, 200, seed=1)
    assert nf < segregation_intensity(bins, pb) + 1e-12
    assert nf_w > 0


def test_empty_bins_in_the_middle_are_excluded():
    # bins 0 and 3 filled; 1 and 2 empty
    t = np.array([0.0, 0.05, 0.31, 0.32])
    lg = np.array([True, True, False, True])
    v = np.array([1.0, 1.0, 1.0, 3.0])
    bins = exit_bins(t, v, lg, 0.1)
    np.testing.assert_array_equal(bins.count, [2, 0, 0, 2])
    np.testing.assert_array_equal(bins.volume, [2, 0, 0, 4])
    assert bins.phi_large[0] == 1.0 and bins.phi_large[3] == 0.75
    assert np.isnan(bins.phi_large[1]) and np.isnan(bins.phi_large[2])
    np.testing.assert_array_equal(bins.nonempty, [True, False, False, True])
    pb = 0.5
    assert segregation_intensity(bins, pb) == pytest.approx(math.sqrt((0.25 + 0.0625) / 2))
    assert segregation_intensity_weighted(bins, pb) == pytest.approx(math.sqrt((2 * 0.25 + 4 * 0.0625) / 6))


def test_phi_is_a_volume_fraction():
    # one large (d=3) and one small (d=2) in the same bin: phi = 27/35
    bins = exit_bins([0.0, 0.01], sphere_volume([0.003, 0.002]), [True, False], 0.05)
    assert bins.phi_large[0] == pytest.approx(27 / 35)


# ---------------------------------------------------------------- noise floor
def test_noise_floor_is_deterministic_and_permutes_pairs():
    rng = np.random.default_rng(5)
    n = 400
    t = np.sort(rng.uniform(0, 1, n))
    lg = rng.random(n) < 0.45
    v = sphere_volume(np.where(lg, 0.003, 0.002))
    a = noise_floor(t, v, lg, 0.05, 0.7, 50, seed=7)
    assert a == noise_floor(t, v, lg, 0.05, 0.7, 50, seed=7)
    assert a != noise_floor(t, v, lg, 0.05, 0.7, 50, seed=8)
    # the total large volume is conserved by every permutation, so with one bin only the
    # permuted phi equals the unpermuted one
    one = noise_floor(t, v, lg, 10.0, 0.7, 10)
    b1 = exit_bins(t, v, lg, 10.0)
    assert one[0] == pytest.approx(segregation_intensity(b1, 0.7))
    assert one[1] == pytest.approx(segregation_intensity_weighted(b1, 0.7))
    assert all(math.isnan(x) for x in noise_floor(t, v, lg, 0.05, 0.7, 0))


def test_summarize_exits_keys_and_values():
    t = np.array([0.0, 0.01, 0.02, 0.11, 0.12, 0.13, 0.21, 0.31])
    d = np.array([3, 3, 3, 3, 3, 2, 2, 2]) * 1e-3
    lg = d > 0.0025
    s = summarize_exits(t, d, lg, 0.7, 0.1, n_permutations=30)
    assert set(s) == {
        "segregation_intensity",
        "segregation_intensity_weighted",
        "segregation_noise_floor",
        "segregation_noise_floor_weighted",
        "bins",
    }
    bins = exit_bins(t, sphere_volume(d), lg, 0.1)
    assert s["segregation_intensity"] == segregation_intensity(bins, 0.7)
    assert s["segregation_intensity_weighted"] == segregation_intensity_weighted(bins, 0.7)
    assert (s["segregation_noise_floor"], s["segregation_noise_floor_weighted"]) == noise_floor(
        t, sphere_volume(d), lg, 0.1, 0.7, 30
    )
    np.testing.assert_array_equal(s["bins"].count, bins.count)


# ---------------------------------------------------------------- LIGGGHTS reference data
# the reference README's summary (tests/data/README.md): Eq. 5 with 0.05 s bins from the first exit, phi_bar 0.7
REF_TABLE = [
    ("exit_30_A.csv", 1997, 0.231, 0.059),
    ("exit_30_B.csv", 1996, 0.115, 0.047),
    ("exit_60_A.csv", 1933, 0.218, 0.050),
    ("exit_60_B.csv", 1941, 0.068, 0.036),
]


@pytest.mark.parametrize("name,n_exited,S,S_w", REF_TABLE)
def test_reference_liggghts_s_and_s_w(name, n_exited, S, S_w):
    path = REFERENCE / "liggghts" / name
    if not path.is_file():
        pytest.skip(f"LIGGGHTS reference data not found at {path} (tests/data/README.md)")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    t, d = data[:, 0], data[:, 2]
    assert t.size == n_exited
    lg = d > 0.0025  # 0.003 m = large
    bins = exit_bins(t, sphere_volume(d), lg, 0.05)
    assert bins.edges[0] == t.min()
    assert round(segregation_intensity(bins, 0.7), 3) == S
    assert round(segregation_intensity_weighted(bins, 0.7), 3) == S_w


def test_by_angle_means_and_spreads_over_seeds():
    from types import SimpleNamespace

    from jaxchute.observables import by_angle

    def run(angle, s, sw):
        return SimpleNamespace(
            angle_deg=angle,
            segregation_intensity=s,
            segregation_intensity_weighted=sw,
            segregation_noise_floor=0.1,
            segregation_noise_floor_weighted=0.05,
        )

    rows = by_angle([run(60, 0.2, 0.04), run(30, 0.1, 0.02), run(30, 0.3, 0.06), run(60, 0.2, 0.08)])
    assert [(r["angle_deg"], r["n_seeds"]) for r in rows] == [(30.0, 2), (60.0, 2)]
    assert rows[0]["S"] == pytest.approx(0.2) and rows[0]["S_spread"] == pytest.approx(np.sqrt(0.02))
    assert rows[1]["S_spread"] == 0.0 and rows[1]["S_w"] == pytest.approx(0.06)
    assert rows[1]["noise_floor"] == pytest.approx(0.1) and rows[1]["noise_floor_w_spread"] == 0.0
    (single,) = by_angle([run(45, 0.2, 0.04)])
    assert math.isnan(single["S_spread"])


def test_declarations_are_unique_and_complete():
    from jaxchute.observables import BY_ANGLE, OBSERVABLES, declared, stored

    names = [o.name for o in OBSERVABLES]
    symbols = [o.symbol for o in OBSERVABLES]
    assert len(set(names)) == len(names) and len(set(symbols)) == len(symbols)
    for o in OBSERVABLES:
        assert o.floor is None or declared(o.floor).stored, o.name
        assert not (o.in_table or o.per_angle) or o.stored, o.name  # a table shows what is kept
    assert set(BY_ANGLE.values()) <= {o.name for o in stored()}
    with pytest.raises(KeyError, match="declared: segregation_intensity"):
        declared("no_such")


def test_hard_values_of_the_unstored_observables():
    from jaxchute.observables import HostExits, declared

    t = np.array([0.5, 0.2, 0.9])
    v = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])
    ex = HostExits(t, np.full(3, 0.002), np.zeros(3, bool), 0.7, 0.1, velocity=v)
    assert declared("mean_exit_speed").hard(ex) == pytest.approx(8.0 / 3.0)
    assert declared("time_to_empty").hard(ex) == 0.9
    empty = HostExits(np.zeros(0), np.zeros(0), np.zeros(0, bool), 0.7, 0.1)
    assert math.isnan(declared("mean_exit_speed").hard(empty))
    assert math.isnan(declared("time_to_empty").hard(empty))
