"""The stream inflow (insertion.mode = "stream") against what LIGGGHTS's insert/stream does (its
source, docs/physics.md "Inflow") and against the inflows LIGGGHTS recorded
(tests/data/liggghts/insert_*.csv); the keys that select and shape it. Host numpy only."""

import math
from pathlib import Path

import numpy as np
import pytest

from jaxchute.config import ConfigError, load_config
from jaxchute.insertion import insert_stream, make_inflow, release_step, stream_packets
from jaxchute.liggghts import write_deck

DATA = Path(__file__).resolve().parent / "data" / "liggghts"
LIGGGHTS_INFLOWS = sorted(DATA.glob("insert_*.csv"))  # independent LIGGGHTS runs (tests/data/README.md)
SEEDS = range(5)
STREAM = load_config(None)  # the default inflow: the stream
COLUMN = load_config(None, ['insertion.mode="column"'])
DIAMETERS = np.array([s.diameter for s in STREAM.species])
MASS = STREAM.material.density * np.pi / 6 * DIAMETERS**3  # one particle of each species (kg)


@pytest.fixture(scope="module")
def insertions():
    return {seed: insert_stream(STREAM, np.random.default_rng(seed)) for seed in SEEDS}


@pytest.fixture(scope="module")
def inflows():
    return {seed: make_inflow(STREAM, seed=seed) for seed in SEEDS}


def _packets(insertions):
    """(insertion steps, [indices of each packet in insertion order])."""
    steps = np.unique(insertions.insert_step)
    return steps, [np.flatnonzero(insertions.insert_step == s) for s in steps]


def _number_fractions():
    """The mass fractions as number fractions, written out here from the mass fractions."""
    share = np.array([s.mass_fraction for s in STREAM.species]) / MASS
    return share / share.sum()


# ---------------------------------------------------------------------------- what the source implies


def test_packets_come_every_extrude_length_over_v(insertions):
    ins, dt = STREAM.insertion, STREAM.run.dt
    insert_every, extrude = stream_packets(STREAM)
    # 0.01 m at 0.1 m/s is 0.1 s: 10000 steps of 1e-5 s; the volume is half a step's travel deeper,
    # so that LIGGGHTS's int((extrude + 1e-14) / (v dt)) is 10000 again
    assert insert_every == round(ins.extrude_length / (ins.velocity[2] * dt)) == 10000
    assert int((extrude + 1e-14) / (ins.velocity[2] * dt)) == insert_every
    for inserted in insertions.values():
        steps, _ = _packets(inserted)
        # the first at step 1, then every insert_every steps until all are in: 2000 particles at
        # 484.5 per packet need 5 packets
        np.testing.assert_array_equal(steps, 1 + insert_every * np.arange(5))


def test_packet_sizes_and_masses(insertions):
    dt, q = STREAM.run.dt, STREAM.insertion.mass_rate
    insert_every, _ = stream_packets(STREAM)
    per_packet = q * insert_every * dt / (_number_fractions() @ MASS)  # 484.5 particles of 10 g
    for inserted in insertions.values():
        _, packets = _packets(inserted)
        sizes = [len(p) for p in packets]
        assert all(n in (math.floor(per_packet), math.ceil(per_packet)) for n in sizes[:-1])
        assert sum(sizes) == STREAM.insertion.n_particles
        for p in packets[:-1]:
            # mass per packet = mass_rate * extrude_length / v_z, to within the rounding of the
            # count (half a particle) and of each species' count (less than one particle each)
            mass = MASS[inserted.species[p]].sum()
            assert abs(mass - q * insert_every * dt) <= MASS.sum()


def test_species_per_packet_as_the_exact_distribution(insertions):
    fractions = _number_fractions()
    for inserted in insertions.values():
        for p in _packets(inserted)[1]:
            counts = np.bincount(inserted.species[p], minlength=len(fractions))
            exact = len(p) * fractions
            # floor(n w_k) each, the remainder handed out one particle at a time
            assert np.all((counts == np.floor(exact)) | (counts == np.floor(exact) + 1))


