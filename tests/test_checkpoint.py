"""Restarts: a run or sweep interrupted at a chunk boundary writes a checkpoint, and
`jaxchute resume` goes on from it to the same results, bit for bit, as a run that never stopped
(tangential history included: the open contacts ride in the checkpoint's list)."""

from pathlib import Path

import numpy as np
import pytest

from jaxchute import checkpoint as ck
from jaxchute import interrupts
from jaxchute.cli import main
from jaxchute.results import load_results

SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.toml"
# tests/test_run.py's small float64 case (150 particles), 6000 steps: three chunks of 2000 steps;
# the column inflow, with which beads touch the pipe and each other at the checkpoint (with the
# stream's later releases none touches the pipe at that instant: they are falling or bouncing)
OVERRIDES = [
    'run.precision="float64"',
    "run.dt=2e-5",
    "run.t_end=0.12",
    "run.record_every=500",
    "chute.length=0.09",
    "insertion.n_particles=150",
    'insertion.mode="column"',
]
FIELDS = ("n_inserted", "n_exited", "n_lost", "segregation_intensity", "segregation_intensity_weighted")
EXITS = ("exit_time", "exit_species", "exit_velocity", "exit_release_time", "exit_diameter")


def _argv(command, *extra):
    argv = [command, str(SMALL), *extra]
    for o in OVERRIDES:
        argv += ["--set", o]
    return argv


def _interrupt_after(monkeypatch, n_checks):
    """Ctrl-C at the `n_checks`-th chunk boundary (the driver asks `due()` at every one)."""
    calls = {"n": 0}
    real = ck.Checkpointer.due

    def due(self):
        calls["n"] += 1
        if calls["n"] == n_checks:
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(ck.Checkpointer, "due", due)


def _assert_same_file(a, b):
    (runs_a, _), (runs_b, _) = load_results(a), load_results(b)
    assert len(runs_a) == len(runs_b)
    for x, y in zip(runs_a, runs_b):
        for key in FIELDS:
            assert getattr(x, key) == getattr(y, key), key
        for key in EXITS:
            np.testing.assert_array_equal(getattr(x, key), getattr(y, key), err_msg=key)
        assert x.series.keys() == y.series.keys()
        for key in x.series:
            np.testing.assert_array_equal(x.series[key], y.series[key], err_msg=key)
        assert x.completed == y.completed and x.message == y.message


@pytest.mark.parametrize(
    "command, extra",
    [
        ("run", ["--angle", "25"]),
        pytest.param("sweep", ["--angles", "25,60", "--seeds", "0,1", "--batch-size", "2"], marks=pytest.mark.slow),
    ],
)
def test_interrupted_and_resumed_equals_uninterrupted(tmp_path, monkeypatch, capsys, command, extra):
    monkeypatch.chdir(tmp_path)
    assert main(_argv(command, *extra, "--out", "whole.h5")) == 0

    _interrupt_after(monkeypatch, 3)  # two chunks done (one checkpointed when due), then Ctrl-C
    every = ["--set", "run.checkpoint_every=1e-9"]  # due at every boundary
    assert main(_argv(command, *extra, *every, "--out", "cut.h5")) == 130
    err = capsys.readouterr().err
    assert "jaxchute resume cut.h5.checkpoint" in err
    assert Path("cut.h5.checkpoint").exists() and not Path("cut.h5").exists()
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)

    meta, state = ck.load("cut.h5.checkpoint")
    assert meta["command"] == command and any(c is not None for c in state["slot_case"])
    saved = state["batch"][2]  # the slots' states: beads roll on the half-pipe and touch each other
    assert np.any(np.asarray(saved.wall["history"]) != 0) and np.any(np.asarray(saved.pair["history"]) != 0)
    assert main(["resume", "cut.h5.checkpoint"]) == 0
    assert not Path("cut.h5.checkpoint").exists()  # removed once the results are written
    _assert_same_file("whole.h5", "cut.h5")


