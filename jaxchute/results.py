"""The results file (HDF5) of docs/interface.md: write and read it back.

Layout: root attrs ``command``, ``jaxchute_version``, ``created`` (ISO time); one group
``/runs/NNNN`` per case with the attrs, datasets, ``series/<key>`` and ``segregation/...`` of
the interface table (plus ``segregation/volume``, the exited volume per bin, m^3, and
``exit_diameter``, m, per exit; a file without it reads it from the config's species). Floating
data is stored as float64, species as int32, counts as int64.

Host-side (h5py + numpy, no jax). Writes are atomic: the file is built under a temporary name
in the target directory, fsync-ed and moved onto the final name only once complete, so an
interrupted write never leaves a truncated file there and never destroys an older file of that
name. A Ctrl-C or SIGTERM during the write is held until the file is in place (interrupts.py).
With `output` (outputs.Output, claimed at the start of a command) the move happens only onto
what was at the path when the command started; else the results are kept beside it.
"""

from __future__ import annotations

import contextlib
import glob
import math
import os
import sys
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field, make_dataclass
from datetime import datetime
from pathlib import Path

import h5py
import numpy as np

from .interrupts import deferred
from .observables import ExitBins, stored
from .xdmf import write_xdmf

__all__ = ["Results", "LoadedResults", "write_results", "load_results", "load_group", "jaxchute_version", "CORE_ATTRS"]

#: run-group attributes taken from the Results object (name -> python type): the case, the
#: counts and the required observables of jaxchute.observables.OBSERVABLES
CORE_ATTRS = {
    "angle_deg": float,
    "seed": int,
    "config_toml": str,
    "n_inserted": int,
    "n_exited": int,
    "n_lost": int,
    **{o.name: float for o in stored() if o.required},
}
#: the stored observables a file may lack (older files): written when the Results object has
#: them, read back as NaN when absent
OPTIONAL_ATTRS = {o.name: float for o in stored() if not o.required}

EXIT_DATASETS = ("exit_time", "exit_species", "exit_diameter", "exit_velocity", "exit_release_time")


def case_species(config_toml: str) -> tuple[np.ndarray, int]:
    """(diameter (S,) m per species, index of the "large" species) of a run's config text: its
    [[species]] (default: the paper case's) and analysis.large_species ("" or absent: the last).
    Reads older files too (it needs only these two keys)."""
    from .config import DEFAULT_SPECIES, ConfigError, tomllib

    try:
        d = tomllib.loads(config_toml or "")
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"the run's config_toml is not valid TOML: {e}") from None
    species = d.get("species") or [{"name": s.name, "diameter": s.diameter} for s in DEFAULT_SPECIES]
    names = [str(s.get("name", "")) for s in species]
    large = str(d.get("analysis", {}).get("large_species", "") or "")
    if large and large not in names:
        raise ConfigError(f"analysis.large_species = {large!r} is not one of the run's species {names}")
    return (
        np.array([float(s["diameter"]) for s in species], np.float64),
        names.index(large) if large else len(names) - 1,
    )


def run_config(config_toml: str):
    """The :class:`jaxchute.config.Config` of a run's stored config text, read as a config file
    is (files it names are not looked for: a replay or mesh may have moved since). Raises
    ValueError (ConfigError) where the text is not a config of this version."""
    from .config import config_from_dict, tomllib

    try:
        d = tomllib.loads(config_toml or "")
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"the run's config_toml is not valid TOML: {e}") from None
    return config_from_dict(d, check_files=False)


def large_diameter_of(config_toml: str) -> float:
    """analysis.large_diameter (m) of a run's config text (0: unset, "large" is a species)."""
    from .config import tomllib

    try:
        d = tomllib.loads(config_toml or "")
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"the run's config_toml is not valid TOML: {e}") from None
    return float(d.get("analysis", {}).get("large_diameter", 0.0) or 0.0)


def _diameters_of(config_toml: str, exit_species: np.ndarray, where: str) -> np.ndarray:
    """exit_diameter (m) from the species of the run's config (for results without it)."""
    diameters, _ = case_species(config_toml)
    if exit_species.size and not (exit_species.min() >= 0 and exit_species.max() < diameters.size):
        raise ValueError(
            f"{where}: exit_species reaches species {int(exit_species.max())}, the config has {diameters.size}"
        )
    return diameters[exit_species.astype(np.int64)]