def test_largest_species_placed_first(insertions):
    for inserted in insertions.values():
        for p in _packets(inserted)[1]:
            assert np.all(np.diff(inserted.diameter[p]) <= 0)  # the order of insertion


def test_centres_in_the_insertion_volume_and_released_as_they_reach_the_face(insertions, inflows):
    ins, dt = STREAM.insertion, STREAM.run.dt
    _, extrude = stream_packets(STREAM)
    v_step = ins.velocity[2] * dt
    for seed, inserted in insertions.items():
        x, y, depth = inserted.centre[:, 0], inserted.centre[:, 1], -inserted.centre[:, 2]
        r = inserted.diameter / 2
        assert np.all((depth >= r) & (depth <= extrude + r))  # r + u extrude behind the face
        assert np.all((x >= ins.face_x[0]) & (x <= ins.face_x[1]) & (y >= ins.face_y[0]) & (y <= ins.face_y[1]))
        steps = release_step(STREAM, inserted)
        # released in the step the centre reaches the face (depth / v_z dt whole steps later)
        np.testing.assert_array_equal(steps - inserted.insert_step, np.floor(depth / v_step + 1e-9).astype(int))
        inflow = inflows[seed]
        np.testing.assert_array_equal(inflow.release_time, np.sort(steps) * dt)
        behind = STREAM.chute.insertion_z - inflow.position[:, 2]
        assert np.all((behind >= 0) & (behind < v_step))  # released up to a step's travel behind the face


def test_the_waiting_particles_never_overlap(inflows):
    from scipy.spatial import cKDTree

    for inflow in inflows.values():
        start = inflow.position - inflow.release_time[:, None] * inflow.velocity  # at t = 0
        radius = inflow.diameter / 2
        pairs = cKDTree(start).query_pairs(DIAMETERS.max(), output_type="ndarray")
        gap = np.linalg.norm(start[pairs[:, 0]] - start[pairs[:, 1]], axis=1) - radius[pairs].sum(axis=1)
        assert gap.min() > 0.0


def test_mass_rate_of_the_full_packets(insertions):
    dt, q = STREAM.run.dt, STREAM.insertion.mass_rate
    insert_every, _ = stream_packets(STREAM)
    for inserted in insertions.values():
        _, packets = _packets(inserted)
        full = np.concatenate(packets[:-1])
        # the four full packets carry mass_rate for four periods: to within the rounding of
        # 4 x 484.5 particles (two) and of the species counts (one of each per packet)
        mass = MASS[inserted.species[full]].sum()
        assert abs(mass / (len(packets[:-1]) * insert_every * dt) - q) <= (2 + 4) * MASS.max() / (4 * 0.1)


# ---------------------------------------------------------------------------- against LIGGGHTS's runs


def _read_liggghts(path):
    d = np.genfromtxt(path, delimiter=",", names=True)
    species = np.argmin(np.abs(d["diameter_m"][:, None] - DIAMETERS[None, :]), axis=1)
    return {"release": d["t_release_s"], "species": species, "insert": d["t_insert_s"]}


def _release_stats(release, species):
    """Per species: first, last and mean release time (s)."""
    return np.array([[f(release[species == k]) for f in (np.min, np.max, np.mean)] for k in range(len(DIAMETERS))])


@pytest.fixture(scope="module")
def liggghts():
    assert len(LIGGGHTS_INFLOWS) >= 2, "tests/data/liggghts/insert_*.csv missing"
    return [_read_liggghts(p) for p in LIGGGHTS_INFLOWS]


def test_packets_as_liggghts_recorded_them(liggghts, insertions):
    dt = STREAM.run.dt
    insert_every, _ = stream_packets(STREAM)
    for run in liggghts:
        steps, sizes = np.unique(np.round(run["insert"] / dt).astype(int), return_counts=True)
        np.testing.assert_array_equal(steps, 1 + insert_every * np.arange(5))
        assert set(sizes[:-1]) <= {484, 485}
    last_liggghts = [np.count_nonzero(run["insert"] == run["insert"].max()) for run in liggghts]
    last_stream = [len(_packets(i)[1][-1]) for i in insertions.values()]
    # the last packet is what the random counts of the four before it leave: 60..64 in both
    assert set(last_liggghts) | set(last_stream) <= set(range(2000 - 4 * 485, 2000 - 4 * 484 + 1))


