"""The paper's figures (Panda & Tan, Figs. 4-12) from jaxchute results files.

    paths = plot_files(["sweep.h5"], "figs")          # -> list of the PNG files written

Runs are grouped by chute angle; where an angle has several seeds, curves are the mean over
them with a band of +-1 sample standard deviation, and S is shown with error bars of the same.
Figures (``<a>`` is the angle in the file name, e.g. ``30deg``, ``22p5deg``):

=================================  ==========================================================
``mean_speed.png``                 \\|<v>\\|, the magnitude of the mean velocity (not the mean
                                   speed) of the particles in the chute vs time, per angle
``velocity_components.png``        <vx>, <vy>, <vz> vs time (three panels), per angle
``velocity_by_species_<a>.png``    the same per species (any number), one file per angle
``particles_in_chute.png``         number of particles in the chute vs time, per angle
``phi_large_exit_<a>.png``         large volume fraction of the exits vs exit time (the bins),
                                   the inserted fraction dashed, exits per bin behind
``segregation_vs_angle.png``       S and S_w vs angle, each with its noise floor
``exit_time_hist_<a>.png``         exit-time histograms per species, in bins of
                                   analysis.bin_width (the bins S is computed on)
``snapshot_<a>_s<seed>.png``       side and top view of the particles, coloured by species;
                                   only where the file holds ``snapshots`` (else skipped with
                                   a note)
=================================  ==========================================================

Host-side (numpy, h5py, matplotlib; never jax). matplotlib is imported only when a figure is
drawn, and only through its object API with the Agg canvas: no pyplot, no global backend change.
"""

from __future__ import annotations

import math
import sys
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["PlotInputError", "Case", "load_cases", "group_by_angle", "plot_files", "plot_runs", "angle_tag"]


class PlotInputError(ValueError):
    """A results file that cannot be plotted (missing, not HDF5, not jaxchute's, no runs),
    or matplotlib missing. The message is one line naming the file."""


# ------------------------------------------------------------------------------------------
# Input.
# ------------------------------------------------------------------------------------------


@dataclass
class Case:
    """One run of a results file with what the figures need from its config."""

    run: object  # jaxchute.results.Results
    source: str  # the file it came from
    species_names: list = field(default_factory=list)
    bin_width: float = 0.05  # s, analysis.bin_width
    chute_length: float = math.nan  # m
    chute_radius: float = math.nan  # m
    phi_bar: float = math.nan  # inserted large volume fraction
    large: int = -1  # index of the "large" species (analysis.large_species)
    sizes: list = field(default_factory=list)  # per species its diameters in words ("3 mm", "normal 3 ± 0.3 mm")
    large_diameter: float = 0.0  # m, analysis.large_diameter (0: "large" is the species `large`)

    @property
    def large_text(self) -> str:
        """What counts as large, in words."""
        if self.large_diameter > 0:
            return f"large: d ≥ {_num(self.large_diameter * 1e3)} mm"
        if self.species_names:
            return f"large: {self.species_names[self.large % len(self.species_names)]}"
        return "large: the last species"

    @property
    def angle(self) -> float:
        return float(self.run.angle_deg)

    @property
    def seed(self) -> int:
        return int(self.run.seed)


def _case(run, source: str) -> Case:
    """A run with what the figures need from its config (results.run_config). A run whose config
    is not one of this version (an older file) is drawn with the defaults: species named by
    index, the bins' own width, no chute outline."""
    from jaxchute.config import large_species_index
    from jaxchute.results import run_config

    try:
        cfg = run_config(getattr(run, "config_toml", ""))
    except ValueError:
        cfg = None
    species = cfg.species if cfg is not None else ()
    n_species = len(species)
    by_species = run.series.get("velocity_mean_by_species")
    if by_species is not None and np.ndim(by_species) == 3:
        n_species = max(n_species, int(np.shape(by_species)[1]))
    if run.exit_species.size:
        n_species = max(n_species, int(np.max(run.exit_species)) + 1)
    n_species = max(n_species, 1)
    unnamed = {0: "small", 1: "large"} if n_species == 2 else {}
    names = [species[i].name if i < len(species) else unnamed.get(i, f"species {i}") for i in range(n_species)]
    if cfg is None:
        edges = np.asarray(run.bins.edges, dtype=float)
        bin_width = float(np.median(np.diff(edges))) if edges.size >= 2 else 0.05
        return Case(run=run, source=source, species_names=names, bin_width=bin_width)
    large = large_species_index(cfg)
    large_diameter = cfg.analysis.large_diameter
    phi_bar = _float(run.extra_attrs.get("phi_bar"), math.nan)
    if not math.isfinite(phi_bar) and not large_diameter > 0:
        # one density for every species: the volume fraction is the mass fraction
        phi_bar = species[large].mass_fraction
    return Case(
        run=run,
        source=source,
        species_names=names,
        bin_width=cfg.analysis.bin_width,
        chute_length=cfg.chute.length,
        chute_radius=cfg.chute.radius,
        phi_bar=phi_bar,
        large=large,
        sizes=[_size_text(s) for s in species] if len(species) == n_species else [],
        large_diameter=large_diameter,
    )


def _size_text(species) -> str:
    """A species' diameters (config.Species) in words: "3 mm", "normal 3 ± 0.3 mm", "uniform 1.5-2.5 mm"."""
    mm = lambda x: _num(x * 1e3)
    if species.distribution == "constant":
        return f"{mm(species.diameter)} mm"
    if species.distribution == "uniform":
        lo, hi = species.bounds
        return f"uniform {mm(lo)}-{mm(hi)} mm"
    return f"{species.distribution} {mm(species.diameter)} ± {mm(species.sigma)} mm"


def _float(x, default: float) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return default