@dataclass
class _Case:
    """One simulated case: what `jaxchute.simulate` returns and `load_results` reads back.

    Times in s, velocities in m/s. Every stored observable of jaxchute.observables.OBSERVABLES
    is an attribute too (a float, NaN where unknown), e.g. ``segregation_intensity``.
    ``extra_attrs`` holds the run's attributes beyond the interface's (message, completed,
    n_steps, wall_time_s, n_rebuilds, ...); ``attrs`` (read back only) every attribute of the
    run group; ``snapshots`` the ``snapshots/`` group as nested dicts ({} when absent).
    """

    angle_deg: float
    seed: int
    config_toml: str
    n_inserted: int
    n_exited: int
    n_lost: int
    exit_time: np.ndarray
    exit_species: np.ndarray
    exit_velocity: np.ndarray
    exit_release_time: np.ndarray
    series: dict
    bins: ExitBins
    extra_attrs: dict = field(default_factory=dict)
    attrs: dict = field(default_factory=dict)
    snapshots: dict = field(default_factory=dict)
    name: str = ""
    exit_diameter: np.ndarray | None = None  # (n,) m; None: taken from the config's species
    exit_position: np.ndarray | None = None  # (n, 3) m where each crossed the exit plane; None: not recorded
    collection: dict = field(default_factory=dict)  # the experiment's box (collection.summary); {} without

    def __post_init__(self):
        if self.exit_diameter is None:
            self.exit_diameter = _diameters_of(
                self.config_toml, np.asarray(self.exit_species), f"run {self.name or self.seed}"
            )

    @property
    def exit_is_large(self) -> np.ndarray:
        """(n,) bool: the exit is at least analysis.large_diameter big where that is set, else of
        the species analysis.large_species (default the last)."""
        threshold = large_diameter_of(self.config_toml)
        if threshold > 0:
            return np.asarray(self.exit_diameter) >= threshold
        return np.asarray(self.exit_species) == case_species(self.config_toml)[1]

    @property
    def message(self) -> str:
        """How the run ended (completed, stopped at t_end, or the fault)."""
        return str(self.extra_attrs.get("message", ""))

    @property
    def completed(self) -> bool:
        """True if every particle left the chute before t_end and without a fault."""
        return bool(self.extra_attrs.get("completed", False))


# the stored observables are fields (keyword arguments, NaN by default) taken from their
# declarations, so that a new observable needs no edit here
Results = make_dataclass("Results", [(o.name, float, field(default=math.nan)) for o in stored()], bases=(_Case,))
Results.__doc__ = _Case.__doc__
Results.__module__ = __name__


@dataclass
class LoadedResults:
    """What :func:`load_results` returns; unpacks as ``runs, attrs = load_results(path)``."""

    runs: list
    attrs: dict

    def __iter__(self):
        return iter((self.runs, self.attrs))

    def __len__(self):
        return 2

    def __getitem__(self, i):
        return (self.runs, self.attrs)[i]


def jaxchute_version() -> str:
    """Installed jaxchute version; else ``jaxchute.__version__``; else ``"0+unknown"``."""
    try:
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("jaxchute")
        except PackageNotFoundError:
            pass
    except Exception:  # pragma: no cover
        pass
    pkg = sys.modules.get("jaxchute")  # already imported (we are inside it); never import jax here
    v = getattr(pkg, "__version__", None)
    return str(v) if v else "0+unknown"


# ------------------------------------------------------------------ helpers
def _get(obj, name, default=...):
    if isinstance(obj, Mapping):
        if name in obj:
            return obj[name]
    elif hasattr(obj, name):
        return getattr(obj, name)
    if default is ...:
        raise AttributeError(f"results object {type(obj).__name__} has no {name!r}")
    return default


def _as_array(x, name: str) -> np.ndarray:
    """float -> float64, int -> int64, bool kept; anything else rejected."""
    a = np.asarray(x)
    if a.dtype.kind == "f":
        return a.astype(np.float64)
    if a.dtype.kind in "iu":
        return a.astype(np.int64)
    if a.dtype.kind == "b":
        return a
    if a.dtype.kind in "US":
        return a.astype(object).astype(h5py.string_dtype())
    raise TypeError(f"{name}: cannot store an array of dtype {a.dtype}")


def _attr_value(v, name: str):
    """Scalar attribute value for h5py (None is not stored)."""
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return np.int64(v)
    if isinstance(v, (float, np.floating)):
        return np.float64(v)
    if isinstance(v, str):
        return v
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, (np.ndarray, list, tuple)):
        return _as_array(v, name)
    a = np.asarray(v)  # e.g. a 0-d jax array
    if a.ndim == 0 and a.dtype.kind in "biuf":
        return _attr_value(a.item(), name)
    return str(v)


