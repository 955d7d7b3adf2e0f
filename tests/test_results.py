"""Round trip and atomicity of the HDF5 results file (jaxchute.results)."""

import math
import os
import sys
from datetime import datetime
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

try:
    import jaxchute  # noqa: F401
except ImportError:  # not installed: run from the source tree
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxchute import results as R
from jaxchute.observables import exit_bins, sphere_volume, summarize_exits
from jaxchute.outputs import Output, OutputError
from jaxchute.results import Results, load_group, load_results, write_results


def fake_results(n=50, T=7, seed=0, angle=30.0, with_extra=True):
    """A duck-typed engine Results made of numpy arrays."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.6, 1.4, n))
    species = rng.integers(0, 2, n)
    d = np.where(species == 1, 0.003, 0.002)
    summary = summarize_exits(t, d, species == 1, 0.7, 0.05, n_permutations=10)
    series = {
        "time": np.linspace(0, 0.01 * (T - 1), T),
        "n_in_chute": rng.integers(0, 2000, T),
        "velocity_mean": rng.normal(size=(T, 3)).astype(np.float32),
        "velocity_mean_by_species": np.where(rng.random((T, 2, 3)) < 0.1, np.nan, rng.normal(size=(T, 2, 3))),
    }
    if with_extra:
        series["kinetic_energy"] = rng.random(T)
    return SimpleNamespace(
        angle_deg=angle,
        seed=seed,
        config_toml=f'[chute]\nangle_deg = {angle!r}\n# "quotes" and unicode: \u03c6\n',
        n_inserted=n + 3,
        n_exited=n,
        n_lost=2,
        segregation_intensity=summary["segregation_intensity"],
        segregation_intensity_weighted=summary["segregation_intensity_weighted"],
        segregation_noise_floor=summary["segregation_noise_floor"],
        exit_time=t,
        exit_species=species,
        exit_velocity=rng.normal(size=(n, 3)),
        exit_release_time=rng.uniform(0, 0.4, n).astype(np.float32),
        series=series,
        bins=summary["bins"],
        extra_attrs={
            "message": "finished",
            "n_steps": 140000,
            "wall_time_s": 12.5,
            "n_rebuilds": 37,
            "early_stop": True,
            "not_set": None,
        }
        if with_extra
        else {},
    )


def assert_same(rec, res):
    for k in R.CORE_ATTRS:
        a, b = getattr(rec, k), getattr(res, k)
        if isinstance(b, float) and math.isnan(b):
            assert math.isnan(a), k
        else:
            assert a == b, k
            assert type(a) is R.CORE_ATTRS[k], k
    for k in R.EXIT_DATASETS:
        if k == "exit_diameter" and not hasattr(res, k):  # a writer without it: from the species
            np.testing.assert_array_equal(rec.exit_diameter, np.where(res.exit_species == 1, 0.003, 0.002))
            continue
        np.testing.assert_array_equal(getattr(rec, k), np.asarray(getattr(res, k)), err_msg=k)
    assert rec.exit_time.dtype == np.float64
    assert rec.exit_species.dtype == np.int32
    assert rec.exit_velocity.dtype == np.float64 and rec.exit_velocity.shape == (res.n_exited, 3)
    assert rec.exit_release_time.dtype == np.float64
    assert set(rec.series) == set(res.series)
    for k, v in res.series.items():
        np.testing.assert_array_equal(rec.series[k], np.asarray(v), err_msg=k)
        if np.asarray(v).dtype.kind == "f":
            assert rec.series[k].dtype == np.float64, k
    for k in ("edges", "count", "volume", "phi_large"):
        np.testing.assert_array_equal(getattr(rec.bins, k), getattr(res.bins, k), err_msg=k)


def test_round_trip(tmp_path):
    runs = [fake_results(seed=0), fake_results(n=0, seed=1, angle=60.0, with_extra=False)]
    runs[1].segregation_intensity = math.nan  # nothing exited
    runs[1].segregation_intensity_weighted = math.nan
    runs[1].segregation_noise_floor = math.nan
    path = tmp_path / "out.h5"
    assert write_results(path, runs, command="jaxchute sweep --angles 30,60") == path

    loaded = load_results(path)
    recs, attrs = loaded  # unpacks as a pair
    assert loaded.runs is recs and loaded.attrs is attrs
    assert attrs["command"] == "jaxchute sweep --angles 30,60"
    assert isinstance(attrs["jaxchute_version"], str) and attrs["jaxchute_version"]
    created = datetime.fromisoformat(attrs["created"])
    assert created.tzinfo is not None
    assert [r.name for r in recs] == ["0000", "0001"]
    for rec, res in zip(recs, runs):
        assert isinstance(rec, Results)
        assert_same(rec, res)
    assert recs[0].extra_attrs == {
        "message": "finished",
        "n_steps": 140000,
        "wall_time_s": 12.5,
        "n_rebuilds": 37,
        "early_stop": True,
    }
    assert recs[0].attrs["message"] == "finished" and recs[0].attrs["angle_deg"] == 30.0
    assert recs[1].n_exited == 0 and recs[1].exit_velocity.shape == (0, 3)
    assert recs[1].bins.n_bins == 0
    assert recs[1].extra_attrs == {}

    # the layout of interface.md, by name
    with h5py.File(path, "r") as f:
        g = f["runs/0000"]
        for k in (
            "angle_deg",
            "seed",
            "config_toml",
            "n_inserted",
            "n_exited",
            "n_lost",
            "segregation_intensity",
            "segregation_intensity_weighted",
            "segregation_noise_floor",
        ):
            assert k in g.attrs, k
        for k in (
            "exit_time",
            "exit_species",
            "exit_velocity",
            "exit_release_time",
            "series/time",
            "series/n_in_chute",
            "series/velocity_mean",
            "series/velocity_mean_by_species",
            "series/kinetic_energy",
            "segregation/bin_edges",
            "segregation/phi_large",
            "segregation/count",
        ):
            assert k in g, k
        assert g["exit_species"].dtype == np.int32
        assert g["series/velocity_mean"].dtype == np.float64
        assert g["segregation/bin_edges"].shape == (g["segregation/count"].shape[0] + 1,)


def test_record_is_a_results_and_rewrites_identically(tmp_path):
    res = fake_results()
    res.segregation_noise_floor_weighted = 0.0123
    write_results(tmp_path / "a.h5", [res], command="jaxchute run")
    (rec,), _ = load_results(tmp_path / "a.h5")
    assert rec.segregation_noise_floor_weighted == 0.0123
    write_results(tmp_path / "b.h5", [rec], command="jaxchute run")
    (rec2,), _ = load_results(tmp_path / "b.h5")
    assert_same(rec2, rec)
    assert rec2.attrs == rec.attrs


def test_mapping_results_and_extra_groups(tmp_path):
    res = vars(fake_results())  # a plain dict with the same names
    opt = {
        "optimisation": {
            "angle_deg": [30.0, 33.0, 34.1],
            "objective": np.array([0.1, 0.08, 0.07]),
            "gradient": [-0.01, -0.004, 0.0001],
            "best_angle_deg": 34.1,
            "n_simulations": 12,
        }
    }
    write_results(tmp_path / "o.h5", [res], command="jaxchute optimise", extra_groups=opt)
    g = load_group(tmp_path / "o.h5", "optimisation")
    np.testing.assert_array_equal(g["angle_deg"], [30.0, 33.0, 34.1])
    assert g["gradient"].dtype == np.float64
    assert g["best_angle_deg"] == 34.1 and g["n_simulations"] == 12
    with pytest.raises(KeyError):
        load_group(tmp_path / "o.h5", "nope")


def test_snapshots_are_written_when_present(tmp_path):
    res = fake_results()
    res.snapshots = {
        "time": np.array([0.1]),
        "00000": {"time": 0.1, "position": np.zeros((4, 3)), "species": np.array([0, 1, 1, 0])},
    }
    write_results(tmp_path / "s.h5", [res], command="x")
    (rec,), _ = load_results(tmp_path / "s.h5")
    np.testing.assert_array_equal(rec.snapshots["time"], [0.1])
    assert rec.snapshots["00000"]["position"].shape == (4, 3)
    assert rec.snapshots["00000"]["time"] == 0.1
    assert (tmp_path / "s.xdmf").exists()  # tests/test_snapshots.py checks its content


def test_bad_results_are_rejected_before_writing(tmp_path):
    res = fake_results()
    res.exit_velocity = res.exit_velocity[:-1]
    with pytest.raises(ValueError, match="exit_velocity"):
        write_results(tmp_path / "bad.h5", [res], command="x")
    res = fake_results()
    res.extra_attrs = {"seed": 4}
    with pytest.raises(ValueError, match="seed"):
        write_results(tmp_path / "bad.h5", [res], command="x")
    res = fake_results()
    del res.series
    with pytest.raises(AttributeError, match="series"):
        write_results(tmp_path / "bad.h5", [res], command="x")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ atomicity
class Boom(RuntimeError):
    pass


def _explode_midway(monkeypatch, after=5, exc=Boom):
    """Make h5py fail on the (after+1)-th dataset, i.e. with a half-written file on disk."""
    real = h5py.Group.create_dataset
    calls = {"n": 0}

    def create_dataset(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > after:
            self.file.flush()  # the partial file really is on disk
            raise exc("disk full (simulated)")
        return real(self, *a, **k)

    monkeypatch.setattr(h5py.Group, "create_dataset", create_dataset)
    return calls


def test_interrupted_write_leaves_no_file(tmp_path, monkeypatch):
    calls = _explode_midway(monkeypatch)
    path = tmp_path / "out.h5"
    with pytest.raises(Boom):
        write_results(path, [fake_results(), fake_results(seed=1)], command="x")
    assert calls["n"] > 5  # it did fail midway
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary file left either


@pytest.mark.parametrize("exc", [Boom, KeyboardInterrupt])
def test_interrupted_write_keeps_existing_file(tmp_path, monkeypatch, exc):
    path = tmp_path / "out.h5"
    write_results(path, [fake_results()], command="the old one")
    before = path.read_bytes()
    _explode_midway(monkeypatch, after=3, exc=exc)
    with pytest.raises(exc):
        write_results(path, [fake_results(seed=2)], command="the new one")
    assert path.read_bytes() == before
    assert load_results(path).attrs["command"] == "the old one"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5"]


def test_written_file_has_ordinary_permissions(tmp_path):
    path = tmp_path / "sub" / "p.h5"  # missing directories are created
    write_results(path, [fake_results()], command="x")
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~umask)


def test_bins_from_observables_round_trip(tmp_path):
    t = np.array([0.0, 0.05, 0.31, 0.32])
    bins = exit_bins(t, sphere_volume([3e-3, 3e-3, 2e-3, 3e-3]), [1, 1, 0, 1], 0.1)
    res = fake_results()
    res.bins = bins
    write_results(tmp_path / "b.h5", [res], command="x")
    (rec,), _ = load_results(tmp_path / "b.h5")
    np.testing.assert_array_equal(rec.bins.count, [2, 0, 0, 2])
    assert np.isnan(rec.bins.phi_large[1:3]).all()
    np.testing.assert_array_equal(rec.bins.edges, bins.edges)


def test_exit_diameter_written_and_computed_for_older_files(tmp_path):
    res = fake_results(n=20)
    res.exit_diameter = np.linspace(0.001, 0.004, 20)  # as the engine will give it
    path = write_results(tmp_path / "d.h5", [res], command="t")
    (rec,) = load_results(path).runs
    np.testing.assert_array_equal(rec.exit_diameter, res.exit_diameter)
    with h5py.File(path, "a") as f:  # an older file: no exit_diameter
        del f["runs/0000/exit_diameter"]
        f["runs/0000"].attrs["config_toml"] = (
            '[[species]]\nname = "a"\ndiameter = 0.001\nmass_fraction = 0.5\n'
            '[[species]]\nname = "b"\ndiameter = 0.004\nmass_fraction = 0.5\n'
            '[analysis]\nlarge_species = "a"\n'
        )
    (old,) = load_results(path).runs
    np.testing.assert_array_equal(old.exit_diameter, np.where(res.exit_species == 1, 0.004, 0.001))
    np.testing.assert_array_equal(old.exit_is_large, res.exit_species == 0)  # "a" named large


def test_results_fields_follow_the_declared_observables():
    from jaxchute.observables import stored

    names = {o.name for o in stored()}
    assert names <= set(R.Results.__dataclass_fields__)
    assert {k for k in R.CORE_ATTRS if k.startswith("segregation")} | set(R.OPTIONAL_ATTRS) == names


def test_xdmf_of_a_file_name_with_xml_characters_parses(tmp_path):
    import xml.etree.ElementTree as ET

    res = fake_results(n=10)
    res.snapshots = {
        "time": np.array([0.1]),
        "step": np.array([10]),
        "00000": {"time": 0.1, "position": np.zeros((4, 3)), "radius": np.full(4, 0.001)},
    }
    path = write_results(tmp_path / "a&b<c.h5", [res], command="t")
    root = ET.parse(path.with_suffix(".xdmf")).getroot()
    items = [e.text for e in root.iter("DataItem")]
    assert items and all(t.startswith("a&b<c.h5:/runs/0000/snapshots/00000/") for t in items)


def test_a_killed_write_leaves_no_tmp_for_long(tmp_path):
    """SIGKILL runs no cleanup: a stale temporary file of a dead process is removed by the next
    write of the same name; one of a live process (another write) is left alone."""
    import subprocess

    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    stale = tmp_path / f".r.h5.{dead}.abcdefgh.tmp"
    live = tmp_path / f".r.h5.{os.getpid()}.zzzzzzzz.tmp"
    other = tmp_path / f".q.h5.{dead}.abcdefgh.tmp"
    for f in (stale, live, other):
        f.write_bytes(b"partial")
    write_results(tmp_path / "r.h5", [fake_results()], command="t")
    assert not stale.exists() and live.exists() and other.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")) == [other.name, live.name]


# ------------------------------------------------------------------ the claim on the path (outputs.py)
def test_a_file_that_appeared_during_the_run_is_not_replaced(tmp_path):
    path = tmp_path / "r.h5"
    with Output(path) as output:  # claimed at the start: nothing there
        path.write_text("another program's file")  # appears during the run
        with pytest.raises(OutputError, match="appeared") as e:
            write_results(path, [fake_results()], command="mine", output=output)
    assert path.read_text() == "another program's file"
    kept = tmp_path / "r.kept-1.h5"
    assert str(path) in str(e.value) and str(kept) in str(e.value) and "\n" not in str(e.value)
    assert load_results(kept).attrs["command"] == "mine"  # nothing lost
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5", "r.kept-1.h5"]  # no lock, no tmp left


def test_overwrite_replaces_only_the_file_seen_at_the_start(tmp_path):
    path = tmp_path / "r.h5"
    write_results(path, [fake_results()], command="old")
    with Output(path, overwrite=True) as output:
        write_results(path, [fake_results()], command="new", output=output)
    assert load_results(path).attrs["command"] == "new"
    (tmp_path / "r.kept-1.h5").write_text("taken")  # the kept name moves on to a free one
    with Output(path, overwrite=True) as output:
        write_results(tmp_path / "other.h5", [fake_results()], command="someone else's")
        os.replace(tmp_path / "other.h5", path)  # replaced during the run
        with pytest.raises(OutputError, match="changed"):
            write_results(path, [fake_results()], command="mine", output=output)
    assert load_results(path).attrs["command"] == "someone else's"
    assert load_results(tmp_path / "r.kept-2.h5").attrs["command"] == "mine"


def test_two_writers_of_one_path_cannot_both_hold_it(tmp_path):
    path = tmp_path / "r.h5"
    first = Output(path)
    with pytest.raises(OutputError, match="another jaxchute command") as e:
        Output(path)
    assert str(path) in str(e.value) and "r.h5.lock" in str(e.value)
    first.release()
    assert not (tmp_path / "r.h5.lock").exists()
    Output(path).release()  # free again once released


def test_a_lock_of_a_killed_process_does_not_block(tmp_path):
    import subprocess

    path = tmp_path / "r.h5"
    code = f"from jaxchute.outputs import Output; o = Output({str(path)!r}); import os; os._exit(9)"
    subprocess.run([sys.executable, "-c", code], check=False)
    assert (tmp_path / "r.h5.lock").exists()  # left behind, but no longer locked
    Output(path).release()


def test_ctrl_c_during_the_write_completes_it_then_interrupts(tmp_path, monkeypatch):
    import signal

    found = signal.getsignal(signal.SIGINT)
    # a shell that starts the tests in the background ignores SIGINT: give this test Python's own
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        path = tmp_path / "r.h5"
        write_results(path, [fake_results()], command="old")
        real = h5py.Group.create_dataset
        calls = {"n": 0}

        def create_dataset(self, *a, **k):
            calls["n"] += 1
            if calls["n"] == 3:
                os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C in the middle of the write
            return real(self, *a, **k)

        monkeypatch.setattr(h5py.Group, "create_dataset", create_dataset)
        with pytest.raises(KeyboardInterrupt, match="after the results were written"):
            write_results(path, [fake_results(), fake_results(seed=1)], command="new")
        assert calls["n"] > 3  # the write went on past the signal
        runs, attrs = load_results(path)
        assert attrs["command"] == "new" and len(runs) == 2
        assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler of before the write
    finally:
        signal.signal(signal.SIGINT, found)
