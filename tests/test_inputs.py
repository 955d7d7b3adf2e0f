"""Every input checked before work starts (issue 30, parts 4 and 5): the bounds where memory or
time would run away, the config sections a command would ignore, calibrate's observed files,
the environment variables, repeated angles and seeds; and seeded fuzz of the CSV inputs, the
environment variables and damaged checkpoints (hypothesis mutating the bytes of a real one).

Each refusal is `jaxchute: error: ...`, one line naming the input and what is allowed, exit 2,
with nothing simulated (the CLI runs in-process with test_fuzz_cli's stand-ins for the engine)."""

import contextlib
import io
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from cases import SMALL, TINY

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from test_fuzz_cli import _fuzz, _no_simulation  # noqa: E402

from jaxchute import checkpoint as ck  # noqa: E402
from jaxchute import distributed, liggghts  # noqa: E402
from jaxchute.cli import main  # noqa: E402
from jaxchute.config import distinct  # noqa: E402
from jaxchute.results import load_results  # noqa: E402

CONFIGS = Path(SMALL).parent
CALIBRATE = ["calibrate", str(SMALL), "--angle", "30", "--params", "wall.friction"]


def _refused(argv, *parts, env=None):
    """main(argv) (with `env` set) refuses in one line naming every part; returns the line."""
    err, out = io.StringIO(), io.StringIO()
    with (
        _no_simulation(),
        pytest.MonkeyPatch.context() as mp,  # entered after the stand-ins: undone before them
        contextlib.redirect_stderr(err),
        contextlib.redirect_stdout(out),
    ):
        mp.setitem(sys.modules, "jaxchute.liggghts", liggghts)  # their checks: numpy only
        mp.setitem(sys.modules, "jaxchute.distributed", distributed)
        for k, v in (env or {}).items():
            mp.setenv(k, v)
        rc = main(argv)
    lines = err.getvalue().strip().splitlines()
    assert rc == 2, (argv, rc, err.getvalue())
    assert len(lines) == 1 and lines[0].startswith("jaxchute: error: "), err.getvalue()
    for part in parts:
        assert part in lines[0], (part, lines[0])
    return lines[0]


# ------------------------------------------------------------------------------ bounds


def test_pipe_segments_have_an_upper_bound(tmp_path):
    deck = tmp_path / "deck"
    _refused(["export-liggghts", str(SMALL), "--pipe-segments", "1000000000", "--out", str(deck)], "--pipe-segments")
    _refused(["export-liggghts", str(SMALL), "--pipe-segments", "1026", "--out", str(deck)], "from 2 to 1024")
    # the default of a wide chute: 2094 facets around
    _refused(
        ["export-liggghts", str(SMALL), "--set", "chute.radius=3.0", "--set", "chute.length=20", "--out", str(deck)]
    )
    assert not deck.exists()


@pytest.mark.parametrize("value", ["x", "0", "-2", "1.5", "100000", "٣"])
def test_a_bad_cpu_device_count_is_one_line(tmp_path, value):
    line = _refused(
        ["run", str(SMALL), "--out", str(tmp_path / "r.h5")],
        "JAXCHUTE_CPU_DEVICES",
        "1 to 256",
        env={"JAXCHUTE_CPU_DEVICES": value},
    )
    assert repr(value) in line


def test_reproducible_takes_0_or_1_only(tmp_path):
    # "false" turned reproducible mode on before
    _refused(
        ["run", str(SMALL), "--out", str(tmp_path / "r.h5")],
        "JAXCHUTE_REPRODUCIBLE",
        env={"JAXCHUTE_REPRODUCIBLE": "false"},
    )


