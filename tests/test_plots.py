"""`jaxchute plot` and jaxchute.plots on small fake results files (no simulation, no jax)."""

import math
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
bin_width = {bin_width}
"""


def fake_run(angle, seed, n=300, T=60, snapshots=False, bin_width=0.05, n_lost=2):
    """A duck-typed Results: a short series and a few hundred exits that look like a chute run."""
    rng = np.random.default_rng(1000 * int(angle) + seed)
    speed = 2.0 + angle / 30.0
    t_first = 0.4 + 10.0 / angle
    exit_time = np.sort(t_first + rng.gamma(4.0, 0.08, n))
    species = (rng.random(n) < 0.45).astype(int)  # ~0.7 of the volume large
    d = np.where(species == 1, 0.003, 0.002)
    summary = summarize_exits(exit_time, d, species == 1, 0.7, bin_width, n_permutations=5)
    time = 0.01 * np.arange(1, T + 1) * (exit_time.max() / (0.01 * T))
    v = np.stack([rng.normal(0, 0.01, T), -0.1 * np.exp(-time / 0.2), speed * time / time[-1]], axis=1)
    v[0] = np.nan  # nobody in the chute yet
    by_species = np.stack([v * 0.98, v * 1.02], axis=1)
    n_in = np.clip(np.interp(time, [0, 0.4, t_first, exit_time.max()], [0, n, n, 0]), 0, n)
    run = SimpleNamespace(
        angle_deg=float(angle),
        seed=seed,
        config_toml=CONFIG.format(angle=float(angle), bin_width=bin_width),
        n_inserted=n + n_lost,
        n_exited=n,
        n_lost=n_lost,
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


@pytest.mark.slow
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


# ------------------------------------------------------------------------------------------
# What the figures say: labels, bins, rounding, legends (issue 18, item 6).
# ------------------------------------------------------------------------------------------


def drawn_figures(monkeypatch, paths, out, **kw):
    """{file name: matplotlib Figure} of everything plot_files draws (and still writes)."""
    import jaxchute.plots as plots

    figures = {}
    save = plots._save

    def keep(fig, out_dir, name, written):
        figures[name] = fig
        save(fig, out_dir, name, written)

    monkeypatch.setattr(plots, "_save", keep)
    notes = []
    plot_files(paths, out, note=notes.append, **kw)
    return figures, notes


def all_texts(fig) -> list:
    import matplotlib.text

    return [t.get_text() for t in fig.findobj(matplotlib.text.Text) if t.get_text()]


def legend_texts(fig) -> list:
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    return [t.get_text() for lg in legends for t in lg.get_texts()]


def long_numbers(text: str) -> list:
    """Decimal numbers in ``text`` with more than 4 significant digits ('2.66667', '23.3333')."""
    import re

    return [m for m in re.findall(r"\d+\.\d+", text) if len(m.replace(".", "").lstrip("0")) > 4]


def test_long_numbers_finds_unrounded_values():
    assert long_numbers("20° (3 seeds 0,1,2), 2.66667 mean lost; 300.667 exits, 23.3333°") == [
        "2.66667",
        "300.667",
        "23.3333",
    ]
    assert long_numbers("2.67 lost, median 0.350 s, S = 0.045, 22.5°, 50 ms, 0.0125") == []


def test_mean_velocity_is_not_called_mean_speed(results_file, tmp_path, monkeypatch):
    figures, _ = drawn_figures(monkeypatch, results_file, tmp_path / "f")
    ax = figures["mean_speed.png"].axes[0]
    assert "mean velocity" in ax.get_ylabel() and "(m/s)" in ax.get_ylabel()
    assert "mean velocity" in ax.get_title().lower()
    for name, fig in figures.items():
        for text in all_texts(fig):
            assert "mean speed" not in text.lower(), (name, text)


@pytest.mark.parametrize("bin_width", [0.05, 0.04])
@pytest.mark.parametrize("seeds", [(0,), (0, 1, 2)])
def test_exit_histogram_uses_the_bins_of_S(bin_width, seeds, tmp_path, monkeypatch):
    runs = [fake_run(30.0, s, bin_width=bin_width) for s in seeds]
    path = write_results(tmp_path / "r.h5", runs, command="test")
    figures, _ = drawn_figures(monkeypatch, path, tmp_path / "f")
    fig = figures["exit_time_hist_30deg.png"]
    ax = fig.axes[0]
    import matplotlib.patches

    stairs = [p for p in ax.patches if isinstance(p, matplotlib.patches.StepPatch)]
    assert len(stairs) == 2  # small and large
    first_exit = min(float(r.exit_time.min()) for r in runs)
    for st in stairs:
        edges = np.asarray(st.get_data().edges)
        np.testing.assert_allclose(np.diff(edges), bin_width, rtol=1e-9)
        assert edges[0] == first_exit
        assert edges[-1] > max(float(r.exit_time.max()) for r in runs) >= edges[-2]
        if len(runs) == 1:  # exactly the bins S was computed on
            np.testing.assert_array_equal(edges, runs[0].bins.edges)
    ms = f"{bin_width * 1e3:g} ms"
    assert f"per {ms} bin" in ax.get_ylabel()
    assert f"bins of {ms}" in ax.get_title()
    assert f"per {ms} bin" in figures["phi_large_exit_30deg.png"].axes[1].get_ylabel()
    # the histogram holds every exit
    total = sum(np.asarray(st.get_data().values).sum() for st in stairs) * len(runs)
    assert total == pytest.approx(sum(r.exit_time.size for r in runs))


def test_no_unrounded_numbers_in_labels(tmp_path, monkeypatch):
    angle = 70.0 / 3.0  # 23.333...
    runs = [fake_run(angle, s, n=300 + s, n_lost=lost) for s, lost in zip((0, 1, 2), (2, 3, 3))]
    runs.append(fake_run(40.0, 0, snapshots=True))
    path = write_results(tmp_path / "r.h5", runs, command="test")
    figures, _ = drawn_figures(monkeypatch, path, tmp_path / "f")
    assert {"snapshot_40deg_s0.png", "exit_time_hist_23p3333deg.png"} <= set(figures)
    for name, fig in figures.items():
        for text in all_texts(fig):
            assert long_numbers(text) == [], (name, text)
    legend = legend_texts(figures["particles_in_chute.png"])
    assert any("23.33° (3 seeds 0,1,2), 2.67 lost over the rim on average" in t for t in legend), legend
    assert any("40° (seed 0), 2 lost over the rim" in t and "average" not in t for t in legend), legend
    hist = legend_texts(figures["exit_time_hist_23p3333deg.png"])
    assert all(" exits per seed, median " in t for t in hist if t != "species"), hist


@pytest.mark.slow
def test_titles_fit_in_their_figure(tmp_path, monkeypatch):
    """Angles with different seeds make long title lines: they are wrapped, not cut off."""
    runs = [fake_run(70.0 / 3.0, s) for s in (0, 1, 2)] + [fake_run(a, 0) for a in (30.0, 40.0, 50.0, 60.0)]
    path = write_results(tmp_path / "r.h5", runs, command="test")
    figures, _ = drawn_figures(monkeypatch, path, tmp_path / "f")
    for name, fig in figures.items():
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        titles = [fig._suptitle] + [t for ax in fig.axes for t in (ax.title, ax.xaxis.label, ax.yaxis.label)]
        for t in titles:
            if t is not None and t.get_text():
                box = t.get_window_extent(renderer)
                assert box.x0 >= -0.5 and box.x1 <= fig.bbox.width + 0.5, (name, t.get_text())


def test_optimisation_iterations_are_whole_numbers(tmp_path, monkeypatch):
    figures, _ = drawn_figures(monkeypatch, _optimisation_file(tmp_path / "opt.h5"), tmp_path / "f")
    ax = figures["optimisation_opt.png"].axes[0]
    ticks = [x for x in ax.get_xticks() if ax.get_xlim()[0] <= x <= ax.get_xlim()[1]]
    assert len(ticks) >= 2 and all(float(x).is_integer() for x in ticks), ticks


def _data_points(ax):
    """Display coordinates of the points drawn in ``ax``: markers, the vertices of lines,
    scatter offsets and the ends of error bars; those outside the axes are left out."""
    import matplotlib.collections
    import matplotlib.lines

    pts = []
    for artist in ax.get_children():
        if not artist.get_visible():
            continue
        if isinstance(artist, matplotlib.lines.Line2D):
            xy = np.asarray(artist.get_xydata(), dtype=float)
            if xy.size:
                pts.append(artist.get_transform().transform(xy))
        elif isinstance(artist, matplotlib.collections.LineCollection):
            for seg in artist.get_segments():
                if len(seg):
                    pts.append(artist.get_transform().transform(np.asarray(seg, dtype=float)))
        elif isinstance(artist, matplotlib.collections.PathCollection):
            off = np.asarray(artist.get_offsets(), dtype=float)
            if off.size:
                pts.append(artist.get_offset_transform().transform(off))
    if not pts:
        return np.empty((0, 2))
    pts = np.concatenate(pts)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    box = ax.bbox
    inside = (pts[:, 0] >= box.x0) & (pts[:, 0] <= box.x1) & (pts[:, 1] >= box.y0) & (pts[:, 1] <= box.y1)
    return pts[inside]


def covered_points(fig) -> list:
    """(legend, number of data points under it) for every legend of ``fig`` that covers some."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    out = []
    for lg in legends:
        box = lg.get_window_extent(renderer)
        for ax in fig.axes:
            p = _data_points(ax)
            n = int(np.sum((p[:, 0] > box.x0) & (p[:, 0] < box.x1) & (p[:, 1] > box.y0) & (p[:, 1] < box.y1)))
            if n:
                out.append((lg.get_title().get_text() or lg.get_texts()[0].get_text(), n))
    return out