def _agreement(ours, theirs):
    """|difference of the seed means| and 3 combined SEs (each the seeds' std / sqrt(seeds)),
    per species and statistic, plus one time step (the release times are whole steps)."""
    ours, theirs = np.asarray(ours), np.asarray(theirs)
    se = np.hypot(ours.std(axis=0, ddof=1) / math.sqrt(len(ours)), theirs.std(axis=0, ddof=1) / math.sqrt(len(theirs)))
    return np.abs(ours.mean(axis=0) - theirs.mean(axis=0)), 3 * se + STREAM.run.dt


def test_release_times_per_species_match_liggghts(liggghts, inflows):
    theirs = [_release_stats(run["release"], run["species"]) for run in liggghts]
    ours = [_release_stats(f.release_time, f.species) for f in inflows.values()]
    diff, allowed = _agreement(ours, theirs)
    assert np.all(diff <= allowed), (diff, allowed)
    # the large beads leave later than the small ones, as in LIGGGHTS: r_L - r_S alone is 5 ms
    offset = np.array([s[1, 2] - s[0, 2] for s in ours])
    assert np.all(offset > 0.5e-3 / STREAM.insertion.velocity[2])


def test_the_column_does_not_match_liggghts(liggghts):
    # the yardstick above can fail: the column ends ~0.1 s earlier and has no species offset
    theirs = [_release_stats(run["release"], run["species"]) for run in liggghts]
    ours = [_release_stats(f.release_time, f.species) for f in (make_inflow(COLUMN, seed=s) for s in (0, 1))]
    diff, allowed = _agreement(ours, theirs)
    assert diff[1, 1] > allowed[1, 1] and diff[1, 2] > allowed[1, 2]  # last and mean release, large


# ---------------------------------------------------------------------------- the keys


def test_the_stream_is_the_default_inflow():
    assert STREAM.insertion.mode == "stream" and STREAM.insertion.extrude_length == 0.01


@pytest.mark.parametrize(
    "override, words",
    [
        ('insertion.mode="packets"', ("insertion.mode", "packets", '"stream", "column"')),
        ("insertion.extrude_length=0.004", ("insertion.extrude_length", "0.004", "3 largest radii")),
        ("insertion.extrude_length=-0.01", ("insertion.extrude_length", "-0.01", "> 0")),
    ],
)
def test_a_bad_inflow_key_is_a_one_line_config_error(override, words):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    message = str(e.value)
    assert "\n" not in message and all(w in message for w in words), message


def test_the_deck_inserts_with_the_same_packets(tmp_path):
    cfg = load_config(None, ["insertion.extrude_length=0.02"])
    insert_every, extrude = stream_packets(cfg)
    assert insert_every == 20000
    deck = write_deck(cfg, 30.0, 0, tmp_path).read_text()
    assert f"extrude_length {extrude!r}" in deck
    assert f"dump dins all custom {insert_every} ins_dump.txt" in deck


def test_cells_around_holds_every_sphere_within_a_side():
    """The spatial hash of the overlap tests: every centre closer than `side` to a point is among
    `around(point)` (else random sequential addition would let spheres overlap), and far ones are
    left out (else it would not be local)."""
    from jaxchute.insertion import _Cells

    rng = np.random.default_rng(5)
    side = 0.003
    centres = rng.uniform(-0.02, 0.02, (3000, 3))
    cells = _Cells(side)
    for k, c in enumerate(centres):
        cells.add(k, c)
    for point in rng.uniform(-0.02, 0.02, (200, 3)):
        around = set(cells.around(point))
        distance = np.linalg.norm(centres - point, axis=1)
        assert set(np.flatnonzero(distance < side)) <= around
        assert not around & set(np.flatnonzero(distance > 2 * np.sqrt(3) * side))