def _set_attrs(obj, attrs: Mapping):
    for k, v in attrs.items():
        if v is None:
            continue
        obj.attrs[k] = _attr_value(v, k)


def _write_tree(group, tree: Mapping, where: str):
    """Mapping -> group: nested mappings become subgroups, arrays (ndim >= 1) datasets,
    scalars and strings attributes."""
    for k, v in tree.items():
        k = str(k)
        if v is None:
            continue
        if isinstance(v, Mapping):
            _write_tree(group.require_group(k), v, f"{where}/{k}")
        elif isinstance(v, (str, bytes, Path)) or np.ndim(v) == 0:
            group.attrs[k] = _attr_value(v, f"{where}/{k}")
        else:
            group.create_dataset(k, data=_as_array(v, f"{where}/{k}"))


def _read_value(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray) and v.dtype.kind == "O":
        return np.array([x.decode() if isinstance(x, bytes) else x for x in v.ravel()], dtype=object).reshape(v.shape)
    return v


def _read_attrs(obj) -> dict:
    return {k: _read_value(v) for k, v in obj.attrs.items()}


def _read_tree(group) -> dict:
    out = _read_attrs(group)
    for k, item in group.items():
        out[k] = _read_tree(item) if isinstance(item, h5py.Group) else item[()]
    return out


def _prepare_run(r, i: int) -> dict:
    """Collect and check one case before anything is written."""
    attrs = {}
    for k, typ in CORE_ATTRS.items():
        v = _get(r, k)
        attrs[k] = typ(v) if v is not None else (math.nan if typ is float else v)
        if attrs[k] is None:
            raise ValueError(f"run {i}: {k} is None")
    for k, typ in OPTIONAL_ATTRS.items():
        v = _get(r, k, None)
        if v is not None:
            attrs[k] = typ(v)
    extra = dict(_get(r, "extra_attrs", None) or {})
    clash = sorted(set(extra) & set(CORE_ATTRS))
    if clash:
        raise ValueError(f"run {i}: extra_attrs repeats the core attributes {clash}")
    for k, v in extra.items():
        if v is None and k in attrs:  # a None never hides a value already set
            continue
        attrs[k] = v

    t = np.asarray(_get(r, "exit_time"), dtype=np.float64).reshape(-1)
    n = t.shape[0]
    sp = np.asarray(_get(r, "exit_species")).reshape(-1)
    if sp.size and not np.all(sp == np.round(sp)):
        raise ValueError(f"run {i}: exit_species must be integer indices")
    sp = sp.astype(np.int32)
    vel = np.asarray(_get(r, "exit_velocity"), dtype=np.float64).reshape(-1, 3)
    rel = np.asarray(_get(r, "exit_release_time"), dtype=np.float64).reshape(-1)
    position = _get(r, "exit_position", None)
    position = None if position is None else np.asarray(position, dtype=np.float64).reshape(-1, 3)
    diameter = _get(r, "exit_diameter", None)
    diameter = (
        _diameters_of(attrs["config_toml"], sp, f"run {i}")
        if diameter is None
        else np.asarray(diameter, dtype=np.float64).reshape(-1)
    )
    for name, a in (
        ("exit_species", sp),
        ("exit_diameter", diameter),
        ("exit_velocity", vel),
        ("exit_release_time", rel),
        *((("exit_position", position),) if position is not None else ()),
    ):
        if a.shape[0] != n:
            raise ValueError(f"run {i}: {name} has {a.shape[0]} rows, exit_time has {n}")

    series = {str(k): _as_array(v, f"series/{k}") for k, v in dict(_get(r, "series")).items()}
    bins = _get(r, "bins")
    seg = {
        "bin_edges": np.asarray(bins.edges, dtype=np.float64).reshape(-1),
        "phi_large": np.asarray(bins.phi_large, dtype=np.float64).reshape(-1),
        "count": np.asarray(bins.count).astype(np.int64).reshape(-1),
    }
    vol = getattr(bins, "volume", None)
    if vol is not None:
        seg["volume"] = np.asarray(vol, dtype=np.float64).reshape(-1)
    nb = seg["count"].shape[0]
    n_edges = seg["bin_edges"].shape[0]
    ok = n_edges == nb + 1 or (nb == 0 and n_edges <= 1)
    ok = ok and all(seg[k].shape[0] == nb for k in ("phi_large", "volume") if k in seg)
    if not ok:
        raise ValueError(
            f"run {i}: segregation bins are inconsistent "
            f"(edges {n_edges}, count {nb}, phi_large {seg['phi_large'].shape[0]})"
        )
    snaps = _get(r, "snapshots", None) or {}
    box = _get(r, "collection", None) or {}
    return {
        "collection": box,
        "attrs": attrs,
        "data": {
            "exit_time": t,
            "exit_species": sp,
            "exit_diameter": diameter,
            "exit_velocity": vel,
            "exit_release_time": rel,
            **({"exit_position": position} if position is not None else {}),
        },
        "series": series,
        "segregation": seg,
        "snapshots": snaps,
    }