@pytest.mark.parametrize(
    "env, named",
    [
        ({"JAXCHUTE_NUM_PROCESSES": "two", "JAXCHUTE_PROCESS_ID": "0"}, "JAXCHUTE_NUM_PROCESSES = 'two'"),
        ({"JAXCHUTE_NUM_PROCESSES": "2", "JAXCHUTE_PROCESS_ID": "2"}, "JAXCHUTE_PROCESS_ID = 2"),
        ({"JAXCHUTE_NUM_PROCESSES": "2"}, "JAXCHUTE_PROCESS_ID is not"),
    ],
)
def test_the_distributed_variables_are_checked_before_jax_starts(tmp_path, env, named):
    argv = ["sweep", str(SMALL), "--angles", "30", "--distributed", "--out", str(tmp_path / "s.h5")]
    _refused(argv, named, env={"JAXCHUTE_COORDINATOR": "localhost:1", **env})


# ------------------------------------------------------------------------------ ignored sections


@pytest.mark.parametrize(
    "argv",
    [
        ["sweep", str(CONFIGS / "periodic.toml"), "--angles", "30"],
        ["optimise", str(CONFIGS / "periodic.toml")],
        ["calibrate", str(CONFIGS / "periodic.toml"), "--angle", "30", "--params", "wall.friction", "--exits", "e.csv"],
        ["export-liggghts", str(CONFIGS / "periodic.toml")],
    ],
)
def test_a_periodic_config_is_refused_where_it_would_be_ignored(tmp_path, argv):
    _refused([*argv, "--out", str(tmp_path / "out")], "periodic.enabled = true")


# ------------------------------------------------------------------------------ calibrate's inputs


EXITS_OK = "t_exit_s,id,diameter_m\n0.2,1,0.002\n0.3,2,0.003\n"


@pytest.mark.parametrize(
    "exits, named",
    [
        ("t_exit_s,id,diameter_m\n1e300,1,0.002\n", "column t_exit_s: 1e+300"),  # numpy overflow warnings before
        ("t_exit_s,id,diameter_m\n0.6,1,0.002\n", "in [0, 0.5] s"),  # past run.t_end
        ("t_exit_s,id,diameter_m\n0.2,1,0.002\n0.3,1,0.003\n", "row 3, column id: 1 again"),
        ("t_exit_s,id,diameter_m\n0.2,151,0.002\n", "151.0 is no particle"),
        ("t_exit_s,id,diameter_m\n0.2,-1,0.002\n", "-1.0 is no particle"),
        ("t_exit_s,id,diameter_m\n0.2,2.5,0.002\n", "2.5 is no particle"),
    ],
)
def test_calibrate_refuses_bad_exits(tmp_path, exits, named):
    path = tmp_path / "e.csv"
    path.write_text(exits)
    _refused([*CALIBRATE, "--exits", str(path), "--out", str(tmp_path / "c.h5")], "--exits", named, "allowed")


def test_calibrate_refuses_infinite_bounds_and_runaway_series(tmp_path):
    exits = tmp_path / "e.csv"
    exits.write_text(EXITS_OK)
    out = ["--exits", str(exits), "--out", str(tmp_path / "c.h5")]
    _refused([*CALIBRATE, "--bounds", "wall.friction=0.1,inf", *out], "--bounds wall.friction=0.1,inf", "finite")
    series = tmp_path / "s.csv"
    series.write_text("t_s,vz_m_s\n0.1,1e300\n")
    _refused([*CALIBRATE, "--series", str(series), *out], "--series", "column vz_m_s: 1e+300", "1000 m/s")


# ------------------------------------------------------------------------------ repeated angles, seeds


def test_repeated_angles_and_seeds_run_once_with_a_line(tmp_path, monkeypatch):
    assert distinct("--seeds", [0, 1, 0]) == (
        [0, 1],
        "--seeds 0,1,0: 0 given more than once; each is run once (--seeds 0,1)",
    )
    assert distinct("--angles", [30.0, 45.0]) == ([30.0, 45.0], None)

    class Stop(Exception):
        pass

    def n_slots_for(config, n_cases, batch_size):  # the sweep's first call with its cases
        raise Stop(n_cases)

    err = io.StringIO()
    with _no_simulation(), contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        sys.modules["jaxchute.sweep"].n_slots_for = n_slots_for
        sys.modules["jaxchute.distributed"] = distributed  # (put back by _no_simulation)
        with pytest.raises(Stop) as stopped:
            main(["sweep", str(SMALL), "--angles", "30,30.0,45", "--seeds", "1,1", "--out", str(tmp_path / "s.h5")])
    assert stopped.value.args == (2,)  # before: 6 cases, 30 degrees counted 4 times in its spread
    assert "2 angles x 1 seeds = 2 cases" in err.getvalue()
    assert "--angles 30,30,45: 30 given more than once; each is run once (--angles 30,45)" in err.getvalue()
    assert "--seeds 1,1: 1 given more than once" in err.getvalue()