def test_covered_points_sees_a_legend_on_data():
    from jaxchute.plots import _new_figure

    fig, ax = _new_figure()
    ax = ax[0, 0]
    ax.plot([0, 1], [0, 1], "o", label="points")
    ax.plot([0.5], [0.5], "s")
    ax.legend(loc="center")
    assert covered_points(fig) == [("points", 1)]


def _optimisation_file(path):
    runs = [fake_run(a, 0) for a in (25.0, 35.0, 30.0, 40.0)]
    group = {
        "angle_deg": np.array([30.0, 32.5, 35.0]),
        "objective": np.array([0.3, 0.28, 0.27]),
        "value_objective": np.array([0.29, 0.27, 0.265]),
        "gradient": np.array([-0.01, -0.005, 0.002]),
        "final_angle_deg": 34.5,
        "best_angle_deg": 35.0,
        "n_simulations": 6,
    }
    return write_results(path, runs, command="test", extra_groups={"optimisation": group})


def test_legends_cover_no_data(results_file, tmp_path, monkeypatch):
    """No legend lies on a marker, a scatter point, an error bar or a vertex of a curve."""
    snaps = write_results(tmp_path / "s.h5", [fake_run(30.0, 0, snapshots=True)], command="test")
    opt = _optimisation_file(tmp_path / "opt.h5")
    figures = {}
    for i, p in enumerate((results_file, snaps, opt)):
        figures.update(drawn_figures(monkeypatch, p, tmp_path / f"f{i}")[0])
    assert {"phi_large_exit_30deg.png", "snapshot_30deg_s0.png", "optimisation_opt.png"} <= set(figures)
    assert set(EXPECTED) <= set(figures)
    for name, fig in figures.items():
        assert covered_points(fig) == [], name


