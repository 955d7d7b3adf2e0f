"""`optimise` checkpoints after every iteration (issue 30, part 2): a Ctrl-C in its second
iteration leaves FILE.h5.checkpoint (HDF5 data: the iterate, Adam's state as its leaves, the
histories with their runs, the random generator's state), and `jaxchute resume` goes on from it
to the results of an optimisation that never stopped, bit for bit."""

import h5py
import numpy as np
import pytest
from cases import SMALL

from jaxchute import checkpoint as ck
from jaxchute import estimators
from jaxchute.cli import main
from jaxchute.results import load_results

# tests/test_optimise.py's short chute: every particle leaves within ~0.07 s
ARGV = ["optimise", str(SMALL), "--init", "40", "--bounds", "35,55", "--steps", "2", "--seeds", "0"]
for setting in (
    "run.t_end=0.1",
    "chute.length=0.07",
    "insertion.n_particles=60",
    "run.dt=2e-5",
    'optimise.estimator="smoothed"',
    "optimise.n_perturbations=1",
):
    ARGV += ["--set", setting]


@pytest.mark.slow
def test_an_interrupted_optimisation_resumes_to_the_same_results(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main([*ARGV, "--out", "whole.h5"]) == 0
    assert not (tmp_path / "whole.h5.checkpoint").exists()  # done: the checkpoint goes

    real, calls = estimators.smoothed_many, {"n": 0}

    def interrupted(*args, **kwargs):  # Ctrl-C during the second iteration's simulations
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(estimators, "smoothed_many", interrupted)
    capsys.readouterr()
    assert main([*ARGV, "--out", "cut.h5"]) == 130
    err = capsys.readouterr().err
    assert "interrupted; what was computed is in the checkpoint cut.h5.checkpoint" in err, err
    assert not (tmp_path / "cut.h5").exists()
    meta, state = ck.load(tmp_path / "cut.h5.checkpoint")
    assert meta["command"] == "optimise" and state["descent"]["iteration"] == 1
    monkeypatch.setattr(estimators, "smoothed_many", real)

    assert main(["resume", "cut.h5.checkpoint"]) == 0
    assert not (tmp_path / "cut.h5.checkpoint").exists()
    with h5py.File(tmp_path / "whole.h5") as a, h5py.File(tmp_path / "cut.h5") as b:
        ga, gb = a["optimisation"], b["optimisation"]
        assert sorted(ga) == sorted(gb) and dict(ga.attrs) == dict(gb.attrs)
        for name in ga:
            np.testing.assert_array_equal(ga[name][()], gb[name][()], err_msg=name)
    (runs_a, _), (runs_b, _) = load_results(tmp_path / "whole.h5"), load_results(tmp_path / "cut.h5")
    assert len(runs_a) == len(runs_b) == 4  # 2 iterations of one antithetic pair
    for x, y in zip(runs_a, runs_b):
        assert (x.angle_deg, x.n_exited) == (y.angle_deg, y.n_exited)
        np.testing.assert_array_equal(x.exit_time, y.exit_time)


CALIBRATE = ["calibrate", str(SMALL), "--angle", "45", "--params", "wall.friction", "--steps", "2", "--seeds", "0"]
CALIBRATE += ["--pairs", "1"]  # the resumed run must keep it: 1 pair, then the centre and 2 pairs
for setting in ("run.t_end=0.1", "chute.length=0.07", "insertion.n_particles=60", "run.dt=2e-5"):
    CALIBRATE += ["--set", setting]


@pytest.mark.slow
def test_an_interrupted_calibration_resumes_to_the_same_results(tmp_path, monkeypatch, capsys):
    """The same for `calibrate`: its checkpoint also holds the observation, so `resume` reads no
    CSV file again."""
    from jaxchute import calibrate as cal

    monkeypatch.chdir(tmp_path)
    exits = cal.write_exits(tmp_path / "obs.csv", np.linspace(0.04, 0.09, 12), np.arange(12), np.full(12, 0.003))
    argv = [*CALIBRATE, "--exits", str(exits)]
    assert main([*argv, "--out", "whole.h5"]) == 0

    real, calls = cal.smoothed, {"n": 0}

    def interrupted(*args, **kwargs):  # Ctrl-C during the second iteration's simulations
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(cal, "smoothed", interrupted)
    assert main([*argv, "--out", "cut.h5"]) == 130
    assert "cut.h5.checkpoint" in capsys.readouterr().err
    monkeypatch.setattr(cal, "smoothed", real)
    exits.write_text("t_exit_s,id,diameter_m\n")  # the observation is the checkpoint's

    assert main(["resume", "cut.h5.checkpoint"]) == 0
    assert not (tmp_path / "cut.h5.checkpoint").exists() and (tmp_path / "calibration_cut.png").exists()
    with h5py.File(tmp_path / "whole.h5") as a, h5py.File(tmp_path / "cut.h5") as b:
        ga, gb = a["calibration"], b["calibration"]
        assert sorted(ga) == sorted(gb)
        for name in ga:
            np.testing.assert_array_equal(ga[name][()], gb[name][()], err_msg=name)
        assert {k: str(v) for k, v in ga.attrs.items()} == {k: str(v) for k, v in gb.attrs.items()}
        assert gb.attrs["n_simulations"] == 1 * 2 + (1 + 2 * 2)
