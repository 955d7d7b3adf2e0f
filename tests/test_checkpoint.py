"""Restarts: a run or sweep interrupted at a chunk boundary writes a checkpoint, and
`jaxchute resume` goes on from it to the same results, bit for bit, as a run that never stopped
(tangential history included: the open contacts ride in the checkpoint's list)."""

from pathlib import Path

import numpy as np
import pytest

from jaxchute import checkpoint as ck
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
