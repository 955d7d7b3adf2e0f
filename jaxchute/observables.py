"""Exit-time observables: binning, segregation intensity (paper Eq. 5), its volume-weighted
variant and the permutation noise floor.

Host-side numpy only (no jax); every function is pure. Times are in s, volumes in m^3 (any
consistent unit works: only ratios of volumes enter), diameters in m.

Bin convention (the one that reproduces ../reference/README.md's S and S_w for LIGGGHTS):
bins are half-open ``[edges[i], edges[i+1])`` of width ``bin_width``, starting at ``t0``
(default: the first exit); ``B = floor((t_last - t0) / bin_width) + 1``, so the last exit lies
inside the last bin, never on its open upper edge. An exit exactly on an inner edge belongs to
the bin above it. phi_bar is the inserted large fraction of the config (0.7 for the seed study),
not the fraction among the exits.

The observables themselves are declared once, in :data:`OBSERVABLES` (name, symbol, unit,
label, hard value, smooth twin, where it is shown). The results file, the CLI tables, the
per-angle table, the figures' labels and config's OBJECTIVES iterate over it: a new observable
is one :class:`Observable` here (and, if it is to be optimised, its smooth function in
objective.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = [
    "Observable",
    "OBSERVABLES",
    "OBJECTIVES",
    "BY_ANGLE",
    "HostExits",
    "stored",
    "declared",
    "ExitBins",
    "exit_bins",
    "segregation_intensity",
    "segregation_intensity_weighted",
    "noise_floor",
    "summarize_exits",
    "by_angle",
    "sphere_volume",
]


@dataclass(frozen=True, eq=False)
class ExitBins:
    """Exits sorted into time bins (arrays are read-only).

    edges:     (B+1,) float64, s; bin i is [edges[i], edges[i+1]).
    count:     (B,) int64, exits per bin.
    volume:    (B,) float64, exited volume per bin (units of the input volumes).
    phi_large: (B,) float64, volume fraction of large particles per bin; NaN where empty.

    With no exits B = 0: ``edges`` has length 1 (``[t0]``) when t0 was given, else length 0.
    """

    edges: np.ndarray
    count: np.ndarray
    volume: np.ndarray
    phi_large: np.ndarray

    @property
    def n_bins(self) -> int:
        """Number of bins B."""
        return int(self.count.shape[0])

    @property
    def centers(self) -> np.ndarray:
        """(B,) bin mid-times, s."""
        return 0.5 * (self.edges[:-1] + self.edges[1:])

    @property
    def nonempty(self) -> np.ndarray:
        """(B,) bool, True where a bin holds at least one exit."""
        return self.count > 0


def sphere_volume(diameter) -> np.ndarray:
    """Volume pi/6 d^3 (m^3) of spheres of diameter d (m)."""
    d = np.asarray(diameter, dtype=np.float64)
    return (np.pi / 6.0) * d**3


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _check_inputs(exit_time, volume, is_large, bin_width):
    t = np.asarray(exit_time, dtype=np.float64).reshape(-1)
    v = np.asarray(volume, dtype=np.float64).reshape(-1)
    lg = np.asarray(is_large).reshape(-1).astype(bool)
    if not (t.shape == v.shape == lg.shape):
        raise ValueError(
            f"exit_time, volume and is_large must have the same length, got {t.shape[0]}, {v.shape[0]}, {lg.shape[0]}"
        )
    if not np.all(np.isfinite(t)):
        raise ValueError("exit_time must be finite (pass only the particles that exited)")
    if np.any(~np.isfinite(v)) or np.any(v < 0):
        raise ValueError("volume must be finite and non-negative")
    bw = float(bin_width)
    if not (bw > 0 and math.isfinite(bw)):
        raise ValueError(f"bin_width must be a positive finite time in s, got {bin_width!r}")
    return t, v, lg, bw


def _edges(t: np.ndarray, bin_width: float, t0: float | None) -> np.ndarray:
    """Bin edges from t0 covering max(t) strictly inside the last bin."""
    if t.size == 0:
        return np.empty(0) if t0 is None else np.array([float(t0)])
    start = float(np.min(t)) if t0 is None else float(t0)
    t_last = float(np.max(t))
    if t_last < start:  # every exit before t0: no bins
        return np.array([start])
    n = int(math.floor((t_last - start) / bin_width)) + 1
    edges = start + bin_width * np.arange(n + 1, dtype=np.float64)
    # guard against rounding in the floor: last exit must satisfy edges[-2] <= t_last < edges[-1]
    while edges[-1] <= t_last:
        n += 1
        edges = start + bin_width * np.arange(n + 1, dtype=np.float64)
    while n > 1 and edges[-2] > t_last:
        n -= 1
        edges = edges[:-1]
    return edges


def _bin_index(t: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin of each exit, -1 for exits outside [edges[0], edges[-1])."""
    if edges.size < 2:
        return np.full(t.shape, -1, dtype=np.int64)
    idx = np.searchsorted(edges, t, side="right") - 1
    nb = edges.size - 1
    idx[(idx < 0) | (idx >= nb)] = -1
    return idx.astype(np.int64)