def _write_file(h5path: str, prepared: list, command: str, extra_groups):
    with h5py.File(h5path, "w") as f:
        f.attrs["command"] = str(command)
        f.attrs["jaxchute_version"] = jaxchute_version()
        f.attrs["created"] = datetime.now().astimezone().isoformat(timespec="seconds")
        runs = f.create_group("runs")
        for i, p in enumerate(prepared):
            g = runs.create_group(f"{i:04d}")
            _set_attrs(g, p["attrs"])
            for k, a in p["data"].items():
                g.create_dataset(k, data=a)
            s = g.create_group("series")
            for k, a in p["series"].items():
                s.create_dataset(k, data=a)
            seg = g.create_group("segregation")
            for k, a in p["segregation"].items():
                seg.create_dataset(k, data=a)
            if p["snapshots"]:
                _write_tree(g.create_group("snapshots"), p["snapshots"], f"runs/{i:04d}/snapshots")
            if p["collection"]:
                _write_tree(g.create_group("collection"), p["collection"], f"runs/{i:04d}/collection")
            for k, facts in enumerate(mesh_provenance(p["attrs"].get("config_toml", ""))):
                _set_attrs(g.require_group("mesh").create_group(f"{k:02d}"), facts)
        for name, tree in (extra_groups or {}).items():
            if name == "runs":
                raise ValueError("extra_groups may not be named 'runs'")
            _write_tree(f.require_group(str(name)), tree, str(name))
        f.flush()


def mesh_provenance(config_toml: str) -> list[dict]:
    """Per STL file of a run's mesh walls (chute.walls = "mesh"): its path, sha256, facet count
    and bounds (m), so that a result names the geometry that made it; [] for other walls."""
    from .config import tomllib

    try:
        chute = tomllib.loads(config_toml or "").get("chute", {})
    except tomllib.TOMLDecodeError:
        return []
    if chute.get("walls") != "mesh":
        return []
    from jaxchute.mesh import load_meshes

    return load_meshes(chute.get("mesh", [])).provenance()


def _tmp_prefix(path: Path) -> str:
    """The name prefix of a write's temporary file beside `path`: ``.NAME.PID.``, to which
    `tempfile.mkstemp` adds a random part and ``.tmp``."""
    return f".{path.name}.{os.getpid()}."


def _remove_stale_tmps(path: Path) -> None:
    """Remove what killed writes of `path` left (SIGKILL runs no cleanup): temporary files of it
    whose writing process no longer exists."""
    directory = path.parent if str(path.parent) else Path(".")
    for tmp in directory.glob(f".{glob.escape(path.name)}.*.tmp"):
        pid = tmp.name[len(path.name) + 2 :].split(".", 1)[0]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
            continue  # alive: another write of the same name, leave it
        except ProcessLookupError:
            pass
        except PermissionError:
            continue  # alive, another user's
        with contextlib.suppress(OSError):
            tmp.unlink()


