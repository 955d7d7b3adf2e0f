"""Particle snapshots (`run.snapshot_every`): what a frame holds, the HDF5 round trip, the XDMF
file beside it (parsed here, and opened with ParaView's own reader where `pvpython` is
installed), a sweep's frames equal to a single run's, and nothing written when not asked for.

The tiny float64 case of tests/test_sweep.py (60 particles on a 9 cm chute, 2500 steps), with a
snapshot every 500 steps (every series sample).
"""

import shutil
import subprocess
import textwrap
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest
from cases import SMALL, TINY

from jaxchute import driver
from jaxchute import engine as sim
from jaxchute.config import ConfigError, load_config
from jaxchute.model import build, case_inputs
from jaxchute.results import load_results, write_results
from jaxchute.state import FLOWING
from jaxchute.sweep import sweep
from jaxchute.xdmf import xdmf_path

OVERRIDES = TINY
EVERY = 500
ANGLE = 60.0
FIELDS = ("id", "position", "velocity", "spin", "species", "radius")


@pytest.fixture(scope="module")
def config():
    return load_config(SMALL, OVERRIDES + [f"run.snapshot_every={EVERY}"])


@pytest.fixture(scope="module")
def run(config):
    return sim.simulate(config, angle_deg=ANGLE, seed=0)


@pytest.fixture(scope="module")
def written(run, tmp_path_factory):
    path = tmp_path_factory.mktemp("snap") / "run.h5"
    write_results(path, [run], command="test")
    return path


def _frames(snapshots):
    return [snapshots[k] for k in sorted(snapshots) if isinstance(snapshots[k], dict)]


def test_snapshot_every_must_be_a_multiple_of_record_every():
    with pytest.raises(ConfigError, match=r"run\.snapshot_every = 750 .*multiple of run\.record_every = 500"):
        load_config(SMALL, OVERRIDES + ["run.snapshot_every=750"])


def test_frames_hold_the_particles_in_the_chute(run, config):
    frames = _frames(run.snapshots)
    assert len(frames) == 2500 // EVERY
    assert np.allclose(run.snapshots["time"], EVERY * config.run.dt * np.arange(1, len(frames) + 1), rtol=1e-12)
    series_time = np.asarray(run.series["time"])
    radius = np.array([s.diameter / 2 for s in config.species])
    for frame in frames:
        n = len(frame["id"])
        (at,) = np.flatnonzero(np.isclose(series_time, frame["time"], rtol=1e-12))
        assert n == run.series["n_in_chute"][at]  # every particle in the chute, no other
        for key in ("position", "velocity", "spin"):
            assert frame[key].shape == (n, 3)
        assert np.all(np.isfinite(frame["position"]))
        assert np.allclose(frame["radius"], radius[frame["species"]])
        assert np.all(frame["position"][:, 2] < config.chute.length)
    assert max(len(f["id"]) for f in frames) > 20  # a real flow, not an empty chute


def test_round_trip_through_the_reader(run, written):
    (back,), _ = load_results(written)
    for a, b in zip(_frames(run.snapshots), _frames(back.snapshots)):
        assert a["time"] == b["time"] and a["step"] == b["step"]
        for key in FIELDS:
            assert np.array_equal(a[key], b[key]), key


def test_xdmf_refers_to_every_frame_with_matching_shapes(run, written):
    root = ET.parse(xdmf_path(written)).getroot()
    (series,) = root.find("Domain").findall("Grid")
    assert series.get("CollectionType") == "Temporal"
    grids = series.findall("Grid")
    frames = [f for f in _frames(run.snapshots) if len(f["id"])]
    assert [float(g.find("Time").get("Value")) for g in grids] == pytest.approx([f["time"] for f in frames])
    with h5py.File(written, "r") as f:
        for grid, frame in zip(grids, frames):
            n = len(frame["id"])
            assert grid.find("Topology").get("TopologyType") == "Polyvertex"
            assert int(grid.find("Topology").get("NumberOfElements")) == n
            items = grid.findall(".//DataItem")
            assert len(items) == 1 + 5  # geometry + 5 point arrays
            for item in items:
                file_name, dataset = item.text.split(":")
                assert file_name == written.name
                assert tuple(int(d) for d in item.get("Dimensions").split()) == f[dataset].shape
                assert f[dataset].shape[0] == n


@pytest.mark.skipif(shutil.which("pvpython") is None, reason="ParaView's pvpython is not installed")
def test_paraview_reads_the_time_series(run, written):
    script = textwrap.dedent(f"""
        from paraview.simple import Xdmf3ReaderS, UpdatePipeline, servermanager
        reader = Xdmf3ReaderS(FileName=[{str(written.with_suffix(".xdmf").resolve())!r}])
        for t in reader.TimestepValues:
            UpdatePipeline(time=t, proxy=reader)
            data = servermanager.Fetch(reader)
            names = sorted(data.GetPointData().GetArrayName(i) for i in range(data.GetPointData().GetNumberOfArrays()))
            print(repr(t), data.GetNumberOfPoints(), ",".join(names))
        """)
    out = subprocess.run(["pvpython", "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [line.split() for line in out.stdout.splitlines() if line.strip()]
    frames = [f for f in _frames(run.snapshots) if len(f["id"])]
    assert [float(r[0]) for r in rows] == pytest.approx([f["time"] for f in frames])
    assert [int(r[1]) for r in rows] == [len(f["id"]) for f in frames]
    assert all(r[2] == "id,radius,species,spin,velocity" for r in rows)


def test_sweep_frames_equal_the_single_run(config, run):
    (case,) = sweep(config, [ANGLE], [0])
    # the tolerance of tests/test_sweep.py: only the summation order of contact forces differs
    for a, b in zip(_frames(run.snapshots), _frames(case.snapshots)):
        assert np.array_equal(a["id"], b["id"])
        np.testing.assert_allclose(b["position"], a["position"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(b["velocity"], a["velocity"], rtol=1e-9, atol=1e-12)


def test_no_snapshots_unless_asked(tmp_path):
    config = load_config(SMALL, OVERRIDES + ["run.t_end=0.01"])
    r = sim.simulate(config, angle_deg=ANGLE, seed=0)
    assert r.snapshots == {}
    path = write_results(tmp_path / "plain.h5", [r], command="test")
    with h5py.File(path, "r") as f:
        assert "snapshots" not in f["runs/0000"]
    assert not xdmf_path(path).exists()


def test_snapshot_ids_are_flowing_particles(config):
    """The ids of a frame are exactly the particles whose status is FLOWING at that step, as
    indices of all particles (a chunk holds only the particles in play, in_play.py): the last
    frame, at the run's last step, against the whole final state."""
    from jaxchute.insertion import make_inflow

    model = build(config)
    (run,), _ = driver.run(model, [driver.Case(case_inputs(model, ANGLE), make_inflow(config, seed=0))], last_step=2500)
    state, particles, frames = run.state, run.particles, run.snapshots
    assert [f["step"] for f in frames] == list(range(EVERY, 2501, EVERY))
    for frame in frames:
        assert np.all(np.diff(frame["id"]) > 0)  # each particle once, in the order of id
    last = frames[-1]
    assert last["step"] == int(state.step) and len(last["id"]) > 0
    np.testing.assert_array_equal(last["id"], np.flatnonzero(np.asarray(state.status) == FLOWING))
    np.testing.assert_array_equal(last["position"], np.asarray(state.position)[last["id"]])
    np.testing.assert_array_equal(last["radius"], np.asarray(particles.radius)[last["id"]])