# ------------------------------------------------------------------------------ fuzz: the CSV inputs


@st.composite
def bad_exits(draw):
    """(an exits CSV made bad in one place, the row it names). Good rows: ids 1..k, times within
    run.t_end, the species' diameters."""
    k = draw(st.integers(1, 5))
    rows = [[f"{draw(st.floats(0, 0.5)):.6f}", str(i + 1), draw(st.sampled_from(["0.002", "0.003"]))] for i in range(k)]
    at = draw(st.integers(0, k - 1))
    column = draw(st.integers(0, 2))
    good = rows[at][column]
    bad = {
        0: st.one_of(
            st.floats(0.5, exclude_min=True),
            st.floats(max_value=0, exclude_max=True),
            st.sampled_from(["nan", "inf", "x", ""]),
        ),
        1: st.one_of(
            st.integers(151, 10**12),
            st.integers(max_value=-1),
            st.floats(0.01, 150).filter(lambda v: v != int(v)),
            st.sampled_from([str(r[1]) for r in rows if r is not rows[at]] or ["-3"]),
        ),
        2: st.one_of(
            st.floats(0.0, 1.0).filter(lambda d: abs(d - 0.002) > 1e-4 and abs(d - 0.003) > 1e-4),
            st.sampled_from(["big", "inf"]),
        ),
    }[column]
    value = draw(bad)
    rows[at][column] = value if isinstance(value, str) else repr(value)
    assert rows[at][column] != good
    return "t_exit_s,id,diameter_m\n" + "".join(",".join(r) + "\n" for r in rows)


@_fuzz(120)
@given(bad_exits())
def test_fuzz_bad_exits_are_one_line(tmp_path_factory, text):
    path = tmp_path_factory.getbasetemp() / "fuzz_exits.csv"
    path.write_text(text)
    _refused([*CALIBRATE, "--exits", str(path), "--out", str(path.with_suffix(".h5"))], "--exits", "allowed")


@_fuzz(80)
@given(st.binary(max_size=200))
def test_fuzz_garbage_csv_files_are_one_line(tmp_path_factory, data):
    """Any bytes as an exits, series or replay file: refused in one line (a header with every
    column is all that random bytes could not give by chance)."""
    base = tmp_path_factory.getbasetemp()
    path = base / "garbage.csv"
    path.write_bytes(data)
    good = base / "good_exits.csv"
    good.write_text(EXITS_OK)
    out = str(base / "g.h5")
    _refused([*CALIBRATE, "--exits", str(path), "--out", out], "--exits")
    _refused([*CALIBRATE, "--exits", str(good), "--series", str(path), "--out", out], "--series")
    _refused(["run", str(SMALL), "--set", f'insertion.replay="{path}"', "--out", out], str(path))


# ------------------------------------------------------------------------------ fuzz: the environment


@_fuzz(60)
@given(
    st.sampled_from(["JAXCHUTE_CPU_DEVICES", "JAXCHUTE_REPRODUCIBLE"]),
    st.text(alphabet=st.characters(blacklist_categories=["Cs"], blacklist_characters="\x00"), min_size=1, max_size=6),
)
def test_fuzz_bad_environment_values_are_one_line(tmp_path_factory, name, value):
    good = {
        "JAXCHUTE_CPU_DEVICES": value.isascii() and value.isdigit() and 1 <= int(value) <= 256,
        "JAXCHUTE_REPRODUCIBLE": value in ("0", "1"),
    }[name]
    hypothesis.assume(not good)
    out = str(tmp_path_factory.getbasetemp() / "env.h5")
    _refused(["run", str(SMALL), "--out", out], name, "allowed", env={name: value})