def load_cases(paths: Iterable) -> list[Case]:
    """Every run of every file, in file and group order. Raises :class:`PlotInputError`."""
    import h5py

    from jaxchute.results import load_results

    cases = []
    for p in paths:
        p = str(p)
        if not Path(p).is_file():
            raise PlotInputError(f"{p}: no such results file")
        try:
            is_h5 = h5py.is_hdf5(p)
        except OSError:
            is_h5 = False
        if not is_h5:
            raise PlotInputError(f"{p}: not an HDF5 results file")
        try:
            with h5py.File(p, "r") as f:
                has_runs = "runs" in f
            if not has_runs:
                raise PlotInputError(f"{p}: not a jaxchute results file (no /runs group)")
            runs, _ = load_results(p)
        except PlotInputError:
            raise
        except (KeyError, OSError, ValueError, TypeError) as e:
            raise PlotInputError(f"{p}: not a jaxchute results file ({' '.join(str(e).split())})") from None
        if not runs:
            raise PlotInputError(f"{p}: the results file holds no runs")
        cases += [_case(r, p) for r in runs]
    return cases


def group_by_angle(cases: Sequence[Case]) -> dict:
    """{angle_deg: [cases sorted by seed]}, angles ascending."""
    groups: dict = {}
    for c in cases:
        groups.setdefault(c.angle, []).append(c)
    return {a: sorted(groups[a], key=lambda c: c.seed) for a in sorted(groups)}


def angle_tag(angle: float) -> str:
    """File-name form of an angle: 30 -> '30deg', 22.5 -> '22p5deg', -5 -> 'm5deg'."""
    return f"{angle:g}".replace("-", "m").replace(".", "p") + "deg"


def _num(x, digits: int = 3) -> str:
    """A computed number as a label shows it: a whole number as such (2, 300), anything else
    to ``digits`` significant digits (2.66667 -> '2.67'); 'n/a' for NaN."""
    x = float(x)
    if not math.isfinite(x):
        return "n/a"
    if x == round(x) and abs(x) < 1e6:
        return str(int(round(x)))
    return f"{x:.{digits}g}"


def _fixed(x, decimals: int = 3) -> str:
    """A fraction or intensity in [0, 1] in a label: 0.2915 -> '0.292'; 'n/a' for NaN."""
    x = _float(x, math.nan)
    return f"{x:.{decimals}f}" if math.isfinite(x) else "n/a"


def _deg(angle: float) -> str:
    """An angle in a label: 30 -> '30', 22.5 -> '22.5', 23.333333 -> '23.33'."""
    return _num(angle, 4)


# ------------------------------------------------------------------------------------------
# Seed statistics.
# ------------------------------------------------------------------------------------------


def _series_on_grid(cases: Sequence[Case], key: str, grid: np.ndarray, after_end=None):
    """(n_runs, len(grid), ...) of series[key], interpolated linearly onto ``grid`` within each
    run's own time span; NaN outside it (``after_end`` after the end of a completed run)."""
    out = None
    for i, c in enumerate(cases):
        s = c.run.series
        t = np.asarray(s.get("time", []), dtype=float).reshape(-1)
        if key not in s or t.size == 0:
            continue
        v = np.asarray(s[key], dtype=float)
        if v.shape[0] != t.size:
            continue
        if out is None:
            out = np.full((len(cases), grid.size) + v.shape[1:], np.nan)
        flat = v.reshape(t.size, -1)
        res = np.full((grid.size, flat.shape[1]), np.nan)
        inside = (grid >= t[0] - 1e-12) & (grid <= t[-1] + 1e-12)
        for j in range(flat.shape[1]):
            res[inside, j] = np.interp(grid[inside], t, flat[:, j])
            # np.interp spreads a NaN sample only to its neighbours' intervals; keep exact NaNs
            nan_t = t[~np.isfinite(flat[:, j])]
            if nan_t.size:
                res[np.isin(np.round(grid, 9), np.round(nan_t, 9)), j] = np.nan
        if after_end is not None and getattr(c.run, "completed", False):
            res[grid > t[-1] + 1e-12] = after_end
        out[i] = res.reshape((grid.size,) + v.shape[1:])
    return out


def _time_grid(cases: Sequence[Case]) -> np.ndarray:
    ts = [np.asarray(c.run.series.get("time", []), dtype=float).reshape(-1) for c in cases]
    ts = [t for t in ts if t.size]
    return np.unique(np.round(np.concatenate(ts), 9)) if ts else np.empty(0)


