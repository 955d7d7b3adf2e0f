"""`jaxchute plot` and jaxchute.plots on small fake results files (no simulation, no jax)."""

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

try:
    import jaxchute  # noqa: F401
except ImportError:  # not installed: run from the source tree
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

pytest.importorskip("matplotlib")

from jaxchute.cli import main
from jaxchute.observables import summarize_exits
from jaxchute.plots import PlotInputError, angle_tag, plot_files
from jaxchute.results import write_results

CONFIG = """\
[[species]]
name = "small"
diameter = 0.002
mass_fraction = 0.3
[[species]]
name = "large"
diameter = 0.003
mass_fraction = 0.7
[chute]
length = 1.3
radius = 0.025
angle_deg = {angle}
[analysis]
bin_width = 0.05
"""


def fake_run(angle, seed, n=300, T=60, snapshots=False):
    """A duck-typed Results: a short series and a few hundred exits that look like a chute run."""
    rng = np.random.default_rng(1000 * int(angle) + seed)
    speed = 2.0 + angle / 30.0
    t_first = 0.4 + 10.0 / angle
    exit_time = np.sort(t_first + rng.gamma(4.0, 0.08, n))
    species = (rng.random(n) < 0.45).astype(int)  # ~0.7 of the volume large
    d = np.where(species == 1, 0.003, 0.002)
    summary = summarize_exits(exit_time, d, species == 1, 0.7, 0.05, n_permutations=5)
    time = 0.01 * np.arange(1, T + 1) * (exit_time.max() / (0.01 * T))
    v = np.stack([rng.normal(0, 0.01, T), -0.1 * np.exp(-time / 0.2), speed * time / time[-1]], axis=1)
    v[0] = np.nan  # nobody in the chute yet
    by_species = np.stack([v * 0.98, v * 1.02], axis=1)
    n_in = np.clip(np.interp(time, [0, 0.4, t_first, exit_time.max()], [0, n, n, 0]), 0, n)
    run = SimpleNamespace(
        angle_deg=float(angle),
        seed=seed,
        config_toml=CONFIG.format(angle=float(angle)),
        n_inserted=n + 2,
        n_exited=n,
        n_lost=2,
        segregation_intensity=summary["segregation_intensity"],
        segregation_intensity_weighted=summary["segregation_intensity_weighted"],
        segregation_noise_floor=summary["segregation_noise_floor"],
        segregation_noise_floor_weighted=summary["segregation_noise_floor_weighted"],
        exit_time=exit_time,
        exit_species=species,
        exit_velocity=np.c_[np.zeros(n), np.zeros(n), rng.normal(speed, 0.2, n)],
        exit_release_time=rng.uniform(0, 0.4, n),
        series={"time": time, "n_in_chute": n_in.round(), "velocity_mean": v, "velocity_mean_by_species": by_species},
        bins=summary["bins"],
        extra_attrs={"message": "completed", "completed": True, "phi_bar": 0.7},
    )
    if snapshots:
        m = 120
        run.snapshots = {
            f"{k:04d}": {
                "time": 0.2 * (k + 1),
                "position": np.c_[rng.uniform(-0.02, 0.02, m), rng.uniform(-0.025, 0.0, m), rng.uniform(0.3, 1.0, m)],
                "species": rng.integers(0, 2, m),
                "radius": rng.choice([0.001, 0.0015], m),
            }
            for k in range(3)
        }
    return run


@pytest.fixture(scope="module")
def results_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("plots") / "fake.h5"
    runs = [fake_run(a, s) for a in (30.0, 60.0) for s in (0, 1)]
    write_results(path, runs, command="test")
    return path


def assert_not_blank(path: Path):
    import matplotlib.image

    img = matplotlib.image.imread(str(path))
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200, img.shape
    rgb = img[..., :3]
    assert float(rgb.std()) > 0.02, f"{path.name} looks blank"
    colours = np.unique((rgb.reshape(-1, 3) * 255).astype(np.uint8), axis=0)
    assert len(colours) > 20, f"{path.name}: only {len(colours)} colours"


EXPECTED = [
    "mean_speed.png",
    "velocity_components.png",
    "velocity_by_species_30deg.png",
    "velocity_by_species_60deg.png",
    "particles_in_chute.png",
    "phi_large_exit_30deg.png",
    "phi_large_exit_60deg.png",
    "segregation_vs_angle.png",
    "exit_time_hist_30deg.png",
    "exit_time_hist_60deg.png",
]


def test_plot_files(results_file, tmp_path):
    notes = []
    written = plot_files(results_file, tmp_path / "figs", note=notes.append)
    assert sorted(p.name for p in written) == sorted(EXPECTED)
    for p in written:
        assert p.is_file()
        assert_not_blank(p)
    assert len(notes) == 1 and "snapshots" in notes[0]  # none in the file: skipped, said so


def test_cli_plot(results_file, tmp_path, capsys):
    out = tmp_path / "cli_figs"
    assert main(["plot", str(results_file), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert sorted(Path(x).name for x in lines) == sorted(EXPECTED)
    assert all(Path(x).parent == out and Path(x).is_file() for x in lines)
    assert "snapshots" in captured.err
    for x in lines:
        assert_not_blank(Path(x))


def test_several_files_one_seed_and_snapshots(tmp_path, capsys):
    a = write_results(tmp_path / "a.h5", [fake_run(30.0, 0, snapshots=True)], command="test")
    b = write_results(tmp_path / "b.h5", [fake_run(45.0, 0)], command="test")
    assert main(["plot", str(a), str(b), "--out", str(tmp_path / "f"), "--time", "0.4"]) == 0
    captured = capsys.readouterr()
    names = {Path(x).name for x in captured.out.splitlines()}
    assert {"snapshot_30deg_s0.png", "phi_large_exit_45deg.png", "segregation_vs_angle.png"} <= names
    assert "snapshots" not in captured.err
    assert_not_blank(tmp_path / "f" / "snapshot_30deg_s0.png")


def test_default_out_dir(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_results(tmp_path / "one.h5", [fake_run(30.0, 3)], command="test")
    assert main(["plot", "one.h5"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines and all(Path(x).parent == Path("one_plots") for x in lines)


def test_missing_file(tmp_path, capsys):
    assert main(["plot", str(tmp_path / "none.h5"), "--out", str(tmp_path / "x")]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and "none.h5" in err and "no such results file" in err
    assert err.startswith("jaxchute: error: ")
    assert captured.out == ""
    assert not (tmp_path / "x").exists()


def test_not_hdf5(tmp_path, capsys):
    bad = tmp_path / "bad.h5"
    bad.write_text("not hdf5\n")
    assert main(["plot", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not an HDF5 results file" in err
    import h5py

    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["data"] = np.arange(3)
    assert main(["plot", str(other), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a jaxchute results file" in err
    with pytest.raises(PlotInputError):
        plot_files([other], tmp_path / "y")


def test_angle_tag():
    assert (angle_tag(30.0), angle_tag(22.5), angle_tag(-5.0)) == ("30deg", "22p5deg", "m5deg")


def test_other_commands_do_not_import_matplotlib(tmp_path):
    code = (
        "import sys; from jaxchute.cli import main; main(['plot', 'missing.h5']); "
        "main(['run', '--set', 'no.such=1']); "
        "print('matplotlib' in sys.modules, 'jax' in sys.modules)"
    )
    root = str(Path(__file__).resolve().parents[1])  # jaxchute need not be installed
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])))
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env)
    assert proc.stdout.strip() == "False False", proc.stdout + proc.stderr
