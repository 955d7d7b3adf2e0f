"""The command line's error handling: one line on stderr, status 2, no traceback, no simulation.

Every case here must fail at config time, so none of them imports jax or starts a run.
"""

import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from jaxchute.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]


def _jaxchute(*args, cwd):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return subprocess.run(
        [sys.executable, "-m", "jaxchute", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


def _assert_one_line_error(proc, *parts):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("jaxchute: error: ")
    for part in parts:
        assert part in lines[0], f"{part!r} not in {lines[0]!r}"
    assert proc.stdout == ""


# (overrides, parts of the message): the ConfigError cases of docs/interface.md
CASES = {
    "unknown key": (["run.dtt=1e-5"], ["run.dtt", "dt, t_end"]),
    "unknown section": (["solver.dt=1e-5"], ["solver", "material, wall"]),
    "wrong type": (["run.dt=abc"], ["run.dt", '"abc"', "wrong type", "a number"]),
    "bool for a number": (["material.density=true"], ["material.density", "true", "wrong type"]),
    "float for an int": (["insertion.n_particles=1e3"], ["insertion.n_particles", "1000.0", "an integer"]),
    "out of range": (["material.poisson_ratio=0.6"], ["material.poisson_ratio", "0.6", "0 <= poisson_ratio < 0.5"]),
    "bad precision": (['run.precision="float16"'], ["run.precision", "float16", "float32", "float64"]),
    "mass fractions": (["species.0.mass_fraction=0.4"], ["mass_fraction", "0.4", "1.1", "sum"]),
    "dt too large": (["run.dt=1e-4"], ["run.dt", "0.0001", "t_R", "0.2"]),
    "chute too narrow": (["chute.radius=0.002"], ["chute.radius", "0.002", "species.1.diameter", "0.003"]),
    "face outside": (["insertion.face_x=[-0.03,0.02]"], ["insertion.face_x", "-0.03", "chute.radius"]),
    "face too small": (["insertion.face_x=[-0.005,0.005]"], ["insertion.face_x", "insertion.mass_rate", "0.3"]),
    "replay missing": (["insertion.replay=nope.csv"], ["insertion.replay", "nope.csv", "no such file"]),
    "bad TOML value": (["run.dt=[1,"], ["run.dt", "not a valid TOML value"]),
    "not an override": (["run.dt"], ["run.dt", "section.key=value"]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_run_config_errors(name, tmp_path):
    overrides, parts = CASES[name]
    args = ["run"] + [a for o in overrides for a in ("--set", o)] + ["--out", "x.h5"]
    proc = _jaxchute(*args, cwd=tmp_path)
    _assert_one_line_error(proc, *parts)
    assert not (tmp_path / "x.h5").exists()


def test_angle_and_seed_flags_are_validated(tmp_path):
    _assert_one_line_error(
        _jaxchute("run", "--angle", "120", cwd=tmp_path), "chute.angle_deg", "120.0", "0 <= angle_deg <= 90"
    )
    _assert_one_line_error(_jaxchute("run", "--seed", "-1", cwd=tmp_path), "insertion.seed", "-1")


def test_config_file_errors(tmp_path):
    _assert_one_line_error(_jaxchute("run", "missing.toml", cwd=tmp_path), "missing.toml")
    (tmp_path / "bad.toml").write_text("[run]\ndt = \n")
    _assert_one_line_error(_jaxchute("run", "bad.toml", cwd=tmp_path), "bad.toml", "not valid TOML")
    (tmp_path / "typo.toml").write_text("[chute]\nangle = 30\n")
    _assert_one_line_error(_jaxchute("run", "typo.toml", cwd=tmp_path), "chute.angle", "angle_deg")


def test_other_commands_report_config_errors(tmp_path):
    for args in (
        ["sweep", "--set", "run.dt=1e-4"],
        ["optimise", "--set", "chute.radius=0.002"],
        ["export-liggghts", "--set", "run.dtt=1", "--out", "deck"],
    ):
        _assert_one_line_error(_jaxchute(*args, cwd=tmp_path))
    _assert_one_line_error(_jaxchute("sweep", "--angles", "30,95", cwd=tmp_path), "--angles", "95.0", "angle_deg")


def test_config_errors_do_not_import_jax(tmp_path):
    """A bad config is reported before jax (or the engine) is imported."""
    code = (
        "import sys; from jaxchute.cli import main; "
        "rc = main(['run', '--set', 'run.dt=1e-4', '--out', 'x.h5']); "
        "print(rc, 'jax' in sys.modules, 'jaxchute.engine' in sys.modules)"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.stdout.split() == ["2", "False", "False"], proc.stdout + proc.stderr


def test_help_exits_zero(tmp_path):
    proc = _jaxchute("--help", cwd=tmp_path)
    assert proc.returncode == 0
    for command in ("run", "sweep", "optimise", "calibrate", "plot", "export-liggghts", "validate"):
        assert command in proc.stdout


def test_plot_arguments(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["plot", "none.h5"]) == 2
    assert capsys.readouterr().err.strip().startswith("jaxchute: error: none.h5")
    (tmp_path / "r.h5").write_bytes(b"")
    assert main(["plot", "r.h5", "--out", "figs"]) == 2
    assert "not an HDF5 results file" in capsys.readouterr().err


def test_argument_parsing():
    p = build_parser()
    a = p.parse_args(["sweep", "c.toml", "--angles", "15,30,45", "--seeds", "0,1", "--set", "run.dt=2e-5"])
    assert (a.config, a.angles, a.seeds, a.overrides) == ("c.toml", [15.0, 30.0, 45.0], [0, 1], ["run.dt=2e-5"])
    a = p.parse_args(["optimise", "--bounds", "20,50", "--steps", "4", "--init", "35"])
    assert (a.bounds, a.steps, a.init, a.config) == ((20.0, 50.0), 4, 35.0, None)
    a = p.parse_args(["run", "--set", "a.b=1", "--set", "c.d=2", "--angle", "45", "--seed", "3"])
    assert (a.overrides, a.angle, a.seed, a.out) == (["a.b=1", "c.d=2"], 45.0, 3, "jaxchute_run.h5")
    a = p.parse_args(["export-liggghts", "--out", "deck", "--angle", "60"])
    assert (a.out, a.angle) == ("deck", 60.0)
    a = p.parse_args(["validate", "--out", "checks"])
    assert a.out == "checks"


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["fly"],
        ["sweep", "--angles", "15,x"],
        ["optimise", "--bounds", "60,15"],
        ["optimise", "--steps", "0"],
        ["export-liggghts"],
        ["run", "--angle", "steep"],
    ],
)
def test_argparse_errors_exit_2(argv, capsys):
    assert main(argv) == 2
    assert "Traceback" not in capsys.readouterr().err


# ---------------------------------------------------------------------------- run, with a fake engine


class _FakeResults:
    n_inserted, n_exited, n_lost = 150, 140, 3
    segregation_intensity, segregation_intensity_weighted = 0.123456, 0.0456
    segregation_noise_floor, segregation_noise_floor_weighted = 0.0789, 0.0321
    message = "ran 5000 steps"


def test_run_calls_the_engine(tmp_path, monkeypatch, capsys):
    calls = {}

    def simulate(config, angle_deg=None, seed=None, progress=True, checkpoint=None, **options):
        calls["simulate"] = (config, angle_deg, seed, progress)
        calls["options"] = options
        return _FakeResults()

    def write_results(path, results_list, command, output=None):
        calls["write"] = (str(path), results_list, command)

    monkeypatch.setitem(sys.modules, "jaxchute.engine", types.SimpleNamespace(simulate=simulate))
    monkeypatch.setitem(sys.modules, "jaxchute.results", types.SimpleNamespace(write_results=write_results))
    monkeypatch.chdir(tmp_path)
    small = str(ROOT / "configs" / "small.toml")
    argv = [
        "run",
        small,
        "--set",
        "chute.angle_deg=15",
        "--angle",
        "45",
        "--seed",
        "7",
        "--set",
        "run.precision=float64",
        "--out",
        "r.h5",
    ]
    assert main(argv) == 0

    config, angle, seed, progress = calls["simulate"]
    assert (angle, seed, progress) == (45.0, 7, True)  # --angle beats --set
    assert (config.chute.angle_deg, config.insertion.seed) == (45.0, 7)
    assert config.run.precision == "float64" and config.chute.length == 0.25
    # the room kept beside the compilation cache, the larger subset sizes compiled ahead
    assert calls["options"] == {"remember": True, "compile_ahead": True}
    path, results_list, command = calls["write"]
    assert path == "r.h5" and len(results_list) == 1 and isinstance(results_list[0], _FakeResults)
    assert command.startswith("jaxchute run ") and "--angle 45" in command

    out = capsys.readouterr().out
    for part in (
        "angle 45 deg",
        "seed 7",
        "inserted 150",
        "exited 140",
        "lost 3",
        "S = 0.1235",
        "S_w = 0.0456",
        "noise_floor = 0.0789",
        "noise_floor_w = 0.0321",
        "ran 5000 steps",
        "r.h5",
    ):
        assert part in out, (part, out)


def test_run_checks_the_output_path_before_simulating(tmp_path, monkeypatch, capsys):
    def simulate(*a, **k):
        raise AssertionError("must not simulate")

    monkeypatch.setitem(sys.modules, "jaxchute.engine", types.SimpleNamespace(simulate=simulate))
    monkeypatch.setitem(sys.modules, "jaxchute.results", types.SimpleNamespace(write_results=simulate))
    assert main(["run", "--out", str(tmp_path / "no" / "such" / "dir" / "r.h5")]) == 2
    assert main(["run", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("jaxchute: error: --out") for line in err)


def _fake_engine(monkeypatch, results=None, raises=None, during=None):
    """A stand-in engine and writer: no jax; `during()` is called while the "run" runs. The
    writer moves its file into place as the real one does (through the command's claim).
    Returns the list of writes."""
    writes = []

    def simulate(config, angle_deg=None, seed=None, progress=True, checkpoint=None, **options):
        if during is not None:
            during()
        if raises is not None:
            raise raises
        return results or _FakeResults()

    def write_results(path, results_list, command, output=None):
        writes.append(str(path))
        tmp = Path(path).with_name(f".{Path(path).name}.tmp")
        tmp.write_text("new")
        output.commit(tmp)

    monkeypatch.setitem(sys.modules, "jaxchute.engine", types.SimpleNamespace(simulate=simulate))
    monkeypatch.setitem(sys.modules, "jaxchute.results", types.SimpleNamespace(write_results=write_results))
    return writes


def test_existing_results_file_needs_overwrite(tmp_path, monkeypatch, capsys):
    writes = _fake_engine(monkeypatch)
    old = tmp_path / "r.h5"
    old.write_text("old")
    assert main(["run", "--out", str(old)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists" in err[0] and "--overwrite" in err[0]
    assert old.read_text() == "old" and not writes
    assert main(["run", "--out", str(old), "--overwrite"]) == 0
    assert old.read_text() == "new"


class _FaultyResults(_FakeResults):
    message = "run stopped: particle 3 blew up at step 120 (t = 0.001200 s)"
    extra_attrs = {"completed": False, "fault": True}
    angle_deg, seed = 30.0, 0


def test_a_numerical_fault_exits_3_after_writing(tmp_path, monkeypatch, capsys):
    writes = _fake_engine(monkeypatch, results=_FaultyResults())
    assert main(["run", "--out", str(tmp_path / "f.h5")]) == 3
    assert writes == [str(tmp_path / "f.h5")]
    err = capsys.readouterr().err
    assert "numerical fault" in err and "blew up" in err and "Traceback" not in err


def test_an_interrupt_exits_130_without_traceback(tmp_path, monkeypatch, capsys):
    old = tmp_path / "r.h5"
    old.write_text("old")
    writes = _fake_engine(monkeypatch, raises=KeyboardInterrupt())
    assert main(["run", "--out", str(old), "--overwrite"]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "Traceback" not in err and old.read_text() == "old" and not writes


def test_a_file_that_appears_at_out_during_the_run_is_not_replaced(tmp_path, monkeypatch, capsys):
    out = tmp_path / "r.h5"
    writes = _fake_engine(monkeypatch, during=lambda: out.write_text("theirs"))
    assert main(["run", "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    kept = tmp_path / "r.kept-1.h5"
    assert line.startswith("jaxchute: error: --out") and str(out) in line and str(kept) in line, line
    assert writes and out.read_text() == "theirs" and kept.read_text() == "new"
    assert not (tmp_path / "r.h5.lock").exists()


def test_two_commands_writing_one_path_cannot_both_run(tmp_path, monkeypatch, capsys):
    out = tmp_path / "r.h5"
    second = {}

    def start_another():  # a second command on the same --out while the first one runs
        second["status"] = main(["run", "--out", str(out)])
        second["err"] = capsys.readouterr().err

    _fake_engine(monkeypatch, during=start_another)
    assert main(["run", "--out", str(out)]) == 0
    assert second["status"] == 2
    (line,) = second["err"].strip().splitlines()
    assert "another jaxchute command" in line and str(out) in line, line
    assert out.read_text() == "new"


def test_cache_dir_that_is_a_file_is_refused_before_the_run(tmp_path, monkeypatch, capsys):
    _fake_engine(monkeypatch, raises=AssertionError("must not simulate"))
    (tmp_path / "afile").write_text("x")
    for folder in (tmp_path / "afile", tmp_path / "afile" / "below"):
        monkeypatch.setenv("JAXCHUTE_CACHE_DIR", str(folder))
        assert main(["run", "--out", str(tmp_path / "r.h5")]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line.startswith("jaxchute: error: JAXCHUTE_CACHE_DIR") and str(tmp_path / "afile") in line, line
        assert "allowed: a directory" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_sigterm_exits_143_without_traceback(tmp_path, monkeypatch, capsys):
    import signal

    old = tmp_path / "r.h5"
    old.write_text("old")
    writes = _fake_engine(monkeypatch, during=lambda: os.kill(os.getpid(), signal.SIGTERM))
    assert main(["run", "--out", str(old), "--overwrite"]) == 143
    err = capsys.readouterr().err
    assert "terminated (SIGTERM)" in err and "Traceback" not in err and old.read_text() == "old" and not writes
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # main puts the handler back


REPLAYS = {  # file content -> parts of the one line
    "non-numeric": (b"t_release_s,diameter_m,x_m,y_m\n0.1,0.002,0,0\n0.2,abc,0,0\n", ["row 3", "diameter_m", "'abc'"]),
    "short row": (b"t_release_s,diameter_m,x_m,y_m\n0.1,0.002,0\n", ["row 2", "3 cells", "4"]),
    "binary": (bytes(range(256)) * 4, ["cannot read it", "UTF-8"]),
    "NaN time": (b"t_release_s,diameter_m,x_m,y_m\nnan,0.002,0,0\n", ["row 2", "t_release_s", "not finite"]),
    "off the face": (b"t_release_s,diameter_m,x_m,y_m\n0.1,0.002,0.5,0\n", ["row 2", "x_m", "0.5", "face_x"]),
    "no such species": (b"t_release_s,diameter_m,x_m,y_m\n0.1,0.005,0,0\n", ["diameter_m", "0.005", "0.002, 0.003"]),
    "no header": (b"", ["row 1", "t_release_s"]),
    "negative time": (b"t_release_s,diameter_m,x_m,y_m\n-1,0.002,0,0\n", ["t_release_s", "negative"]),
}


@pytest.mark.parametrize("name", list(REPLAYS))
def test_bad_replay_files_are_one_line_before_jax(name, tmp_path, monkeypatch, capsys):
    content, parts = REPLAYS[name]
    _fake_engine(monkeypatch, raises=AssertionError("must not simulate"))
    (tmp_path / "in.csv").write_bytes(content)
    assert main(["run", "--set", f"insertion.replay={tmp_path / 'in.csv'}", "--out", str(tmp_path / "r.h5")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    for part in ["jaxchute: error: insertion.replay", "in.csv", *parts]:
        assert part in line, (part, line)
    assert "np.float64" not in line


def test_output_paths_are_checked_for_every_command(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    bad = [
        ["run", "--out", str(tmp_path / "afile" / "r.h5")],
        ["sweep", "--out", str(tmp_path / "afile" / "r.h5")],
        ["optimise", "--out", str(tmp_path / "afile" / "r.h5")],
        ["run", "--out", "/proc/r.h5"],
        ["export-liggghts", "--out", str(tmp_path / "afile")],
        ["export-liggghts", "--out", str(tmp_path / "afile" / "deck")],
        ["export-liggghts", "--out", "/proc/deck"],
        ["sweep", "--figures", str(tmp_path / "afile"), "--out", str(tmp_path / "s.h5")],
    ]
    for argv in bad:
        assert main(argv) == 2, argv
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line.startswith("jaxchute: error: --") and "allowed:" in line, line