# ------------------------------------------------------------------------------ fuzz: damaged checkpoints


@pytest.fixture(scope="module")
def real_checkpoint(tmp_path_factory):
    """(the bytes of a checkpoint that an interrupted run wrote, the results its resume gives):
    the tiny case (60 particles, 2 chunks) stopped by a Ctrl-C at its first chunk boundary."""
    folder = tmp_path_factory.mktemp("checkpoint")
    real = ck.Checkpointer.due
    calls = {"n": 0}

    def due(self):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(self)

    argv = ["run", str(SMALL), "--angle", "45", "--set", "run.checkpoint_every=1e-9", "--out", str(folder / "r.h5")]
    argv += [a for o in TINY for a in ("--set", o)]
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stderr(io.StringIO()):
        mp.setattr(ck.Checkpointer, "due", due)
        assert main(argv) == 130
    data = (folder / "r.h5.checkpoint").read_bytes()
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        assert main(["resume", str(folder / "r.h5.checkpoint"), "--out", str(folder / "whole.h5")]) == 0
    return data, folder / "whole.h5"


@st.composite
def damage(draw, size):
    """A change to `size` bytes: bytes flipped, a run overwritten, a cut, bytes inserted or removed."""
    kind = draw(st.sampled_from(["flip", "overwrite", "truncate", "insert", "delete"]))
    at = draw(st.integers(0, size - 1))
    if kind == "flip":
        return kind, at, bytes([draw(st.integers(1, 255))])
    if kind in ("overwrite", "insert"):
        return kind, at, draw(st.binary(min_size=1, max_size=16))
    return kind, at, draw(st.integers(1, 64))


def _damaged(data: bytes, change) -> bytes:
    kind, at, what = change
    if kind == "flip":
        return data[:at] + bytes([data[at] ^ what[0]]) + data[at + 1 :]
    if kind == "overwrite":
        return data[:at] + what + data[at + len(what) :]
    if kind == "insert":
        return data[:at] + what + data[at:]
    if kind == "truncate":
        return data[:at]
    return data[:at] + data[at + what :]


@_fuzz(60)
@given(st.data())
def test_fuzz_damaged_checkpoints_are_one_line_or_the_same_results(tmp_path_factory, real_checkpoint, data):
    original, whole = real_checkpoint
    damaged = _damaged(original, data.draw(damage(len(original))))
    folder = tmp_path_factory.mktemp("damaged")
    path = folder / "r.h5.checkpoint"
    path.write_bytes(damaged)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["resume", str(path), "--out", str(folder / "r.h5")])
    if damaged == original or rc == 0:  # a change that does not matter: the very same results
        assert rc == 0
        (a,), _ = load_results(folder / "r.h5")
        (b,), _ = load_results(whole)
        for key in ("exit_time", "exit_species", "exit_velocity"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        return
    lines = err.getvalue().strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith(f"jaxchute: error: {path}"), err.getvalue()
    assert not (folder / "r.h5").exists() and os.listdir(folder) == ["r.h5.checkpoint"]


def test_a_figures_folder_that_became_a_file_is_one_line_and_the_results_kept(tmp_path, real_checkpoint):
    """The sweep's --figures checked at its start, a file there by its end: one line naming it,
    the results file already written (before: a traceback after the sweep)."""
    from jaxchute.cli import UsageError, _report_sweep

    _, whole = real_checkpoint
    figures = tmp_path / "figs"
    figures.write_text("not a folder")
    runs, _ = load_results(whole)
    with (
        contextlib.redirect_stdout(io.StringIO()),
        pytest.raises(UsageError, match=f"--figures {figures}: .*results are in"),
    ):
        _report_sweep(runs, whole, str(figures))
    assert whole.exists()