def _fill(idx, v, lg, nb):
    keep = idx >= 0
    i = idx[keep]
    count = np.bincount(i, minlength=nb).astype(np.int64)
    vol = np.bincount(i, weights=v[keep], minlength=nb).astype(np.float64)
    vol_large = np.bincount(i, weights=v[keep] * lg[keep], minlength=nb).astype(np.float64)
    return count, vol, vol_large


def _phi(count, vol, vol_large):
    phi = np.full(count.shape, np.nan)
    ok = count > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        phi[ok] = vol_large[ok] / vol[ok]
    return phi


def exit_bins(exit_time, volume, is_large, bin_width: float, t0: float | None = None) -> ExitBins:
    """Sort exits into time bins of ``bin_width`` s starting at ``t0`` s (default: first exit).

    exit_time (n,) s; volume (n,) particle volumes; is_large (n,) bool. Exits before ``t0``
    are left out of every bin. Returns :class:`ExitBins`; empty input gives B = 0.
    """
    t, v, lg, bw = _check_inputs(exit_time, volume, is_large, bin_width)
    edges = _edges(t, bw, t0)
    nb = max(edges.size - 1, 0)
    idx = _bin_index(t, edges)
    count, vol, vol_large = _fill(idx, v, lg, nb)
    return ExitBins(
        edges=_readonly(edges.astype(np.float64)),
        count=_readonly(count),
        volume=_readonly(vol),
        phi_large=_readonly(_phi(count, vol, vol_large)),
    )


def _s(phi: np.ndarray, count: np.ndarray, phi_bar: float) -> float:
    ok = count > 0
    if not np.any(ok):
        return math.nan
    return float(np.sqrt(np.mean((phi[ok] - phi_bar) ** 2)))


def _sw(phi: np.ndarray, count: np.ndarray, vol: np.ndarray, phi_bar: float) -> float:
    ok = count > 0
    w = vol[ok]
    if not np.any(ok) or not np.sum(w) > 0:
        return math.nan
    return float(np.sqrt(np.sum(w * (phi[ok] - phi_bar) ** 2) / np.sum(w)))


def segregation_intensity(bins: ExitBins, phi_bar: float) -> float:
    """Eq. 5: S = sqrt(mean over non-empty bins of (phi_i - phi_bar)^2), dimensionless.

    phi_bar is the inserted large volume fraction. NaN when no particle exited.
    """
    return _s(np.asarray(bins.phi_large), np.asarray(bins.count), float(phi_bar))


def segregation_intensity_weighted(bins: ExitBins, phi_bar: float) -> float:
    """S_w = sqrt(sum_i V_i (phi_i - phi_bar)^2 / sum_i V_i), V_i the volume exited in bin i.

    Empty bins carry no weight. NaN when no particle exited.
    """
    return _sw(np.asarray(bins.phi_large), np.asarray(bins.count), np.asarray(bins.volume), float(phi_bar))


