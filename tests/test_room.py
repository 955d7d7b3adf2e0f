"""The lists' room a case learned, kept for its next runs (jaxchute/room.py), the contact
and neighbour lists' need seen by a run (`State.contact_peak` and `list_peak`,
`Capacities.seen_contacts`, `seen_pairs` and `fitted`), and
how a sweep's first cases spread over the devices (`driver.spread`)."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from jaxchute import driver, neighbors, periodic, periodic_bed, room, runtime
from jaxchute.chunk import Programs
from jaxchute.config import load_config
from jaxchute.model import build, case_inputs
from jaxchute.room import PAIRS_PER_PARTICLE, Capacities

SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.toml"
PERIODIC = Path(__file__).resolve().parents[1] / "configs" / "periodic.toml"
# a small periodic bed in float64: 60 beads falling onto the 286 spheres of the base, 5000 steps
BED = ["periodic.n_particles=60", "run.t_end=0.05", "run.record_every=500", 'run.precision="float64"']


@pytest.fixture(scope="module")
def bed():
    return load_config(PERIODIC, BED)


def _run(config, capacities=None, remember=False):
    """A driver run of the periodic bed on a Model of its own (its own compiled chunks)."""
    model = build(config)
    case = driver.Case(case_inputs(model, config.chute.angle_deg), periodic_bed.inflow(config, 0))
    (run,), grown = driver.run(
        model, [case], observe=periodic.profiles, capacities=capacities, programs=Programs(), remember=remember
    )
    return model, run, grown


@pytest.fixture(scope="module")
def learned(bed, tmp_path_factory):
    """A run from the first guess, its room kept in a cache folder of its own: (folder, model, run, capacities)."""
    folder = tmp_path_factory.mktemp("cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(runtime, "_folder", str(folder))
        return (folder, *_run(bed, remember=True))


def test_a_run_sees_the_contacts_its_steps_needed(learned):
    _, model, run, grown = learned
    assert run.fault is None and run.n_overflows == 0
    ((size, peak),) = grown.peaks  # a periodic bed: every particle in play, one size
    assert size == model.n and 0 < peak <= grown.contact_room(size)
    ((size, pairs),) = grown.pair_peaks
    assert size == model.n and peak <= pairs <= grown.list_sizes(size)[0]  # every touching pair is listed


def test_the_room_kept_is_the_fitted_room(bed, learned):
    folder, model, _, grown = learned
    kept = room.recall(folder, bed, [bed.chute.angle_deg])
    assert kept == dataclasses.replace(grown.fitted(), peaks=(), pair_peaks=(), wall_peaks=())


def test_room_for_the_peak_suffices_and_one_less_overflows(bed, learned):
    """The peak is the need: with exactly that room nothing overflows and every number is the
    same; with one place less the contact list overflows."""
    _, model, run, grown = learned
    ((size, peak),) = grown.peaks
    tight = dataclasses.replace(grown, contacts=((size, peak),))
    _, again, _ = _run(bed, tight)
    assert again.n_overflows == 0
    np.testing.assert_array_equal(again.state.position, run.state.position)
    np.testing.assert_array_equal(again.state.velocity, run.state.velocity)
    _, short, regrown = _run(bed, dataclasses.replace(grown, contacts=((size, peak - 1),)))
    assert short.n_overflows >= 1 and regrown.contact_room(size) > peak - 1
    np.testing.assert_array_equal(short.state.position, run.state.position)


def test_room_for_the_list_peak_suffices_and_one_less_overflows(bed, learned):
    """The same for the neighbour lists: room for exactly the most pairs they held changes no
    number; less room (a room is whole rows of neighbors.COMPACT_ROW) overflows, regrows and
    still changes no number."""
    _, model, run, grown = learned
    ((size, pairs),) = grown.pair_peaks
    _, again, _ = _run(bed, dataclasses.replace(grown, pairs=((size, pairs),)))
    assert again.n_overflows == 0
    np.testing.assert_array_equal(again.state.position, run.state.position)
    less = dataclasses.replace(grown, pairs=((size, pairs - neighbors.COMPACT_ROW),))
    assert less.list_sizes(size)[0] < pairs
    _, short, regrown = _run(bed, less)
    assert short.n_overflows >= 1 and regrown.list_sizes(size)[0] >= pairs
    np.testing.assert_array_equal(short.state.position, run.state.position)
    np.testing.assert_array_equal(short.state.velocity, run.state.velocity)


@pytest.fixture(scope="module")
def chute():
    """A short run of the small chute (its particles roll on the half-pipe, a listed wall) from
    the first guess: (config, run, capacities)."""
    config = load_config(SMALL, ["run.t_end=0.15", 'run.precision="float64"'])
    model = build(config)
    from jaxchute.insertion import make_inflow

    case = driver.Case(case_inputs(model, config.chute.angle_deg), make_inflow(config))
    (run,), grown = driver.run(model, [case], programs=Programs())
    return config, run, grown


def test_room_for_the_wall_peak_suffices_and_one_less_overflows(chute):
    """The walls' contact lists have a room of their own: with exactly the most particles that
    touched the half-pipe in a step nothing overflows and every number is the same; with one
    place less the list overflows, grows and still changes no number."""
    config, run, grown = chute
    assert run.fault is None and run.n_overflows == 0
    size, peak = max(grown.wall_peaks, key=lambda kept: kept[1])
    assert 0 < peak <= grown.wall_room(size) and peak < size  # the wall's own need, not the pairs'

    def rerun(room):
        model = build(config)
        case = driver.Case(case_inputs(model, config.chute.angle_deg), run.inflow)
        walls = dict(grown.wall_peaks) | {size: room}
        (again,), regrown = driver.run(
            model, [case], programs=Programs(), capacities=dataclasses.replace(grown, walls=tuple(walls.items()))
        )
        return again, regrown

    again, _ = rerun(peak)
    assert again.n_overflows == 0
    np.testing.assert_array_equal(again.state.position, run.state.position)
    short, regrown = rerun(peak - 1)
    assert short.n_overflows >= 1 and regrown.wall_room(size) > peak - 1
    np.testing.assert_array_equal(short.state.position, run.state.position)
    np.testing.assert_array_equal(short.state.velocity, run.state.velocity)


def test_a_wall_room_is_fitted_to_at_least_a_few_contacts():
    """A wall that no particle touched in a run (a bed's floor before a sphere slips through
    the base) keeps room for CONTACTS_AT_LEAST in the next, not one: each growth is a compilation."""
    caps = Capacities(n=2000, row=8, walls=((1024, 400), (2000, 900)))
    fitted = caps.seen_walls(1024, 0).seen_walls(2000, 400).seen_walls(64, 10).fitted(margin=1.25, slack=1.5)
    assert fitted.wall_room(1024) == room.CONTACTS_AT_LEAST
    assert fitted.wall_room(2000) == 500  # 2.25 x its need: a quarter above it
    assert fitted.wall_room(64) == 64  # 6.4 x its need, refitted, but not below min(size, CONTACTS_AT_LEAST)
    assert Capacities(n=2000, row=8).wall_room(2000) == Capacities(n=2000, row=8).contact_room(2000)


def test_fitted_keeps_rooms_that_fit_and_refits_the_others():
    caps = Capacities(n=300, row=8, contacts=((32, 64), (100, 400), (300, 60)))
    caps = caps.seen_contacts(100, 40).seen_contacts(100, 30).seen_contacts(300, 50).seen_contacts(128, 100)
    assert caps.peaks == ((100, 40), (128, 100), (300, 50))
    fitted = caps.fitted(margin=1.25, slack=2.0)
    assert fitted.contact_room(100) == 50  # 10 times its need: shrunk to a quarter above it
    assert fitted.contact_room(300) == 60  # within twice its need: kept (its programs are compiled)
    assert fitted.contact_room(128) == 128  # a first guess that held its need: kept
    assert fitted.contact_room(32) == 64  # not seen: as it was
    # the neighbour lists likewise (default room PAIRS_PER_PARTICLE per particle)
    caps = Capacities(n=320, row=8, pairs=((100, 1000),)).seen_pairs(100, 200).seen_pairs(320, 600)
    caps = caps.seen_pairs(32, 0)  # a chunk with no rebuild saw nothing
    assert caps.pair_peaks == ((100, 200), (320, 600))
    fitted = caps.fitted(margin=1.25, slack=2.0)
    assert dict(fitted.pairs)[100] == 250  # 5 times its need: a quarter above it
    # the list of every particle had room for the largest subset's list (1000 > the first guess),
    # which held its need within 2x: kept
    assert math.ceil(PAIRS_PER_PARTICLE * 320) < 1000 and fitted.list_sizes(320)[0] == 1000
    assert fitted.list_sizes(32)[0] == Capacities(n=320, row=8).list_sizes(32)[0]  # not seen: the first guess


def test_the_list_of_every_particle_holds_any_subsets_list_after_a_fit():
    # a dilute case whose whole list needed little: fitted to 15 pairs, less than the first guess
    # of a subset size it never saw (calibrate's second run of a 60-bead case stopped in
    # in_play.scatter: "a subset's list of 80 pairs does not fit the list of all particles (16)")
    fitted = Capacities(n=60, row=8).seen_pairs(60, 12).fitted()
    assert dict(fitted.pairs)[60] == 15
    whole = fitted.list_sizes(60)[0]
    assert all(fitted.list_sizes(m)[0] <= whole for m in range(1, 61))


def test_a_room_grown_past_one_and_a_half_times_its_need_is_refitted():
    """A contact list grows 2x on an overflow, so its room may end up to 2x its need; the contact
    law runs on every row, so a later run refits a room more than 1.5x its need (the paper case at
    15 degrees: 1001 for 541) and keeps one within it (its program is compiled)."""
    caps = Capacities(n=2000, row=29, contacts=((1024, 513), (2000, 1001)))
    fitted = caps.seen_contacts(1024, 443).seen_contacts(2000, 541).fitted()
    assert fitted.contact_room(2000) == math.ceil(1.25 * 541)
    assert fitted.contact_room(1024) == 513


def test_recall_what_was_remembered_whatever_the_seed(tmp_path):
    config = load_config(SMALL)
    caps = Capacities(n=60, row=7, pairs=((60, 300),), contacts=((32, 9), (60, 20))).seen_contacts(60, 8)
    room.remember(tmp_path, config, [45.0, 60.0], caps)
    other_seed = dataclasses.replace(config, insertion=dataclasses.replace(config.insertion, seed=7))
    got = room.recall(tmp_path, other_seed, [60.0, 45.0])
    assert got == Capacities(n=60, row=7, pairs=((60, 300),), contacts=((32, 9), (60, 10)))  # 20 > 2 x 8: refitted
    assert room.recall(tmp_path, config, [45.0]) is None  # other angles: another case
    assert room.recall(None, config, [45.0, 60.0]) is None  # no cache folder: nothing kept
    longer = load_config(SMALL, ["run.t_end=1.5"])
    assert room.recall(tmp_path, longer, [45.0, 60.0]) is None


def test_a_file_that_cannot_be_read_is_ignored(tmp_path):
    config = load_config(SMALL)
    path = tmp_path / room.SUBFOLDER / f"{room.case_key(config, [45.0])}.json"
    path.parent.mkdir(parents=True)
    path.write_text('{"n": 60, "row": ')
    assert room.recall(tmp_path, config, [45.0]) is None


def test_first_cases_alternate_over_the_devices():
    assert driver.spread(6, 2) == [0, 3, 1, 4, 2, 5]
    assert driver.spread(4, 1) == [0, 1, 2, 3]
    assert sorted(driver.spread(8, 4)) == list(range(8))