def test_resume_refuses_what_is_not_a_checkpoint(tmp_path, capsys):
    bad = tmp_path / "x.checkpoint"
    bad.write_bytes(b"not a pickle")
    assert main(["resume", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a jaxchute checkpoint" in err[0]
    assert main(["resume", str(tmp_path / "missing.checkpoint")]) == 2
    assert "no such file" in capsys.readouterr().err


# ---------------------------------------------------------------------------- the file: data, checked


def _state(n=6, p=9, seed=0, state_class=None):
    """A State of `n` particles and `p` pairs made field by field (whatever fields State has)."""
    import dataclasses

    from jaxchute.state import State

    rng = np.random.default_rng(seed)
    cls = state_class or State
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in ("pair", "wall"):
            values[f.name] = {"history": rng.normal(size=(p if f.name == "pair" else n, 3))}
        elif f.name in (
            "status",
            "step",
            "n_rebuilds",
            "fault_step",
            "fault_particle",
            "contact_peak",
            "wall_peak",
            "list_peak",
        ):
            values[f.name] = rng.integers(-1, 5, size=(n,)).astype(np.int32)
        else:
            values[f.name] = rng.normal(size=(n, 3)).astype(np.float32)
    return cls(**values)


def _loop_state(**state_options):
    """A loop state of the driver's shape (driver.run's `loop_state`) with every kind of value a
    checkpoint must carry: pytrees (dataclass, NamedTuple), dicts with int keys, None, numpy
    scalars, empty arrays, float0 tangents, nested tuples of ints."""
    from jaxchute.contact import Material
    from jaxchute.model import CaseInputs
    from jaxchute.room import Capacities

    material = Material(*(np.full((1, 2, 2), 0.5 + i, np.float32) for i in range(len(Material._fields))))
    inputs = CaseInputs(np.array([25.0], np.float32), np.zeros((1, 3), np.float32), material, material)
    nbrs = {
        "idx": np.arange(18, dtype=np.int32).reshape(1, 2, 9),
        "reference_position": np.ones((1, 6, 3)),
        "code": np.zeros(1, np.int32),
        "max_occupancy": 4,
        "cell_list_capacity": 12,
    }
    return {
        "queue": [2, 3],
        "slot_case": [0, None],
        "batch": (inputs, None, _state(**state_options), nbrs, np.array([1.0, 0.99])),
        "records": [[{"step": np.arange(4), "n_exited": np.zeros(0, np.int64)}], []],
        "snapshots": [[{"time": 0.1, "step": 10, "id": np.arange(3, dtype=np.int32)}], []],
        "chunks": [[{"step": 2000, "wall_s": 1.25, "n_rebuilds": 3}], []],
        "boundary": [{"time": [np.float64(0.02), np.float64(0.04)]}, {}],
        "finals": [None, (_state(seed=1, **state_options), nbrs, None, "run stopped: x", 2.5)],
        "counts": [{"n_overflows": 1, "n_reach_reruns": 0}, {"n_overflows": 0, "n_reach_reruns": 2}],
        "elapsed": {0: 1.5, 3: float("nan")},
        "capacities": Capacities(n=6, row=4, pairs=((6, 12),), contacts=((6, 8),), peaks=((6, 3),)),
        "d_state": {"position": np.zeros((2, 6, 3)), "status": np.zeros((2, 6), ck._FLOAT0)},
    }


META = {
    "command": "run",
    "cases": [[25.0, 0]],
    "out": "r.h5",
    "command_line": "jaxchute run --angle 25",
    "config_toml": "[chute]\nangle_deg = 25.0\n",
    "devices": {"platform": "cpu", "count": 1},
    "reproducible": True,
}


def _assert_same_tree(a, b, where="state"):
    import dataclasses

    assert type(a) is type(b), where
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            _assert_same_tree(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            _assert_same_tree(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_tree(x, y, f"{where}[{i}]")
    elif isinstance(a, (np.ndarray, np.generic)):
        assert a.dtype == b.dtype and np.shape(a) == np.shape(b), where
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes(), where
    elif isinstance(a, float) and a != a:
        assert b != b, where
    else:
        assert a == b, where


def test_the_loop_state_round_trips_exactly(tmp_path):
    state = _loop_state()
    ck.write(tmp_path / "r.h5.checkpoint", META, state)
    meta, back = ck.load(tmp_path / "r.h5.checkpoint")
    assert meta == META
    _assert_same_tree(state, back)
    with open(tmp_path / "r.h5.checkpoint", "rb") as f:
        assert f.read(len(ck.MAGIC)) == ck.MAGIC
    import h5py

    with h5py.File(tmp_path / "r.h5.checkpoint", "r") as f:  # plain HDF5, arrays by their names
        assert f.attrs["format"] == ck.FORMAT and "[chute]" in f.attrs["config_toml"]
        assert f["arrays/batch/2/position"].shape == (6, 3) and "arrays/batch/2/pair/history" in f


def test_a_checkpoint_naming_a_class_where_it_was_before_loads(tmp_path, monkeypatch):
    """Capacities moved from model.py to room.py: a checkpoint written when it was
    jaxchute.model:Capacities loads into room.Capacities (checkpoint.MOVED)."""
    from jaxchute import room

    state = _loop_state()
    with monkeypatch.context() as m:
        m.setattr(room.Capacities, "__module__", "jaxchute.model")
        ck.write(tmp_path / "r.h5.checkpoint", META, state)
    import h5py

    with h5py.File(tmp_path / "r.h5.checkpoint", "r") as f:
        assert '"jaxchute.model:Capacities"' in f.attrs["tree"]
    _, back = ck.load(tmp_path / "r.h5.checkpoint")
    _assert_same_tree(state, back)


def test_pytrees_that_gain_fields_are_stored_by_their_fields(tmp_path, monkeypatch):
    """A State with more fields (an (N, K) int array, a dict of (N, K, 3) arrays) and Capacities
    with one more tuple: written and read back with no change to checkpoint.py; a checkpoint of
    them read by the code without those fields is refused as one of another version."""
    import dataclasses

    from jaxchute import room, state

    original = state.State
    grown = dataclasses.make_dataclass(
        "State",
        [(f.name, f.type) for f in dataclasses.fields(original)] + [("neighbours", object), ("per_neighbour", dict)],
        frozen=True,
    )
    grown.__module__ = "jaxchute.state"
    grown_capacities = dataclasses.make_dataclass(
        "Capacities",
        [(f.name, f.type, dataclasses.field(default=f.default)) for f in dataclasses.fields(room.Capacities)]
        + [("rolling", tuple, dataclasses.field(default=()))],
        frozen=True,
    )
    grown_capacities.__module__ = "jaxchute.room"
    monkeypatch.setattr(state, "State", grown)
    monkeypatch.setattr(room, "Capacities", grown_capacities)

    class Grown(grown):  # the new fields filled in
        pass

    s = _state()
    values = {f.name: getattr(s, f.name) for f in dataclasses.fields(original)}
    big = grown(
        **values,
        neighbours=np.arange(12, dtype=np.int32).reshape(6, 2),
        per_neighbour={"history": np.ones((6, 2, 3)), "age": np.zeros((6, 2, 1), np.int32)},
    )
    loop = {"batch": (None, None, big), "capacities": grown_capacities(n=6, row=4, rolling=((6, 2), (3, 1)))}
    path = tmp_path / "r.h5.checkpoint"
    ck.write(path, META, loop)
    _, back = ck.load(path)
    _assert_same_tree(loop, back)

    monkeypatch.setattr(state, "State", original)  # this version's code: without those fields
    with pytest.raises(ck.CheckpointError, match="another version") as e:
        ck.load(path)
    assert str(path) in str(e.value) and "neighbours" in str(e.value) and "\n" not in str(e.value)


def _flip(data: bytes, at: int) -> bytes:
    return data[:at] + bytes([data[at] ^ 0x10]) + data[at + 1 :]


def _damaged(tmp_path):
    """name -> bytes of a damaged or foreign checkpoint."""
    import pickle

    good = tmp_path / "good.checkpoint"
    ck.write(good, META, _loop_state())
    data = good.read_bytes()
    import h5py

    with h5py.File(good, "r") as f:  # a byte inside the positions' data
        inside = f["arrays/batch/2/position"].id.get_offset()
    other = tmp_path / "other.checkpoint"
    original = ck.FORMAT
    ck.FORMAT = original + 1  # what another version of jaxchute would write
    try:
        ck.write(other, META, _loop_state())
    finally:
        ck.FORMAT = original
    return {
        "flipped header byte": _flip(data, 3),
        "flipped digest byte": _flip(data, len(ck.MAGIC) + 20),
        "flipped padding byte": _flip(data, 400),
        "flipped superblock byte": _flip(data, ck.USER_BLOCK + 9),
        "flipped array byte": _flip(data, inside + 5),
        "flipped last byte": _flip(data, len(data) - 1),
        "truncated to half": data[: len(data) // 2],
        "truncated to its header": data[: ck.USER_BLOCK],
        "truncated inside the header": data[:100],
        "empty": b"",
        "garbage": bytes(range(256)) * 8,
        "a results file": b"\x89HDF\r\n\x1a\n" + bytes(600),
        "a pickle (format 1)": pickle.dumps({"format": 1, "meta": {}, "state": {}}, protocol=pickle.HIGHEST_PROTOCOL),
        "another format": other.read_bytes(),
    }


def test_any_damage_is_one_line_and_exit_2(tmp_path, capsys):
    for name, content in _damaged(tmp_path).items():
        path = tmp_path / "bad.h5.checkpoint"
        path.write_bytes(content)
        assert main(["resume", str(path)]) == 2, name
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line.startswith(f"jaxchute: error: {path}") and "Traceback" not in line, (name, line)
        reason = {"a pickle (format 1)": "format 1", "another format": f"format {ck.FORMAT + 1}"}
        assert reason.get(name, "") in line, (name, line)
        assert not (tmp_path / "bad.h5").exists() and not (tmp_path / "bad.h5.lock").exists()


def test_every_flipped_byte_is_found(tmp_path):
    """Not one byte of a checkpoint can change unseen (the header's sha256 covers every byte
    after it, the header is compared whole)."""
    ck.write(tmp_path / "good.checkpoint", META, _loop_state())
    data = (tmp_path / "good.checkpoint").read_bytes()
    path = tmp_path / "bad.checkpoint"
    for at in range(0, len(data), max(1, len(data) // 400)):
        path.write_bytes(_flip(data, at))
        with pytest.raises(ck.CheckpointError):
            ck.read(path)


def test_a_checkpoint_naming_a_foreign_class_is_refused(tmp_path, capsys):
    import dataclasses

    @dataclasses.dataclass
    class Payload:
        command: str

    Payload.__module__, Payload.__qualname__ = "os", "system"  # what a crafted file could name
    path = tmp_path / "r.h5.checkpoint"
    ck.write(path, META, {"batch": Payload("echo hi")})
    with pytest.raises(ck.CheckpointError, match="allowed: jaxchute's own classes"):
        ck.load(path)


@pytest.mark.filterwarnings("ignore:jaxchute.runtime.configure")
def test_resume_checks_its_outputs_and_devices_before_it_starts(tmp_path, capsys):
    path = tmp_path / "r.h5.checkpoint"
    ck.write(path, {**META, "devices": {"platform": "cpu", "count": 7}}, _loop_state())
    (tmp_path / "r.h5").write_text("an earlier result")
    for argv, parts in [
        (["resume", str(path)], ["the results file", str(tmp_path / "r.h5"), "exists"]),  # beside it
        (["resume", str(path), "--out", str(tmp_path / "r.h5")], ["--out", "exists"]),
        (["resume", str(path), "--out", str(tmp_path / "new.h5")], ["7 cpu device(s)", "1 cpu device(s)"]),
    ]:
        assert main(argv) == 2, argv
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert all(p in line for p in parts), (parts, line)
    renamed = tmp_path / "r.ckpt"
    renamed.write_bytes(path.read_bytes())
    assert main(["resume", str(renamed)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "does not end in .checkpoint" in line and "--out" in line
    assert (tmp_path / "r.h5").read_text() == "an earlier result" and not (tmp_path / "new.h5").exists()


def test_a_run_does_not_replace_an_earlier_runs_checkpoint(tmp_path, capsys):
    (tmp_path / "r.h5.checkpoint").write_bytes(b"an interrupted run's work")
    assert main(["run", str(SMALL), "--out", str(tmp_path / "r.h5")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "r.h5.checkpoint exists" in line and "jaxchute resume" in line and "--overwrite" in line
    assert (tmp_path / "r.h5.checkpoint").read_bytes() == b"an interrupted run's work"


def test_a_sigterm_that_lands_in_a_gc_callback_still_stops_the_command():
    """SIGTERM handled while one of the garbage collector's callbacks runs (jax's frees XLA's
    buffers at every collection), where a raised exception is printed and dropped, is sent again
    once the callback is done: it still raises Terminated (the SIGTERM test below lost it so)."""
    import gc
    import os
    import signal
    import time

    sent = []

    def callback(phase, info):
        if phase == "start" and not sent:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # the handler runs here, inside the callback
                pass

    previous = interrupts.install()
    gc.callbacks.append(callback)
    try:
        with pytest.raises(interrupts.Terminated):
            gc.collect()
            for _ in range(200):  # up to 2 s for the signal sent again
                time.sleep(0.01)
    finally:
        gc.callbacks.remove(callback)
        interrupts.restore(previous)
    assert sent


def test_sigterm_writes_a_checkpoint_and_exits_143_and_resume_writes_beside_it(tmp_path, monkeypatch):
    """What a batch scheduler does: SIGTERM to a running `jaxchute run` (its own process). It
    writes the checkpoint, says where it is, exits 143; `resume` from another folder writes the
    results beside the checkpoint and removes it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "runs" / "t.h5"
    out.parent.mkdir()
    checkpoint = Path(f"{out}.checkpoint")
    argv = ["run", str(SMALL), "--set", "insertion.n_particles=30", "--set", "run.t_end=0.2", "--out", str(out)]
    env = {**os.environ, "JAXCHUTE_CPU_DEVICES": "1"}
    every = ["--set", "run.checkpoint_every=1e-9"]  # one at every boundary: it shows the loop has begun
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxchute", *argv, *every],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 300
    while not checkpoint.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no checkpoint after 300 s"
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert f"terminated (SIGTERM); what was computed is in the checkpoint {checkpoint}" in err, err
    assert not out.exists() and not Path(f"{out}.lock").exists()
    meta, _ = ck.load(checkpoint)
    assert meta["devices"] == {"platform": "cpu", "count": 1} and meta["command"] == "run"

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert main(["resume", str(checkpoint)]) == 0
    assert out.exists() and not checkpoint.exists() and list(elsewhere.iterdir()) == []
    (run,), _ = load_results(out)
    assert run.n_inserted == 30