def test_phi_legend_keeps_clear_of_a_full_bin(tmp_path, monkeypatch):
    """phi = 1 in the first bins (only large particles leave first): the points near the top
    of the axes, where the legend used to be, stay visible."""
    runs = []
    for s in (0, 1):
        r = fake_run(30.0, s)
        early = r.exit_time < np.quantile(r.exit_time, 0.3)
        r.exit_species = np.where(early, 1, r.exit_species)
        d = np.where(r.exit_species == 1, 0.003, 0.002)
        r.bins = summarize_exits(r.exit_time, d, r.exit_species == 1, 0.7, 0.05, n_permutations=5)["bins"]
        runs.append(r)
    path = write_results(tmp_path / "r.h5", runs, command="test")
    figures, _ = drawn_figures(monkeypatch, path, tmp_path / "f")
    fig = figures["phi_large_exit_30deg.png"]
    assert np.nanmax(runs[0].bins.phi_large) == 1.0
    assert covered_points(fig) == []


def test_dotted_where_fewer_seeds(tmp_path, monkeypatch):
    """Where one seed's chute is already empty the mean over seeds is drawn dotted, and the
    title says so; with seeds of the same length, nothing is dotted."""
    short, long_ = fake_run(30.0, 0), fake_run(30.0, 1)
    short.series = {k: v[:40] for k, v in short.series.items()}  # ends 20 samples early
    path = write_results(tmp_path / "r.h5", [short, long_], command="test")
    figures, _ = drawn_figures(monkeypatch, path, tmp_path / "f")
    for name in ("mean_speed.png", "velocity_components.png", "velocity_by_species_30deg.png"):
        fig = figures[name]
        assert any(line.get_linestyle() == ":" for ax in fig.axes for line in ax.get_lines()), name
        assert any("dotted: the mean of fewer seeds" in t for t in all_texts(fig)), name

    same = [fake_run(30.0, 0), fake_run(30.0, 0)]
    path = write_results(tmp_path / "same.h5", same, command="test")
    figures, _ = drawn_figures(monkeypatch, path, tmp_path / "g")
    fig = figures["mean_speed.png"]
    assert not any(line.get_linestyle() == ":" for line in fig.axes[0].get_lines())
    assert not any("dotted" in t for t in all_texts(fig))


def test_an_angle_without_exits(tmp_path, monkeypatch):
    """A short run where nothing has left the chute yet: the other figures are drawn, its
    exit figures skipped with a note (this used to stop with a ValueError)."""
    empty = []
    for s in (0, 1):
        r = fake_run(20.0, s)
        r.exit_time, r.exit_species = np.empty(0), np.empty(0, dtype=int)
        r.exit_velocity, r.exit_release_time = np.empty((0, 3)), np.empty(0)
        r.n_exited = 0
        summary = summarize_exits(np.empty(0), np.empty(0), np.empty(0, bool), 0.7, 0.05, n_permutations=5)
        r.bins = summary["bins"]
        for k in ("segregation_intensity", "segregation_intensity_weighted"):
            setattr(r, k, summary[k])
        r.segregation_noise_floor = r.segregation_noise_floor_weighted = math.nan
        empty.append(r)
    path = write_results(tmp_path / "r.h5", empty + [fake_run(40.0, s) for s in (0, 1)], command="test")
    figures, notes = drawn_figures(monkeypatch, path, tmp_path / "f")
    assert "phi_large_exit_20deg.png" not in figures and "exit_time_hist_20deg.png" not in figures
    assert {"phi_large_exit_40deg.png", "exit_time_hist_40deg.png", "segregation_vs_angle.png"} <= set(figures)
    assert any("20°" in n and "no particle left the chute" in n for n in notes), notes