def noise_floor(
    exit_time,
    volume,
    is_large,
    bin_width: float,
    phi_bar: float,
    n_permutations: int = 200,
    seed: int = 0,
    t0: float | None = None,
) -> tuple[float, float]:
    """(mean S, mean S_w) with the species labels shuffled among the same exit times.

    Each permutation reassigns the (volume, is_large) pairs at random to the exit times and
    recomputes S and S_w with the same bins. Deterministic for a given ``seed``. NaN, NaN when
    nothing exited or ``n_permutations`` is 0.
    """
    t, v, lg, bw = _check_inputs(exit_time, volume, is_large, bin_width)
    n_perm = int(n_permutations)
    if n_perm < 0:
        raise ValueError(f"n_permutations must be >= 0, got {n_permutations!r}")
    edges = _edges(t, bw, t0)
    nb = max(edges.size - 1, 0)
    if t.size == 0 or nb == 0 or n_perm == 0:
        return math.nan, math.nan
    idx = _bin_index(t, edges)
    rng = np.random.default_rng(seed)
    s = np.empty(n_perm)
    sw = np.empty(n_perm)
    for k in range(n_perm):
        p = rng.permutation(t.size)
        count, vol, vol_large = _fill(idx, v[p], lg[p], nb)
        phi = _phi(count, vol, vol_large)
        s[k] = _s(phi, count, phi_bar)
        sw[k] = _sw(phi, count, vol, phi_bar)
    return float(np.mean(s)), float(np.mean(sw))


@dataclass(frozen=True, eq=False)
class HostExits:
    """One run's exits on the host, what the hard values of :data:`OBSERVABLES` read.

    time (n,) s, diameter (n,) m, is_large (n,) bool, velocity (n, 3) m/s or None (unknown),
    phi_bar the inserted large volume fraction, bin_width s; the noise floor uses
    ``n_permutations`` label shuffles of ``seed``; bins start at ``t0`` (default: first exit).
    """

    time: np.ndarray
    diameter: np.ndarray
    is_large: np.ndarray
    phi_bar: float
    bin_width: float
    velocity: np.ndarray | None = None
    n_permutations: int = 200
    seed: int = 0
    t0: float | None = None

    @cached_property
    def volume(self) -> np.ndarray:
        """(n,) m^3."""
        return sphere_volume(self.diameter)

    @cached_property
    def bins(self) -> ExitBins:
        return exit_bins(self.time, self.volume, self.is_large, self.bin_width, t0=self.t0)

    @cached_property
    def noise_floors(self) -> tuple[float, float]:
        """(mean S, mean S_w) over label permutations (computed once for both)."""
        return noise_floor(
            self.time,
            self.volume,
            self.is_large,
            self.bin_width,
            self.phi_bar,
            n_permutations=self.n_permutations,
            seed=self.seed,
            t0=self.t0,
        )


def _mean_speed(ex: HostExits) -> float:
    if ex.velocity is None or len(ex.time) == 0:
        return math.nan
    return float(np.mean(np.linalg.norm(np.asarray(ex.velocity, np.float64).reshape(-1, 3), axis=1)))


def _last_exit(ex: HostExits) -> float:
    return float(np.max(ex.time)) if len(ex.time) else math.nan


@dataclass(frozen=True)
class Observable:
    """The one declaration of a scalar of a run.

    name:      the attribute of Results and of a run group in the results file (and the
               objective's name in [optimise] objective).
    symbol:    its short name: the CLI's column and the per-angle table's key.
    unit:      its unit ("" for dimensionless).
    label:     how a figure or a sentence names it.
    hard:      its value (float, NaN where undefined) from a run's :class:`HostExits`.
    stored:    kept in Results and in the results file (computed once, at the end of a run).
    required:  a reader refuses a run group without it (False: older files may lack it: NaN).
    smooth:    the name of its differentiable twin in jaxchute.objective (None: none), which
               takes (exits, *smooth_args) with smooth_args among bin_width, smoothing,
               n_bins, t0; an observable with a twin can be [optimise] objective.
    in_table:  a column of the per-case table (`sweep`) and of `run`'s summary line.
    per_angle: a column of the per-angle table (mean and spread over seeds).
    floor:     for a segregation measure, the name of its noise floor (figures pair them).
    """

    name: str
    symbol: str
    unit: str
    label: str
    hard: Callable[[HostExits], float]
    stored: bool = False
    required: bool = False
    smooth: str | None = None
    smooth_args: tuple[str, ...] = ()
    in_table: bool = False
    per_angle: bool = False
    floor: str | None = None


_BINNED = ("bin_width", "smoothing", "n_bins", "t0")