def _mean_sd(a: np.ndarray, axis=0):
    """nan-mean and sample s.d. (NaN where fewer than two finite values) along ``axis``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        n = np.sum(np.isfinite(a), axis=axis)
        mean = np.nanmean(a, axis=axis)
        sd = np.nanstd(a, axis=axis, ddof=1)
    sd = np.where(n >= 2, sd, np.nan)
    return mean, sd


def _seeds_text(groups: dict) -> str:
    """'seeds 0, 1' when every angle has the same seeds, else per angle."""
    sets = {a: [c.seed for c in cs] for a, cs in groups.items()}
    distinct = {tuple(v) for v in sets.values()}
    if len(distinct) == 1:
        seeds = next(iter(distinct))
        return ("seed " if len(seeds) == 1 else "seeds ") + ", ".join(map(str, seeds))
    return "seeds " + "; ".join(f"{_deg(a)}°: {','.join(map(str, v))}" for a, v in sets.items())


def _angles_text(groups: dict) -> str:
    return ("angle " if len(groups) == 1 else "angles ") + ", ".join(f"{_deg(a)}°" for a in groups)


def _band_text(groups: dict, dotted: bool = False) -> str:
    n = max(len(cs) for cs in groups.values())
    text = "mean ± 1 s.d. over seeds" if n > 1 else "one seed per angle"
    return text + ("\n" + _DOTTED if dotted else "")


_DOTTED = "dotted: the mean of fewer seeds (the others' chutes already empty)"


def _subtitle(groups: dict, dotted: bool = False) -> str:
    """Angles, seeds and band of a figure by angle, on as many lines as they need."""
    return _lines([_angles_text(groups), _seeds_text(groups), *_band_text(groups, dotted).split("\n")])


def _lines(parts, width: int = 80) -> str:
    """``parts`` joined by '; ' in lines of at most about ``width`` characters (a title wider
    than its figure is cut off at both sides)."""
    lines = [parts[0]]
    for part in parts[1:]:
        if len(lines[-1]) + 2 + len(part) <= width:
            lines[-1] += "; " + part
        else:
            lines.append(part)
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------
# matplotlib (imported here only).
# ------------------------------------------------------------------------------------------


def _matplotlib():
    try:
        import matplotlib  # noqa: F401
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise PlotInputError("matplotlib is needed for the figures: pip install 'jaxchute[plot]'") from None
    return Figure, FigureCanvasAgg


def _new_figure(nrows=1, ncols=1, size=(7.0, 4.5), **kw):
    Figure, Canvas = _matplotlib()
    fig = Figure(figsize=size, layout="constrained")
    Canvas(fig)  # Agg: no pyplot, no global backend
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def _colours(angles) -> dict:
    _matplotlib()
    import matplotlib

    angles = list(angles)
    if len(angles) <= 10:
        cmap = matplotlib.colormaps["tab10"]
        return {a: cmap(i) for i, a in enumerate(angles)}
    cmap = matplotlib.colormaps["viridis"]
    return {a: cmap(i / max(len(angles) - 1, 1)) for i, a in enumerate(angles)}


def _save(fig, out_dir: Path, name: str, written: list) -> None:
    path = out_dir / name
    fig.savefig(path, dpi=120)
    written.append(path)


def _line_with_band(ax, x, mean, sd, colour, label, n=None) -> bool:
    """The mean with its band; ``n``, the number of seeds behind each point: where it is fewer
    than the most (some seeds' chutes already empty), the mean is drawn dotted, as its jumps
    there are a change of seeds, not of the flow. Returns whether anything was drawn dotted."""
    mean = np.asarray(mean, dtype=float)
    fewer = np.zeros(mean.shape, bool) if n is None else (np.asarray(n) < np.max(n)) & np.isfinite(mean)
    ax.plot(x, np.where(fewer, np.nan, mean), color=colour, lw=1.6, label=label)
    if fewer.any():  # from the last full point on, so that the two parts join
        ax.plot(x, np.where(fewer | np.r_[fewer[1:], False], mean, np.nan), color=colour, lw=1.2, ls=":")
    if np.any(np.isfinite(sd)):
        ax.fill_between(x, mean - sd, mean + sd, color=colour, alpha=0.25, lw=0)
    return bool(fewer.any())


def _n_finite(a: np.ndarray) -> np.ndarray:
    """How many runs (axis 0) have a value at each point."""
    return np.sum(np.isfinite(a), axis=0)


def _legend_below(fig, handles=None, labels=None, **kw):
    """The figure's legend below its axes, where it covers no data (inside, even loc="best"
    puts it on points and curves where they fill the axes); as many columns as fit."""
    if handles is None:
        handles, labels = [], []
        for ax in fig.axes:  # each label once
            for h, lab in zip(*ax.get_legend_handles_labels()):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
    width = max((len(lab) for lab in labels), default=1) + 6  # characters, with the handle
    fit = int(fig.get_figwidth() * 14 // width)  # about 14 characters of 8 pt text per inch
    ncol = max(1, min(len(labels), fit, kw.pop("ncol", 3)))
    return fig.legend(handles, labels, fontsize=8, loc="outside lower center", ncol=ncol, **kw)


def _angle_label(angle, cs: Sequence[Case], extra: str = "") -> str:
    seeds = [c.seed for c in cs]
    s = f"{_deg(angle)}° ({'seed' if len(seeds) == 1 else f'{len(seeds)} seeds'} {','.join(map(str, seeds))})"
    return s + extra


# ------------------------------------------------------------------------------------------
# The figures.
# ------------------------------------------------------------------------------------------


def _fig_mean_speed(groups, colours, out_dir, written):
    fig, ax = _new_figure()
    ax = ax[0, 0]
    dotted = False
    for a, cs in groups.items():
        grid = _time_grid(cs)
        v = _series_on_grid(cs, "velocity_mean", grid)
        if v is None:
            continue
        speed = np.linalg.norm(v, axis=-1)
        mean, sd = _mean_sd(speed)
        dotted |= _line_with_band(ax, grid, mean, sd, colours[a], _angle_label(a, cs), _n_finite(speed))
    ax.set_xlabel("time t (s)")
    # |<v>|, the magnitude of the mean velocity (the series holds <v>), not the mean speed <|v|>
    ax.set_ylabel("|mean velocity| (m/s)")
    _finish_by_angle(
        fig,
        ax,
        "Magnitude of the mean velocity |<v>| of the particles in the chute",
        groups,
        out_dir,
        "mean_speed.png",
        written,
        dotted,
    )


def _finish_by_angle(fig, ax, title, groups, out_dir, name, written, dotted=False):
    """Title (with the angles, seeds and band shown), grid and angle legend of a one-panel
    figure of series by angle; then save it as `name`."""
    ax.set_title(f"{title}\n{_subtitle(groups, dotted)}", fontsize=10)
    ax.grid(alpha=0.3)
    _legend_below(fig, title="chute angle")
    _save(fig, out_dir, name, written)


def _fig_components(groups, colours, out_dir, written):
    fig, axes = _new_figure(3, 1, size=(7.0, 8.0), sharex=True)
    names = ("vx (cross-stream)", "vy (normal to the floor)", "vz (downstream)")
    dotted = False
    for a, cs in groups.items():
        grid = _time_grid(cs)
        v = _series_on_grid(cs, "velocity_mean", grid)
        if v is None:
            continue
        mean, sd = _mean_sd(v)
        n = _n_finite(v)
        for k in range(3):
            label = _angle_label(a, cs)
            dotted |= _line_with_band(axes[k, 0], grid, mean[:, k], sd[:, k], colours[a], label, n[:, k])
    for k in range(3):
        axes[k, 0].set_ylabel(f"<{names[k].split()[0]}> (m/s)")
        axes[k, 0].set_title(f"mean {names[k]}", fontsize=9)
        axes[k, 0].grid(alpha=0.3)
        axes[k, 0].axhline(0, color="0.5", lw=0.6)
    axes[2, 0].set_xlabel("time t (s)")
    _legend_below(fig, *axes[0, 0].get_legend_handles_labels(), title="chute angle")
    fig.suptitle(
        f"Mean velocity components of the particles in the chute\n{_subtitle(groups, dotted)}",
        fontsize=10,
    )
    _save(fig, out_dir, "velocity_components.png", written)


def _fig_components_by_species(a, cs, out_dir, written):
    grid = _time_grid(cs)
    v = _series_on_grid(cs, "velocity_mean_by_species", grid)
    if v is None or v.ndim != 4:
        return
    fig, axes = _new_figure(3, 1, size=(7.0, 8.0), sharex=True)
    names = ("vx (cross-stream)", "vy (normal to the floor)", "vz (downstream)")
    mean, sd = _mean_sd(v)
    n = _n_finite(v)
    species = cs[0].species_names
    colours = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"]
    dotted = False
    for s in range(v.shape[2]):
        name = species[s] if s < len(species) else f"species {s}"
        label = name + (f" ({cs[0].sizes[s]})" if s < len(cs[0].sizes) else "")
        col = colours[s % len(colours)]
        for k in range(3):
            dotted |= _line_with_band(axes[k, 0], grid, mean[:, s, k], sd[:, s, k], col, label, n[:, s, k])
    for k in range(3):
        axes[k, 0].set_ylabel(f"<{names[k].split()[0]}> (m/s)")
        axes[k, 0].set_title(f"mean {names[k]}", fontsize=9)
        axes[k, 0].grid(alpha=0.3)
        axes[k, 0].axhline(0, color="0.5", lw=0.6)
    axes[2, 0].set_xlabel("time t (s)")
    _legend_below(fig, *axes[0, 0].get_legend_handles_labels(), title="species")
    seeds = ",".join(str(c.seed) for c in cs)
    band = ("mean ± 1 s.d. over seeds" if len(cs) > 1 else "one seed") + ("\n" + _DOTTED if dotted else "")
    fig.suptitle(
        f"Mean velocity per species, chute angle {_deg(a)}°\n{'seed' if len(cs) == 1 else 'seeds'} {seeds}; {band}",
        fontsize=10,
    )
    _save(fig, out_dir, f"velocity_by_species_{angle_tag(a)}.png", written)


def _fig_in_chute(groups, colours, out_dir, written):
    fig, ax = _new_figure()
    ax = ax[0, 0]
    for a, cs in groups.items():
        grid = _time_grid(cs)
        n = _series_on_grid(cs, "n_in_chute", grid, after_end=0.0)
        if n is None:
            continue
        mean, sd = _mean_sd(n)
        lost = np.mean([c.run.n_lost for c in cs])
        _line_with_band(
            ax,
            grid,
            mean,
            sd,
            colours[a],
            _angle_label(a, cs, f", {_num(lost)} lost over the rim" + (" on average" if len(cs) > 1 else "")),
        )
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("particles in the chute")
    ax.set_ylim(bottom=0)
    _finish_by_angle(fig, ax, "Number of particles in the chute", groups, out_dir, "particles_in_chute.png", written)


def _fig_phi(a, cs, out_dir, written):
    from jaxchute.observables import OBSERVABLES

    fig, ax = _new_figure(size=(7.5, 4.8))
    ax = ax[0, 0]
    ax2 = ax.twinx()
    ax.set_zorder(ax2.get_zorder() + 1)
    ax.patch.set_visible(False)
    cmap_seed = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"]
    many = len(cs) > 1
    counts_max = 0
    for i, c in enumerate(cs):
        b = c.run.bins
        edges = np.asarray(b.edges, dtype=float)
        if edges.size < 2:
            continue
        centres = 0.5 * (edges[:-1] + edges[1:])
        phi = np.asarray(b.phi_large, dtype=float)
        colour = cmap_seed[i % len(cmap_seed)]
        ax.plot(
            centres,
            phi,
            "o" if many else "o-",
            ms=4,
            color=colour,
            alpha=0.6 if many else 1.0,
            lw=1.2,
            label=f"seed {c.seed}: "
            + ", ".join(f"{o.symbol} = {_fixed(getattr(c.run, o.name, math.nan))}" for o in OBSERVABLES if o.floor),
        )
        if not many:
            ax2.bar(centres, b.count, width=np.diff(edges) * 0.9, color="0.85", lw=0, label="exits per bin")
            counts_max = max(counts_max, int(np.max(b.count)) if b.count.size else 0)
    with_exits = [c for c in cs if c.run.exit_time.size]
    if many and with_exits and all((c.sizes, c.large_text) == (cs[0].sizes, cs[0].large_text) for c in cs):
        from jaxchute.observables import exit_bins, sphere_volume

        t0 = min(float(c.run.exit_time.min()) for c in with_exits)
        t_end = max(float(c.run.exit_time.max()) for c in with_exits)
        bw = cs[0].bin_width
        n_bins = int(math.floor((t_end - t0) / bw)) + 1
        phis, counts = [], []
        for c in cs:
            b = exit_bins(c.run.exit_time, sphere_volume(c.run.exit_diameter), c.run.exit_is_large, bw, t0=t0)
            phi = np.full(n_bins, np.nan)
            cnt = np.zeros(n_bins)
            m = min(n_bins, b.count.size)
            phi[:m], cnt[:m] = b.phi_large[:m], b.count[:m]
            phis.append(phi)
            counts.append(cnt)
        edges = t0 + bw * np.arange(n_bins + 1)
        centres = 0.5 * (edges[:-1] + edges[1:])
        mean, sd = _mean_sd(np.array(phis))
        ax.errorbar(
            centres,
            mean,
            yerr=np.nan_to_num(sd),
            fmt="s-",
            color="k",
            ms=4,
            lw=1.4,
            capsize=3,
            label=f"mean ± 1 s.d. over {len(cs)} seeds (common bins)",
        )
        cnt = np.mean(counts, axis=0)
        ax2.bar(centres, cnt, width=bw * 0.9, color="0.85", lw=0, label="exits per bin (mean over seeds)")
        counts_max = max(counts_max, float(np.max(cnt)) if cnt.size else 0)
    phi_bar = np.nanmean([c.phi_bar for c in cs]) if any(math.isfinite(c.phi_bar) for c in cs) else math.nan
    if math.isfinite(phi_bar):
        ax.axhline(phi_bar, color="k", ls="--", lw=1.2, label=f"inserted φ̄ = {_fixed(phi_bar)}")
    ax.set_ylim(0, 1.05)
    ax2.set_ylim(0, max(counts_max, 1) * 2.5)  # bars in the lower part, behind the points
    ax.set_xlabel("exit time t (s)")
    ax.set_ylabel("large volume fraction φ_large at the exit (–)")
    ax2.set_ylabel(f"particles exited per {_num(cs[0].bin_width * 1e3)} ms bin", color="0.4")
    ax2.tick_params(axis="y", colors="0.4")
    ax.grid(alpha=0.3)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    # below the axes: phi reaches 1, and inside the legend would cover points there
    _legend_below(fig, h1 + h2, l1 + l2, ncol=2)
    seeds = ",".join(str(c.seed) for c in cs)
    ax.set_title(
        f"Large-particle volume fraction of the exiting particles, chute angle {_deg(a)}°\n"
        f"{'seed' if len(cs) == 1 else 'seeds'} {seeds}; {cs[0].large_text}; exit-time bins of "
        f"{_num(cs[0].bin_width * 1e3)} ms (analysis.bin_width, as for S)",
        fontsize=10,
    )
    _save(fig, out_dir, f"phi_large_exit_{angle_tag(a)}.png", written)


def _fig_segregation(groups, colours, out_dir, written):
    angles = np.array(list(groups))
    n_seeds = [len(cs) for cs in groups.values()]

    def stat(attr):
        vals = [np.array([_float(getattr(c.run, attr, math.nan), math.nan) for c in cs]) for cs in groups.values()]
        mean = np.array([np.nanmean(v) if np.any(np.isfinite(v)) else np.nan for v in vals])
        sd = np.array([np.nanstd(v, ddof=1) if np.sum(np.isfinite(v)) >= 2 else np.nan for v in vals])
        return vals, mean, sd

    fig, axes = _new_figure(1, 2, size=(10.0, 4.5), sharey=True)
    from jaxchute.observables import OBSERVABLES

    # one panel per segregation measure declared with a noise floor (S and S_w)
    panels = [(o.name, o.floor, o.label, o.symbol) for o in OBSERVABLES if o.floor]
    for ax, (key, floor_key, title, sym) in zip(axes[0], panels):
        vals, mean, sd = stat(key)
        for a, v in zip(angles, vals):
            if v.size > 1:
                ax.plot(np.full(v.size, a), v, ".", color="0.6", ms=5, zorder=1)
        ax.errorbar(
            angles,
            mean,
            yerr=None if np.all(np.isnan(sd)) else np.nan_to_num(sd),
            fmt="o-",
            color="tab:blue",
            capsize=4,
            lw=1.5,
            ms=6,
            zorder=3,
            label=sym + (" (mean ± 1 s.d. over seeds; grey: each seed)" if max(n_seeds) > 1 else ""),
        )
        _, fmean, fsd = stat(floor_key)
        if np.any(np.isfinite(fmean)):
            ax.errorbar(
                angles,
                fmean,
                yerr=None if np.all(np.isnan(fsd)) else np.nan_to_num(fsd),
                fmt="s--",
                color="tab:gray",
                capsize=3,
                lw=1.2,
                ms=5,
                zorder=2,
                label=f"noise floor of {sym} (labels shuffled)",
            )
        else:
            ax.plot([], [], " ", label=f"noise floor of {sym}: not in the file")
        ax.set_xlabel("chute angle θ (°)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.set_xticks(angles)
        ax.set_xticklabels([_deg(a) for a in angles])
    axes[0, 0].set_ylabel("segregation intensity (dimensionless)")
    axes[0, 0].set_ylim(bottom=0)
    if max(n_seeds) == 1:
        bars = "one seed per angle: no error bars"
    elif min(n_seeds) == 1:
        bars = "error bars: ±1 s.d. over seeds (none where an angle has one seed)"
    else:
        bars = "error bars: ±1 s.d. over seeds"
    # below the panels: inside, a legend can cover the points of an angle or their error bars
    _legend_below(fig, ncol=2)
    fig.suptitle(_lines(["Segregation intensity vs chute angle", _seeds_text(groups)], 110) + f"\n{bars}", fontsize=10)
    _save(fig, out_dir, "segregation_vs_angle.png", written)


def _fig_exit_hist(a, cs, out_dir, written):
    from jaxchute.observables import exit_bins

    times = [c.run.exit_time for c in cs if c.run.exit_time.size]
    if not times:
        return
    # The bins S is computed on (observables.exit_bins): analysis.bin_width wide, from the first
    # exit; with several seeds one grid of that width from the earliest first exit of any seed.
    bw = cs[0].bin_width
    pooled = np.concatenate(times).astype(float)
    edges = np.asarray(exit_bins(pooled, np.ones(pooled.size), np.zeros(pooled.size, bool), bw).edges)
    fig, ax = _new_figure()
    ax = ax[0, 0]
    names = cs[0].species_names
    colours = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"]
    n_species = max(len(names), max(int(c.run.exit_species.max()) + 1 for c in cs if c.run.exit_species.size))
    many = len(cs) > 1
    centres = 0.5 * (edges[:-1] + edges[1:])
    for s in range(n_species):
        per_seed = np.array([np.histogram(c.run.exit_time[c.run.exit_species == s], edges)[0] for c in cs], dtype=float)
        mean, sd = _mean_sd(per_seed)
        all_t = np.concatenate([c.run.exit_time[c.run.exit_species == s] for c in cs])
        name = names[s] if s < len(names) else f"species {s}"
        med = f", median {np.median(all_t):.3f} s" if all_t.size else ""
        col = colours[s % len(colours)]
        n_exits = _num(all_t.size / len(cs))
        ax.stairs(mean, edges, color=col, lw=1.6, label=f"{name}: {n_exits} exits{' per seed' if many else ''}{med}")
        if np.any(np.isfinite(sd)):  # side by side, so that one species' bars do not hide the other's
            dodge = (s - (n_species - 1) / 2) * 0.12 * bw
            ax.errorbar(centres + dodge, mean, yerr=np.nan_to_num(sd), fmt="none", ecolor=col, alpha=0.6, capsize=2)
    ax.set_xlabel("exit time t (s)")
    ax.set_ylabel(f"particles exited per {_num(bw * 1e3)} ms bin" + (" (mean over seeds)" if many else ""))
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    _legend_below(fig, title="species")
    seeds = ",".join(str(c.seed) for c in cs)
    band = "; error bars ±1 s.d. over seeds" if many else ""
    ax.set_title(
        f"Exit-time distribution per species, chute angle {_deg(a)}°\n{'seed' if len(cs) == 1 else 'seeds'} {seeds}; "
        f"bins of {_num(bw * 1e3)} ms (analysis.bin_width, as for S){band}",
        fontsize=10,
    )
    _save(fig, out_dir, f"exit_time_hist_{angle_tag(a)}.png", written)


# ------------------------------------------------------------------------------------------
# Snapshots (only when the file holds them).
# ------------------------------------------------------------------------------------------

_POSITION_KEYS = ("position", "positions", "x", "pos")
_SPECIES_KEYS = ("species", "type")
_RADIUS_KEYS = ("radius", "radii")


def _first(d: dict, keys):
    for k in keys:
        if k in d:
            return d[k]
    return None


def _snapshot_frames(snap: dict) -> list:
    """[(time, position (M,3), species (M,) or None, radius (M,) or None)] from a snapshots
    tree: either one subgroup per snapshot, or stacked (K, N, 3) arrays (rows of NaN, or
    beyond ``count``/``n_active``, or where ``active``/``mask`` is false, are not particles),
    or one (M, 3) array. Raises ValueError when the layout is not understood."""
    frames = []
    subs = [(k, v) for k, v in sorted(snap.items()) if isinstance(v, dict)]
    subs = [(k, v) for k, v in subs if _first(v, _POSITION_KEYS) is not None]
    if subs:
        for _k, v in subs:
            pos = np.asarray(_first(v, _POSITION_KEYS), dtype=float).reshape(-1, 3)
            t = _float(
                np.asarray(v.get("time", np.nan)).reshape(-1)[0] if np.size(v.get("time", np.nan)) else np.nan, math.nan
            )
            sp = _first(v, _SPECIES_KEYS)
            rad = _first(v, _RADIUS_KEYS)
            frames.append(_clean(t, pos, sp, rad))
        return frames
    pos = _first(snap, _POSITION_KEYS)
    if pos is None:
        raise ValueError("no position data")
    pos = np.asarray(pos, dtype=float)
    if pos.ndim == 2:
        pos = pos[None]
    if pos.ndim != 3 or pos.shape[-1] != 3:
        raise ValueError(f"position has shape {pos.shape}, expected (K, N, 3) or (M, 3)")
    k_frames = pos.shape[0]
    times = np.asarray(snap.get("time", np.full(k_frames, np.nan)), dtype=float).reshape(-1)
    if times.size != k_frames:
        times = np.full(k_frames, np.nan)
    sp, rad = _first(snap, _SPECIES_KEYS), _first(snap, _RADIUS_KEYS)
    mask = _first(snap, ("active", "mask"))
    count = _first(snap, ("count", "n_active"))

    def per_frame(a, i):
        if a is None:
            return None
        a = np.asarray(a)
        return a[i] if a.ndim == 2 and a.shape[0] == k_frames else a

    for i in range(k_frames):
        p = pos[i]
        keep = np.all(np.isfinite(p), axis=1)
        if mask is not None:
            keep &= np.asarray(per_frame(mask, i), dtype=bool).reshape(-1)[: p.shape[0]]
        if count is not None:
            keep &= np.arange(p.shape[0]) < int(np.asarray(count).reshape(-1)[i])
        s_i, r_i = per_frame(sp, i), per_frame(rad, i)
        frames.append(
            _clean(
                times[i],
                p[keep],
                None if s_i is None else np.asarray(s_i).reshape(-1)[keep],
                None if r_i is None else np.asarray(r_i).reshape(-1)[keep],
            )
        )
    return frames


def _clean(t, pos, sp, rad):
    m = pos.shape[0]
    sp = None if sp is None or np.size(sp) != m else np.asarray(sp).reshape(-1).astype(int)
    rad = None if rad is None or np.size(rad) != m else np.asarray(rad, dtype=float).reshape(-1)
    return (float(t), pos, sp, rad)


def _fig_snapshot(c: Case, frames, snapshot_time, out_dir, written):
    times = np.array([f[0] for f in frames])
    if snapshot_time is not None and np.any(np.isfinite(times)):
        i = int(np.nanargmin(np.abs(times - snapshot_time)))
    else:  # the fullest chute
        i = int(np.argmax([f[1].shape[0] for f in frames]))
    t, pos, sp, rad = frames[i]
    fig, axes = _new_figure(2, 1, size=(11.0, 5.0), sharex=True)
    names = c.species_names
    colours = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"]
    groups = [(None, np.ones(pos.shape[0], bool))] if sp is None else [(s, sp == s) for s in np.unique(sp)]
    L, R = c.chute_length, c.chute_radius
    for ax, (k, ylab) in zip(axes[:, 0], ((1, "y, normal to the floor (m)"), (0, "x, cross-stream (m)"))):
        for s, m in groups:
            label = "particles" if s is None else (names[s] if s < len(names) else f"species {s}")
            size = 2.0 if rad is None else (rad[m] / np.nanmax(rad)) ** 2 * 4.0
            ax.scatter(
                pos[m, 2],
                pos[m, k],
                s=size,
                color=colours[(s or 0) % len(colours)],
                lw=0,
                label=f"{label} ({int(m.sum())})",
            )
        if math.isfinite(L) and math.isfinite(R):
            lines = (-R, 0.0) if k == 1 else (-R, R)
            for y in lines:
                ax.plot([0, L], [y, y], color="0.4", lw=0.8, ls="-" if (k == 0 or y < 0) else ":")
            ax.plot([L, L], [lines[0], lines[1]], color="0.4", lw=0.8, ls="--")
        ax.set_ylabel(ylab)
        ax.grid(alpha=0.3)
    axes[0, 0].set_title("side view (floor solid, rim dotted, exit dashed)", fontsize=9)
    axes[1, 0].set_title("top view", fontsize=9)
    axes[1, 0].set_xlabel("z, downstream along the chute (m)")
    # beside the views: particles are inserted high up and can be anywhere along the chute
    fig.legend(
        *axes[0, 0].get_legend_handles_labels(), title="species", fontsize=8, loc="outside right upper", markerscale=3
    )
    when = f"t = {t:.3f} s" if math.isfinite(t) else f"snapshot {i}"
    fig.suptitle(
        f"Particles in the chute at {when}, chute angle {_deg(c.angle)}°, seed {c.seed} (chute frame)", fontsize=10
    )
    _save(fig, out_dir, f"snapshot_{angle_tag(c.angle)}_s{c.seed}.png", written)


# ------------------------------------------------------------------------------------------
# Entry points.
# ------------------------------------------------------------------------------------------


def _stderr_note(msg: str) -> None:
    print(f"jaxchute plot: {msg}", file=sys.stderr)


def plot_runs(
    cases: Sequence[Case], out_dir, *, snapshot_time: float | None = None, note: Callable[[str], None] = _stderr_note
) -> list[Path]:
    """Draw every figure for ``cases`` (see the module docstring) into ``out_dir`` (created);
    returns the written PNG paths. ``note`` receives one line per figure skipped."""
    if not cases:
        raise PlotInputError("no runs to plot")
    _matplotlib()
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise PlotInputError(f"--out {out_dir}: is a file; allowed: a directory (created if missing)")
    out_dir.mkdir(parents=True, exist_ok=True)
    groups = group_by_angle(cases)
    for a, cs in groups.items():
        seeds = [c.seed for c in cs]
        dup = sorted({s for s in seeds if seeds.count(s) > 1})
        if dup:
            note(
                f"angle {_deg(a)}°: seed(s) {','.join(map(str, dup))} appear more than once; each copy counts as a seed"
            )
    colours = _colours(groups)
    written: list[Path] = []
    _fig_mean_speed(groups, colours, out_dir, written)
    _fig_components(groups, colours, out_dir, written)
    for a, cs in groups.items():
        _fig_components_by_species(a, cs, out_dir, written)
    _fig_in_chute(groups, colours, out_dir, written)
    exited = {a: cs for a, cs in groups.items() if any(c.run.exit_time.size for c in cs)}
    for a in groups:
        if a not in exited:
            note(f"angle {_deg(a)}°: no particle left the chute (run.t_end too short?); skipped its exit figures")
    for a, cs in exited.items():
        _fig_phi(a, cs, out_dir, written)
    _fig_segregation(groups, colours, out_dir, written)
    for a, cs in exited.items():
        _fig_exit_hist(a, cs, out_dir, written)

    with_snaps = 0
    for a, cs in groups.items():
        c = next((c for c in cs if c.run.snapshots), None)
        if c is None:
            continue
        with_snaps += 1
        try:
            frames = [f for f in _snapshot_frames(c.run.snapshots) if f[1].shape[0]]
        except ValueError as e:
            note(
                f"{c.source} run {getattr(c.run, 'name', '')}: snapshots not understood ({e}); "
                "skipped the picture of the chute"
            )
            continue
        if not frames:
            note(f"{c.source}: the snapshots of angle {_deg(a)}° hold no particles; skipped")
            continue
        _fig_snapshot(c, frames, snapshot_time, out_dir, written)
    if with_snaps == 0:
        note(
            "no particle snapshots in the file(s) (run.snapshot_every = 0): "
            "skipped the picture of the particles in the chute"
        )
    return written


def _fig_optimisation(path: Path, group: dict, out_dir: Path, written: list) -> None:
    """`jaxchute optimise`'s path: the evaluated angle per iteration, and J against the angle
    with an arrow downhill (the estimated derivative's sign) at each evaluation."""
    fig, axes = _new_figure(1, 2, size=(11.0, 4.2))
    angle, J = np.asarray(group["angle_deg"]), np.asarray(group["objective"])
    k = np.arange(1, len(angle) + 1)
    ax = axes[0, 0]
    ax.plot(k, angle, "o-")
    ax.axhline(
        float(group["final_angle_deg"]),
        ls="--",
        lw=1,
        color="k",
        label=f"final iterate {float(group['final_angle_deg']):.2f}°",
    )
    ax.set(xlabel="iteration", ylabel="chute angle (°)", title="optimiser path")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # iterations are whole numbers
    ax = axes[0, 1]
    ax.plot(angle, J, "o-", label="J (objective + cap penalty), arrows: downhill")
    if "value_objective" in group:
        ax.plot(angle, np.asarray(group["value_objective"]), ".", label="objective alone")
    for a, j, g in zip(angle, J, np.asarray(group["gradient"])):
        ax.annotate("", xy=(a - np.sign(g) * 1.0, j), xytext=(a, j), arrowprops={"arrowstyle": "->", "lw": 0.8})
    ax.set(
        xlabel="chute angle (°)",
        ylabel="J",
        title=f"{path.name}: best {float(group['best_angle_deg']):.2f}°, {int(group['n_simulations'])} simulations",
    )
    # below the panels: inside, a legend can cover the evaluated points
    _legend_below(fig)
    _save(fig, out_dir, f"optimisation_{path.stem}.png", written)


def _fig_design(path: Path, group: dict, out_dir: Path, written: list) -> None:
    """`jaxchute optimise --params`'s path: each key per iteration (its bounds dashed), and J."""
    keys = str(group["keys"]).split(",")
    fig, axes = _new_figure(1, len(keys) + 1, size=(4.2 * (len(keys) + 1), 3.8))
    from matplotlib.ticker import MaxNLocator

    J = np.asarray(group["objective"])
    k = np.arange(1, len(J) + 1)
    for i, key in enumerate(keys):
        ax = axes[0, i]
        ax.plot(k, np.asarray(group[key]), "o-")
        for edge in ("lower", "upper"):
            ax.axhline(float(group[f"{key}.{edge}"]), ls="--", lw=1, color="0.5")
        ax.set(xlabel="iteration", ylabel=key, title=f"{key}: final {float(group[f'{key}.final']):.4g}")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax = axes[0, len(keys)]
    ax.plot(k, J, "o-", label="J (objective + penalties)")
    ax.plot(k, np.asarray(group["value_objective"]), ".", label="objective alone")
    ax.set(xlabel="iteration", ylabel="J", title=f"{path.name}: {int(group['n_simulations'])} simulations")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(fontsize=8)
    _save(fig, out_dir, f"optimisation_{path.stem}.png", written)


def _fig_calibration(path: Path, group: dict, out_dir: Path, written: list) -> None:
    """`jaxchute calibrate`'s path: each fitted parameter against the simulations used (its
    fitted value and +-1 SE as a band), and the objective."""
    keys = str(group["keys"]).split(",")
    path_values, sims = np.atleast_2d(np.asarray(group["path"])), np.asarray(group["n_simulations_after"])
    fig, axes = _new_figure(1, len(keys) + 1, size=(4.2 * (len(keys) + 1), 3.8))
    for i, key in enumerate(keys):
        ax = axes[0, i]
        fitted, se = float(group[key]), float(group[f"{key}.se"])
        ax.plot(sims, path_values[:, i], "o-", label="iterate")
        if math.isfinite(se):
            ax.axhspan(fitted - se, fitted + se, color="0.85", label=f"fitted {fitted:.4g} +- {se:.2g} (SE)")
        ax.axhline(fitted, ls="--", lw=1, color="k")
        ax.set(xlabel="simulations", ylabel=key, title=key)
        ax.legend(fontsize=8)
    ax = axes[0, len(keys)]
    ax.plot(sims, np.asarray(group["objective"]), "o-")
    ax.set(xlabel="simulations", ylabel="objective (energy distance)", yscale="log", title=path.name)
    _save(fig, out_dir, f"calibration_{path.stem}.png", written)


def _fig_over(key: str, cases: Sequence[Case], out_dir: Path, written: list) -> None:
    """`sweep --over KEY`'s cases: each scalar against the key's value, a point per case and
    the mean over seeds with its standard error; a drum's bed (radial segregation, repose
    angle) where the runs have one, else S_w and S."""

    def scalar(c, name):
        return _float({**c.run.extra_attrs, **c.run.attrs}.get(name, getattr(c.run, name, math.nan)), math.nan)

    bed = any("radial_segregation" in c.run.attrs for c in cases)
    shown = (
        [("radial_segregation", "radial segregation index"), ("repose_angle_deg", "repose angle (°)")]
        if bed
        else [("segregation_intensity_weighted", "S_w"), ("segregation_intensity", "S (Eq. 5)")]
    )
    x = np.array([scalar(c, "sweep_value") for c in cases])
    values = sorted(set(x[np.isfinite(x)]))
    fig, axes = _new_figure(1, len(shown), size=(4.6 * len(shown), 3.8))
    for i, (name, label) in enumerate(shown):
        ax = axes[0, i]
        y = np.array([scalar(c, name) for c in cases])
        ax.plot(x, y, ".", color="0.6", label="a case (seed)")
        groups = [y[(x == v) & np.isfinite(y)] for v in values]
        mean = [g.mean() if g.size else math.nan for g in groups]
        se = [g.std(ddof=1) / math.sqrt(g.size) if g.size > 1 else 0.0 for g in groups]
        ax.errorbar(values, mean, yerr=se, fmt="o-", capsize=3, label="mean +- SE over seeds")
        ax.set(xlabel=key, ylabel=label, title=label)
        ax.legend(fontsize=8)
    _save(fig, out_dir, f"sweep_over_{key.replace('.', '_')}.png", written)


def plot_files(
    paths, out_dir, *, snapshot_time: float | None = None, note: Callable[[str], None] = _stderr_note
) -> list[Path]:
    """Load every run of the results files ``paths`` (one path or a list) and draw the figures
    into ``out_dir``; returns the written PNG paths. Raises :class:`PlotInputError` for a
    missing or unreadable file. A file of `jaxchute optimise` gives the optimiser's path
    (`optimisation_FILE.png`) instead: its runs are at perturbed angles, one per angle; a file of
    `jaxchute calibrate` the calibration's path (`calibration_FILE.png`) instead."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    cases = load_cases(paths)
    optimised = {p: g for p in paths if (g := _optimisation_group(p)) is not None}
    calibrated = {p: g for p in paths if (g := _optimisation_group(p, "calibration")) is not None}
    written: list[Path] = []
    if optimised or calibrated:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for p, group in optimised.items():
            (_fig_design if "keys" in group else _fig_optimisation)(p, group, out, written)
        for p, group in calibrated.items():
            _fig_calibration(p, group, out, written)
    rest = [c for c in cases if Path(c.source) not in optimised and Path(c.source) not in calibrated]
    over = {}  # sweep --over's cases, by key: their own figure, not the angles'
    for c in rest:
        key = c.run.attrs.get("sweep_key")
        if key:
            over.setdefault(str(key), []).append(c)
    for key, cs in over.items():
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        _fig_over(key, cs, Path(out_dir), written)
    rest = [c for c in rest if not c.run.attrs.get("sweep_key")]
    if rest or not (optimised or calibrated or over):
        written += plot_runs(rest, out_dir, snapshot_time=snapshot_time, note=note)
    return written


def _optimisation_group(path: Path, name: str = "optimisation"):
    """The file's /optimisation (or other `name`) group as a dict, or None."""
    from jaxchute.results import load_group

    try:
        return load_group(path, name)
    except KeyError:
        return None