def write_results(path, results_list, command: str, extra_groups: Mapping | None = None, output=None) -> Path:
    """Write the cases of ``results_list`` (engine Results objects, Resultss or mappings with
    the same names) to ``path`` as ``/runs/0000``, ``/runs/0001``, ... Atomic: the file appears
    under ``path`` complete or not at all (an existing file there survives a failed write).

    ``extra_groups`` maps a root group name to a tree: nested mappings become subgroups,
    arrays (ndim >= 1) datasets, scalars and strings attributes, e.g.
    ``{"optimisation": {"angle_deg": [...], "objective": [...], "gradient": [...],
    "best_angle_deg": 31.2, "n_simulations": 12}}``. Attribute values of None are skipped.
    Where a run holds snapshots, the XDMF file of `jaxchute.xdmf` is written beside it.
    The temporary file is ``.NAME.PID.<random>.tmp`` in the same directory; one left by a killed
    write (its process gone) is removed at the next write of NAME. `output` (outputs.Output of
    ``path``): move the file only onto what was there when it was claimed (outputs.py; else
    OutputError, the results kept under a sibling name). Returns the final path.
    """
    path = Path(path)
    if output is not None and Path(output.path) != path:
        raise ValueError(f"write_results: the claimed output {output.path} is not {path}")
    prepared = [_prepare_run(r, i) for i, r in enumerate(results_list)]
    directory = path.parent if str(path.parent) else Path(".")
    directory.mkdir(parents=True, exist_ok=True)
    _remove_stale_tmps(path)
    with deferred(f"after the results were written to {path}"):
        fd, tmp = tempfile.mkstemp(prefix=_tmp_prefix(path), suffix=".tmp", dir=directory)
        os.close(fd)
        try:
            _write_file(tmp, prepared, command, extra_groups)
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file ordinary permissions
            if output is None:
                os.replace(tmp, path)
            else:
                output.commit(tmp)  # the file there is the one seen at the start, or OutputError
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        if any(p["snapshots"] for p in prepared):
            write_xdmf(path)
    return path


def _bins_from(seg) -> ExitBins:
    def arr(k, dtype, default=None):
        if seg is not None and k in seg:
            return np.asarray(seg[k][()], dtype=dtype)
        return default

    edges = arr("bin_edges", np.float64, np.empty(0))
    count = arr("count", np.int64, np.zeros(0, np.int64))
    phi = arr("phi_large", np.float64, np.full(count.shape, np.nan))
    vol = arr("volume", np.float64, np.full(count.shape, np.nan))
    for a in (edges, count, phi, vol):
        a.flags.writeable = False
    return ExitBins(edges=edges, count=count, volume=vol, phi_large=phi)


def _read_run(name: str, g) -> Results:
    attrs = _read_attrs(g)
    core = {}
    for k, typ in CORE_ATTRS.items():
        if k not in attrs:
            raise KeyError(f"runs/{name}: missing attribute {k!r}")
        core[k] = typ(attrs[k])
    known = set(CORE_ATTRS) | set(OPTIONAL_ATTRS)
    extra = {k: v for k, v in attrs.items() if k not in known}

    def ds(k, dtype, shape):
        return np.asarray(g[k][()], dtype=dtype) if k in g else np.zeros(shape, dtype)

    series = {k: v[()] for k, v in g["series"].items()} if "series" in g else {}
    return Results(
        **core,
        exit_time=ds("exit_time", np.float64, (0,)),
        exit_species=ds("exit_species", np.int32, (0,)),
        exit_diameter=np.asarray(g["exit_diameter"][()], np.float64) if "exit_diameter" in g else None,
        exit_velocity=ds("exit_velocity", np.float64, (0, 3)),
        exit_release_time=ds("exit_release_time", np.float64, (0,)),
        exit_position=np.asarray(g["exit_position"][()], np.float64) if "exit_position" in g else None,
        series=series,
        bins=_bins_from(g.get("segregation")),
        extra_attrs=extra,
        attrs=attrs,
        **{k: float(attrs.get(k, math.nan)) for k in OPTIONAL_ATTRS},
        snapshots=_read_tree(g["snapshots"]) if "snapshots" in g else {},
        collection=_read_tree(g["collection"]) if "collection" in g else {},
        name=name,
    )


def load_results(path) -> LoadedResults:
    """Read a results file: ``runs, attrs = load_results(path)``.

    ``runs`` is a list of :class:`Results` in group order (0000, 0001, ...), ``attrs`` the
    root attributes (command, jaxchute_version, created). Other root groups: :func:`load_group`.
    """
    with h5py.File(path, "r") as f:
        attrs = _read_attrs(f)
        runs = [_read_run(k, f["runs"][k]) for k in sorted(f["runs"])] if "runs" in f else []
    return LoadedResults(runs=runs, attrs=attrs)


def load_group(path, name: str) -> dict:
    """A root group other than /runs (e.g. ``"optimisation"``) as a dict: datasets as numpy
    arrays, attributes as python scalars/str, subgroups as nested dicts."""
    with h5py.File(path, "r") as f:
        if name not in f:
            raise KeyError(f"{path}: no group {name!r}")
        return _read_tree(f[name])