OBSERVABLES: tuple[Observable, ...] = (
    Observable(
        "segregation_intensity",
        "S",
        "",
        "S (Eq. 5)",
        lambda ex: segregation_intensity(ex.bins, ex.phi_bar),
        stored=True,
        required=True,
        smooth="segregation_intensity",
        smooth_args=_BINNED,
        in_table=True,
        per_angle=True,
        floor="segregation_noise_floor",
    ),
    Observable(
        "segregation_intensity_weighted",
        "S_w",
        "",
        "volume-weighted S_w",
        lambda ex: segregation_intensity_weighted(ex.bins, ex.phi_bar),
        stored=True,
        required=True,
        smooth="segregation_intensity_weighted",
        smooth_args=_BINNED,
        in_table=True,
        per_angle=True,
        floor="segregation_noise_floor_weighted",
    ),
    Observable(
        "segregation_noise_floor",
        "noise_floor",
        "",
        "noise floor of S (labels shuffled)",
        lambda ex: ex.noise_floors[0],
        stored=True,
        required=True,
        in_table=True,
        per_angle=True,
    ),
    Observable(
        "segregation_noise_floor_weighted",
        "noise_floor_w",
        "",
        "noise floor of S_w (labels shuffled)",
        lambda ex: ex.noise_floors[1],
        stored=True,
        per_angle=True,
    ),
    Observable("mean_exit_speed", "v_exit", "m/s", "mean exit speed |v|", _mean_speed, smooth="mean_exit_speed"),
    Observable(
        "time_to_empty",
        "t_empty",
        "s",
        "time to empty the chute (last exit)",
        _last_exit,
        smooth="time_to_empty",
        smooth_args=("smoothing",),
    ),
)

_BY_NAME = {o.name: o for o in OBSERVABLES}

OBJECTIVES: tuple[str, ...] = tuple(o.name for o in OBSERVABLES if o.smooth)
"""The scalars `jaxchute optimise` can minimise: the observables with a smooth twin."""

BY_ANGLE: dict[str, str] = {o.symbol: o.name for o in OBSERVABLES if o.per_angle}
"""The per-angle table's keys (symbols) and the Results attribute each averages."""


def declared(name: str) -> Observable:
    """The declaration of the observable `name` (KeyError naming the declared ones)."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"no observable {name!r}; declared: {', '.join(_BY_NAME)}") from None


def stored() -> tuple[Observable, ...]:
    """The observables kept in Results and in the results file, in declaration order."""
    return tuple(o for o in OBSERVABLES if o.stored)


def summarize_exits(
    exit_time,
    exit_diameter,
    exit_is_large,
    phi_bar: float,
    bin_width: float,
    n_permutations: int = 200,
    seed: int = 0,
    t0: float | None = None,
    exit_velocity=None,
) -> dict:
    """The stored observables of one run's exits, by name, and ``bins`` (:class:`ExitBins`).

    exit_time (n,) s, exit_diameter (n,) m (volume = pi/6 d^3), exit_is_large (n,) bool,
    phi_bar the inserted large volume fraction, bin_width s, exit_velocity (n, 3) m/s or None.
    The keys are the names of :func:`stored` (segregation_intensity, ..._weighted,
    segregation_noise_floor (mean S over label permutations), ..._weighted) plus ``bins``.
    """
    ex = HostExits(
        np.asarray(exit_time, np.float64).reshape(-1),
        np.asarray(exit_diameter, np.float64).reshape(-1),
        np.asarray(exit_is_large).reshape(-1).astype(bool),
        float(phi_bar),
        bin_width,
        exit_velocity,
        n_permutations,
        seed,
        t0,
    )
    out = {o.name: o.hard(ex) for o in stored()}
    out["bins"] = ex.bins
    return out


def by_angle(results) -> list[dict]:
    """The seed study's table: per angle (ascending), the number of seeds and, for every
    per-angle observable (:data:`BY_ANGLE`: S, S_w and their noise floors), the mean over seeds
    and the spread (sample standard deviation over seeds; NaN with one seed). `results`:
    objects with `angle_deg` and those attributes (jaxchute Results)."""
    rows = []
    for angle in sorted({float(r.angle_deg) for r in results}):
        runs = [r for r in results if float(r.angle_deg) == angle]
        row = {"angle_deg": angle, "n_seeds": len(runs)}
        for name, attr in BY_ANGLE.items():
            values = np.array([float(getattr(r, attr, math.nan)) for r in runs])
            row[name] = float(np.mean(values))
            row[name + "_spread"] = float(np.std(values, ddof=1)) if len(values) > 1 else math.nan
        rows.append(row)
    return rows
