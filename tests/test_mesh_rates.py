"""A moving mesh's rates per case (mesh.Rates in model.CaseInputs): one compiled program runs
a drum at several rpm (`sweep --over mesh_motion.rpm=...`, `optimise --params mesh_motion.rpm`).

The physics is tests/test_mesh_motion.py's: a sphere set on a plate that slides (or turns)
under it ends at 2/7 of the plate's speed, here with the plate's speed a case's traced rate
and not the compiled model's. Runs in float64."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_mesh_motion import FLOOR, MU, G, _model, _plate, _resting

from jaxchute import estimators, parameters, validation, vessels
from jaxchute.cli import main
from jaxchute.config import ConfigError, MeshMotion, load_config
from jaxchute.model import case_inputs
from jaxchute.results import load_results, run_config

DRUM = str(Path(__file__).resolve().parents[1] / "configs" / "drum.toml")
# the packaged drum with 40 beads, poured in by 0.025 s and turning from 0.05 s to 0.1 s
TINY = ["insertion.n_particles=40", "run.t_end=0.1", "mesh_motion.0.start=0.05", "mesh_motion.1.start=0.05"]


def _with(model, **motion):
    """The model's config with its one mesh moving as `motion` (a case of the model's shape)."""
    (m,) = model.case.mesh_motion
    return dataclasses.replace(model.case, mesh_motion=(dataclasses.replace(m, **motion),))


def test_a_belt_at_a_case_speed_ends_at_two_sevenths_of_it(tmp_path):
    """The model compiled for a belt at 0.2 m/s, the case's belt at 0.1 m/s (its traced rate):
    the sphere ends at 2/7 of 0.1 m/s, to 1 % as at the compiled speed (test_mesh_motion)."""
    model = _model(_plate(tmp_path / "belt.stl"), velocity=(0.0, 0.0, 0.2))
    u = 0.1
    t_star = 2 * u / (7 * MU * G)
    n = int(round((t_star + 0.02) / model.dt))
    _, v, _, _ = validation._trajectory(
        model, validation._inflow([_resting()], [[0.0, 0.0, 0.0]]), (0.0, -G, 0.0), n, _with(model, velocity=(0, 0, u))
    )
    assert np.mean(v[-int(0.01 / model.dt) :, 0, 2]) == pytest.approx(2 * u / 7, rel=1e-2)


def test_a_turntable_at_a_case_rpm_drags_the_sphere_at_its_speed(tmp_path):
    """Compiled at 30 rpm, run at 60: the surface under the sphere (3 cm from the axis) moves at
    Omega rho of 60 rpm, and the sphere ends at 2/7 of it, to 2 % (test_mesh_motion's)."""
    rho = 0.03
    model = _model(_plate(tmp_path / "turntable.stl"), rpm=30.0, axis=(0.0, 1.0, 0.0), point=(0.0, FLOOR, 0.5))
    u = 2 * math.pi * 60 / 60 * rho
    t_star = 2 * u / (7 * MU * G)
    _, v, _, _ = validation._trajectory(
        model,
        validation._inflow([_resting(x0=rho)], [[0.0, 0.0, 0.0]]),
        (0.0, -G, 0.0),
        int(round(3 * t_star / model.dt)),
        _with(model, rpm=60.0),
    )
    assert -v[-1, 0, 2] == pytest.approx(2 * u / 7, rel=2e-2)


def test_a_case_that_moves_its_mesh_otherwise_is_refused(tmp_path):
    """Only the rates and the removal time are a case's: another start, a removal of a mesh the
    program never removes, or a motion where the compiled mesh is at rest, is another program
    (one line naming the mesh)."""
    model = _model(_plate(tmp_path / "belt.stl"), velocity=(0.0, 0.0, 0.2))
    for motion, words in (({"start": 0.1}, "from 0.1 s"), ({"remove_at": 0.2}, "removed at 0.2 s")):
        with pytest.raises(
            ConfigError, match=f"mesh_motion of .*belt.stl.*{words}.*allowed: other rpm, velocity or remove_at"
        ):
            case_inputs(model, 0.0, _with(model, **motion))
    still = _model(_plate(tmp_path / "still.stl"))
    moving = dataclasses.replace(still.case, mesh_motion=(MeshMotion(file=still.case.chute.mesh[0], rpm=10.0),))
    with pytest.raises(ConfigError, match="where the compiled case has no motion"):
        case_inputs(still, 0.0, moving)


def test_the_turning_speed_keeps_each_mesh_sense_and_the_model_is_the_fastest():
    cfg = load_config(DRUM, ["mesh_motion.1.rpm=-20"])  # the end caps turning the other way
    at = parameters.config_at(cfg, {"mesh_motion.rpm": 50.0})
    assert [m.rpm for m in at.mesh_motion] == [50.0, -50.0]
    assert parameters.values_of(at, ["mesh_motion.rpm"]) == [50.0]
    slow = parameters.config_at(cfg, {"mesh_motion.rpm": 5.0})
    assert [m.rpm for m in parameters.fastest(slow, [at, cfg]).mesh_motion] == [50.0, -50.0]
    with pytest.raises(ConfigError, match=r"mesh_motion.rpm = 0.0: allowed: a turning speed > 0"):
        parameters.config_at(cfg, {"mesh_motion.rpm": 0.0})
    with pytest.raises(ConfigError, match="no \\[\\[mesh_motion\\]\\] turns"):
        parameters.config_at(load_config(None), {"mesh_motion.rpm": 10.0})
    with pytest.raises(ConfigError, match="--over mesh_motion.1.rpm: a \\[\\[mesh_motion\\]\\] key"):
        parameters.check_keys(["mesh_motion.1.rpm"], flag="--over")


def test_a_drum_bed_objective_needs_a_turning_mesh_and_the_smoothed_estimator():
    with pytest.raises(ConfigError, match="no \\[\\[mesh_motion\\]\\] turns"):
        load_config(None, ['optimise.objective="radial_segregation"'])
    with pytest.raises(ConfigError, match='allowed: optimise.estimator = "smoothed"'):
        load_config(DRUM, ['optimise.objective="radial_segregation"', 'optimise.estimator="pathwise"'])


def test_the_cross_section_of_a_drum_is_across_and_up():
    """A drum turning about z with gravity -y: x across, y up (vessels' convention); about x
    with gravity -z: the section's y is +z and its x is (+z) x (+x) = +y."""
    p = np.array([[0.01, 0.02, 0.5]])
    np.testing.assert_allclose(vessels.cross_section(p, (0, 0, 1), (0, 0, 0), (0, 1, 0)), [[0.01, 0.02]])
    np.testing.assert_allclose(vessels.cross_section(p, (1, 0, 0), (0.5, 0, 0), (0, 0, 1)), [[0.02, 0.5]])


def test_a_sweep_over_rpm_is_one_program_and_each_case_is_its_single_run(tmp_path, monkeypatch, capsys):
    """`sweep --over mesh_motion.rpm=20,120`: both rpm in one vmapped batch; the 120-rpm case
    gives the bed (radial segregation, repose angle: from every bead's final position) of `run`
    at 120 rpm, to the bit: a case's rates are its traced inputs, the batch the same arithmetic
    per slot."""
    drum = DRUM
    monkeypatch.chdir(tmp_path)
    sets = [x for s in TINY for x in ("--set", s)]
    assert main(["sweep", drum, "--over", "mesh_motion.rpm=20,120", "--seeds", "0", "--out", "s.h5", *sets]) == 0
    out = capsys.readouterr().out
    assert "mesh_motion.rpm" in out and "radial_segregation" in out
    swept, _ = load_results("s.h5")
    assert [run_config(r.config_toml).mesh_motion[0].rpm for r in swept] == [20.0, 120.0]
    turn = [x for k in (0, 1) for x in ("--set", f"mesh_motion.{k}.rpm=120")]  # the batch's second case alone
    assert main(["run", drum, "--out", "r.h5", *sets, *turn]) == 0
    (single,), _ = load_results("r.h5")
    for key in ("radial_segregation", "repose_angle_deg"):
        assert swept[1].attrs[key] == single.attrs[key]
    assert swept[0].attrs["repose_angle_deg"] != swept[1].attrs["repose_angle_deg"]  # the rates did enter
    assert main(["plot", "s.h5", "--out", "figures"]) == 0  # the bed against the rpm, not the angle's figures
    assert sorted(p.name for p in Path("figures").iterdir()) == ["sweep_over_mesh_motion_rpm.png"]
    with h5py.File("s.h5") as f:
        assert (
            f["runs"]["0000"].attrs["sweep_key"] == "mesh_motion.rpm"
            and f["runs"]["0001"].attrs["sweep_value"] == 120.0
        )


def test_the_smoothed_estimator_reads_a_drum_bed():
    """A bed objective is the size of the run's own index (engine.collect), whatever has exited:
    fines in the core (> 0) or outside (< 0) are both segregated."""
    cfg = load_config(DRUM, ['optimise.objective="radial_segregation"'])

    class Run:
        n_exited = 0
        extra_attrs = {"radial_segregation": -0.125}

    values = estimators.scalars_of(Run(), cfg)
    assert values["objective"] == 0.125 and math.isnan(values["mean_exit_speed"])


def test_optimise_moves_a_drum_rpm_on_its_bed(tmp_path, monkeypatch, capsys):
    """`optimise --params mesh_motion.rpm` on the drum's radial segregation: one iteration of one
    antithetic pair, both runs inside the bounds, the path written under the key's name."""
    monkeypatch.chdir(tmp_path)
    sets = [x for s in [*TINY, 'optimise.objective="radial_segregation"'] for x in ("--set", s)]
    argv = ["optimise", DRUM, "--params", "mesh_motion.rpm", "--bounds", "mesh_motion.rpm=10,60", "--init"]
    argv += ["mesh_motion.rpm=30", "--steps", "1", "--seeds", "0", "--out", "o.h5", *sets]
    assert main([*argv, "--set", "optimise.n_perturbations=1"]) == 0
    with h5py.File("o.h5") as f:
        g = f["optimisation"]
        assert g["mesh_motion.rpm"][:].tolist() == [30.0] and g.attrs["n_simulations"] == 2
        assert np.isfinite(g["value_objective"][0]) and np.isfinite(g["mesh_motion.rpm.gradient"][0]).all()
        rpm = [run_config(r.attrs["config_toml"]).mesh_motion[0].rpm for r in f["runs"].values()]
    assert all(10.0 <= x <= 60.0 for x in rpm) and rpm[0] != rpm[1]


@pytest.mark.slow
def test_an_interrupted_sweep_over_rpm_resumes_to_the_same_results(tmp_path, monkeypatch, capsys):
    """tests/test_checkpoint.py's check for `sweep --over`: a Ctrl-C at the third chunk
    boundary, then `jaxchute resume`, gives the results file of a sweep that never stopped."""
    from test_checkpoint import _interrupt_after

    monkeypatch.chdir(tmp_path)
    argv = ["sweep", DRUM, "--over", "mesh_motion.rpm=20,120", "--seeds", "0"]
    argv += [x for s in TINY for x in ("--set", s)]
    assert main([*argv, "--out", "whole.h5"]) == 0
    _interrupt_after(monkeypatch, 3)
    assert main([*argv, "--set", "run.checkpoint_every=1e-9", "--out", "cut.h5"]) == 130
    assert "jaxchute resume cut.h5.checkpoint" in capsys.readouterr().err
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    assert main(["resume", "cut.h5.checkpoint"]) == 0
    assert not Path("cut.h5.checkpoint").exists()
    (a, _), (b, _) = load_results("whole.h5"), load_results("cut.h5")
    assert len(a) == len(b) == 2
    for x, y in zip(a, b):  # every attribute but the clock's and the config's checkpoint_every (NaN equal to NaN)
        clock = {"wall_time_s", "created", "config_toml"}
        np.testing.assert_equal(
            {k: v for k, v in x.attrs.items() if k not in clock}, {k: v for k, v in y.attrs.items() if k not in clock}
        )
        for key in x.series:
            np.testing.assert_array_equal(x.series[key], y.series[key], err_msg=key)


def test_a_plug_held_by_a_settle_stays_past_its_removal(tmp_path):
    """A fill's settle holds the meshes still and in place (mesh.Rates.still, filling._held):
    the plate removed at 10 ms in test_mesh_motion still carries the sphere at 30 ms, resting
    (|v_y| below 1e-3 m/s, as before the removal there), where the run's own rates drop it."""
    from jaxchute import driver, filling
    from jaxchute.chunk import trajectory

    model = _model(_plate(tmp_path / "plug.stl"), remove_at=0.01)
    inflow = validation._inflow([_resting()], [[0.0, 0.0, 0.0]])
    inputs = case_inputs(model, 0.0)._replace(gravity=np.asarray((0.0, -G, 0.0), model.dtype))
    held = filling._held(inputs)
    assert float(held.mesh_rates.remove_at[0]) == math.inf and float(inputs.mesh_rates.remove_at[0]) == 0.01
    for case, resting in ((held, True), (inputs, False)):
        (run,), _ = driver.run(model, [driver.Case(case, inflow)], observe=trajectory, last_step=3000)
        v = np.asarray(run.series["velocity"])[:, 0]
        assert (np.max(np.abs(v[1500:, 1])) < 1e-3) == resting
