"""Checkpoints of long runs: the driver's loop state at a chunk boundary, written every
`run.checkpoint_every` seconds of wall time and when a run is interrupted (Ctrl-C, SIGTERM), read
back by `jaxchute resume`.

    checkpointer = Checkpointer("out.h5.checkpoint", every_s=600, meta={...})
    driver.run(model, cases, checkpoint=checkpointer)          # writes it when due
    meta, state = load("out.h5.checkpoint")
    driver.run(model, cases, resume=state)                     # goes on as if never stopped

A checkpoint holds everything the loop needs to go on: every slot's state (positions,
velocities, spins, forces, status, exits), its list of every particle with the open contacts'
tangential history, the inflow's particles, which case each slot runs and which wait, the
records so far, the finished cases, the lists' learned capacities, and `meta` (the command,
its config as TOML, its cases, its output, the devices and mode it ran on). The inflow needs no
RNG state: it is drawn once, before the run, and lives in the particles. Lists are rebuilt at a
chunk's first step and summed in canonical order (neighbors.py), so a resumed run gives the
same bits as one that never stopped.

The file is data, not code (format 2; docs/interface.md, "Checkpoints"): HDF5 with a 512-byte
user block in front. The user block holds a header, ``jaxchute checkpoint``, ``format 2`` and the
sha256 of every byte after it, so that any damaged byte or a truncation is found before HDF5
reads the file. The HDF5 part holds the root attributes ``format``, ``jaxchute_version``,
``created``, ``meta`` (JSON), ``config_toml``, ``tree`` (JSON: the loop state's structure) and
``sha256`` (over every array's name, dtype, shape and bytes, then the tree, meta and config
text), and one dataset per array under ``/arrays``, named by its place in the loop state (e.g.
``arrays/batch/2/position``). The structure is generic: a dataclass or NamedTuple is stored by
its class name and fields, a dict by its keys, lists and tuples by position, numbers, strings
and None in the JSON, so a pytree that gains fields needs no change here; a checkpoint whose
classes have other fields than this version's is refused as one of another version. Loading
imports only jaxchute's own modules (the classes named) and never runs code from the file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib
import json
import math
import os
import tempfile
import time
from datetime import datetime
from pathlib import Path

import h5py
import numpy as np

from jaxchute.interrupts import deferred

FORMAT = 2  # the layout of the file; a checkpoint of another layout is refused
MAGIC = b"jaxchute checkpoint\n"
USER_BLOCK = 512  # bytes before the HDF5 part: the header with its sha256
REQUIRED_META = ("command", "cases", "out", "command_line", "devices", "reproducible")
_FLOAT0 = np.dtype([("float0", np.void, 0)])  # jax.dtypes.float0: tangents of integer leaves


class CheckpointError(ValueError):
    """A file that is not a sound jaxchute checkpoint of this version (one line: path and reason)."""


class Checkpointer:
    """Writes the driver's loop state to `path` once `every_s` seconds of wall time have passed
    since the last write (or the start; `every_s` 0: never on a timer), and on an interrupt;
    removes it when the run is done (`keep=True` leaves it)."""

    def __init__(self, path, every_s: float, meta: dict, keep: bool = False):
        self.path, self.meta, self.keep = Path(path), dict(meta), keep
        self.every_s = float(every_s) if every_s > 0 else math.inf
        self.last = time.monotonic()
        self.n_saved = 0

    def due(self) -> bool:
        return time.monotonic() - self.last >= self.every_s

    def save(self, state: dict) -> None:
        write(self.path, self.meta, state)
        self.last = time.monotonic()
        self.n_saved += 1

    def done(self) -> None:
        """The run ended: its results are the caller's to write; the checkpoint goes (unless kept)."""
        if not self.keep:
            self.path.unlink(missing_ok=True)


# ------------------------------------------------------------------ the loop state as named arrays


def _class_name(cls) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _key(k) -> str:
    """A dict key or field name as one part of an array's name (no '/' inside it)."""
    return str(k).replace("%", "%25").replace("/", "%2F")


def _flatten(x, name: str, arrays: dict):
    """The JSON node of `x`; its arrays go into `arrays` under their names (`name/field/...`)."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, (int, float)) and not isinstance(x, (np.generic)):
        return x
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {
            "dataclass": _class_name(type(x)),
            "fields": {f.name: _flatten(getattr(x, f.name), f"{name}/{f.name}", arrays) for f in dataclasses.fields(x)},
        }
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return {
            "namedtuple": _class_name(type(x)),
            "fields": {f: _flatten(getattr(x, f), f"{name}/{f}", arrays) for f in x._fields},
        }
    if isinstance(x, (list, tuple)):
        kind = "list" if isinstance(x, list) else "tuple"
        return {kind: [_flatten(v, f"{name}/{i}", arrays) for i, v in enumerate(x)]}
    if isinstance(x, dict):
        items = []
        for k, v in x.items():
            if not (k is None or isinstance(k, (bool, int, float, str))):
                raise TypeError(
                    f"checkpoint: {name} has a key {k!r} of type {type(k).__name__}; allowed: str, int, float"
                )
            items.append([k, _flatten(v, f"{name}/{_key(k)}", arrays)])
        return {"dict": items}
    if isinstance(x, np.generic) or hasattr(x, "__array__"):
        a = np.asarray(x)
        if a.dtype == _FLOAT0:
            return {"float0": list(a.shape)}
        if a.dtype.kind not in "biufc":
            raise TypeError(f"checkpoint: {name} is an array of dtype {a.dtype}; allowed: numbers and bools")
        if name in arrays:
            raise ValueError(f"checkpoint: two arrays of the loop state are named {name}")
        arrays[name] = _contiguous(a)
        return {"scalar" if isinstance(x, np.generic) else "array": name}
    raise TypeError(f"checkpoint: {name} is a {type(x).__name__}; allowed: arrays, numbers, strings, containers")


def _contiguous(a: np.ndarray) -> np.ndarray:
    """`a` in C order, of its own shape (np.ascontiguousarray makes a 0-d array 1-d)."""
    return a if a.flags.c_contiguous else a.copy(order="C")


# classes that moved since checkpoints named them: old name -> new name
MOVED = {"jaxchute.model:Capacities": "jaxchute.room:Capacities"}


def _class(node_kind: str, name: str, where: str):
    """The jaxchute class `name` ("module:qualname", or its new place in MOVED) of a dataclass or
    NamedTuple node."""
    module, _, qualname = MOVED.get(name, name).partition(":")
    if not (module == "jaxchute" or module.startswith("jaxchute.")):
        raise CheckpointError(f"names the class {name}; allowed: jaxchute's own classes")
    try:
        cls = importlib.import_module(module)
        for part in qualname.split("."):
            cls = getattr(cls, part)
    except (ImportError, AttributeError):
        raise CheckpointError(f"names the class {name}, which this jaxchute has not (another version)") from None
    fits = dataclasses.is_dataclass(cls) if node_kind == "dataclass" else issubclass(cls, tuple)
    if not isinstance(cls, type) or not fits or (node_kind == "namedtuple" and not hasattr(cls, "_fields")):
        raise CheckpointError(f"{where}: {name} is not a {node_kind} in this jaxchute (another version)")
    return cls


def _build(node, arrays: dict, where: str = "state"):
    """The value of a JSON node of `_flatten` (CheckpointError where it does not fit this code)."""
    if node is None or isinstance(node, (bool, int, float, str)):
        return node
    if not isinstance(node, dict) or len(node) not in (1, 2):
        raise CheckpointError(f"{where}: not a node of the loop state")
    if "array" in node or "scalar" in node:
        name = node.get("array", node.get("scalar"))
        if name not in arrays:
            raise CheckpointError(f"{where}: the array {name} is missing")
        a = np.asarray(arrays[name])  # a 0-d dataset reads back as a numpy scalar
        return a[()] if "scalar" in node else a
    if "float0" in node:
        return np.zeros(tuple(node["float0"]), _FLOAT0)
    if "list" in node:
        return [_build(v, arrays, f"{where}/{i}") for i, v in enumerate(node["list"])]
    if "tuple" in node:
        return tuple(_build(v, arrays, f"{where}/{i}") for i, v in enumerate(node["tuple"]))
    if "dict" in node:
        return {k: _build(v, arrays, f"{where}/{_key(k)}") for k, v in node["dict"]}
    for kind in ("dataclass", "namedtuple"):
        if kind in node:
            cls = _class(kind, node[kind], where)
            saved = node["fields"]
            ours = [f.name for f in dataclasses.fields(cls)] if kind == "dataclass" else list(cls._fields)
            if sorted(saved) != sorted(ours):
                raise CheckpointError(
                    f"{where}: its {cls.__name__} has the fields {sorted(saved)}, this jaxchute's {sorted(ours)} "
                    "(a checkpoint of another version)"
                )
            values = {k: _build(v, arrays, f"{where}/{k}") for k, v in saved.items()}
            if kind == "namedtuple":
                return cls(**values)
            init = {f.name for f in dataclasses.fields(cls) if f.init}
            obj = cls(**{k: v for k, v in values.items() if k in init})
            for k in values.keys() - init:
                object.__setattr__(obj, k, values[k])
            return obj
    raise CheckpointError(f"{where}: an unknown kind of node {sorted(node)}")


def _digest(arrays: dict, *texts: str) -> str:
    """sha256 over every array (name, dtype, shape, bytes; in name order), then `texts`."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = _contiguous(np.asarray(arrays[name]))
        h.update(f"{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    for t in texts:
        h.update(b"\0" + t.encode())
    return h.hexdigest()


def _header(fmt: int, file_digest: str) -> bytes:
    text = MAGIC + f"format {fmt}\nsha256 {file_digest}\n".encode()
    return text + b"\0" * (USER_BLOCK - len(text))


def _file_digest(f) -> str:
    """sha256 of an open file's bytes after the user block."""
    f.seek(USER_BLOCK)
    h = hashlib.sha256()
    for block in iter(lambda: f.read(1 << 20), b""):
        h.update(block)
    return h.hexdigest()


# ------------------------------------------------------------------ writing and reading


def write(path, meta: dict, state) -> Path:
    """Write `meta` (JSON-able; its "config_toml" goes to its own attribute) and the loop state
    `state` to `path`: atomically (a temporary file beside it, fsync-ed, renamed onto it), a
    Ctrl-C or SIGTERM held until it is in place."""
    from jaxchute.results import jaxchute_version

    path = Path(path)
    arrays: dict = {}
    tree = json.dumps(_flatten(state, "", arrays))
    meta = dict(meta)
    config_toml = str(meta.pop("config_toml", ""))
    meta_text = json.dumps(meta)
    with deferred(f"after the checkpoint was written to {path}"):
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent if str(path.parent) else ".")
        os.close(fd)
        try:
            with h5py.File(tmp, "w", userblock_size=USER_BLOCK) as f:
                f.attrs["format"] = FORMAT
                f.attrs["jaxchute_version"] = jaxchute_version()
                f.attrs["created"] = datetime.now().astimezone().isoformat(timespec="seconds")
                f.attrs["meta"] = meta_text
                f.attrs["config_toml"] = config_toml
                f.attrs["tree"] = tree
                f.attrs["sha256"] = _digest(arrays, tree, meta_text, config_toml)
                group = f.create_group("arrays")
                for name, a in arrays.items():
                    group.create_dataset(name.lstrip("/"), data=a)
            with open(tmp, "r+b") as fh:
                header = _header(FORMAT, _file_digest(fh))
                fh.seek(0)
                fh.write(header)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
    return path


@dataclasses.dataclass
class Checkpoint:
    """A checkpoint file read and checked (`read`): its `meta` (with "config_toml"), and the loop
    state as arrays and structure, built by `state()` (which imports the classes it names: call
    it once jax is configured)."""

    path: Path
    meta: dict
    tree: object
    arrays: dict

    def state(self):
        try:
            return _build(self.tree, self.arrays)
        except CheckpointError as e:
            raise CheckpointError(f"{self.path}: {e}") from None


def _check_header(path: Path, f) -> None:
    """The user block: jaxchute's header, format FORMAT, the sha256 of the rest of the file."""
    head = f.read(USER_BLOCK)
    if not head.startswith(MAGIC):
        if head[:1] == b"\x80":  # a pickle: what format 1 was
            raise CheckpointError(
                f"{path}: a checkpoint of an older jaxchute (format 1, a Python pickle), which this one "
                f"does not load (loading it would run code from the file); allowed: a checkpoint of format "
                f"{FORMAT}: rerun the command"
            )
        raise CheckpointError(f"{path}: not a jaxchute checkpoint (no jaxchute checkpoint header)")
    lines = head[len(MAGIC) :].split(b"\n")
    try:
        fmt = int(lines[0].decode("ascii").removeprefix("format "))
    except (UnicodeDecodeError, ValueError):
        raise CheckpointError(f"{path}: damaged (its header's format line is unreadable)") from None
    if fmt != FORMAT:
        raise CheckpointError(
            f"{path}: a checkpoint of format {fmt}; this jaxchute reads format {FORMAT} (another version)"
        )
    expected = _header(fmt, lines[1].decode("ascii", "replace").removeprefix("sha256 ") if len(lines) > 1 else "")
    if len(head) < USER_BLOCK or head != expected:
        raise CheckpointError(f"{path}: damaged (its header is not as written: a changed or truncated file)")
    if _file_digest(f) != lines[1].decode("ascii").removeprefix("sha256 "):
        raise CheckpointError(f"{path}: damaged (its sha256 does not match its content: a changed or truncated file)")


def read(path) -> Checkpoint:
    """Read and check a checkpoint file; CheckpointError (one line: the path and the reason) if
    it is missing, not one, damaged or of another format."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            _check_header(path, f)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such file; allowed: a FILE.h5.checkpoint that a run wrote") from None
    except IsADirectoryError:
        raise CheckpointError(f"{path} is a directory; allowed: a FILE.h5.checkpoint that a run wrote") from None
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read it ({e.strerror or type(e).__name__})") from None
    try:
        with h5py.File(path, "r") as f:
            attrs = {k: f.attrs[k] for k in ("format", "meta", "config_toml", "tree", "sha256") if k in f.attrs}
            arrays = {}

            def take(name, item):
                if isinstance(item, h5py.Dataset):
                    arrays["/" + name] = item[()]

            if "arrays" in f:
                f["arrays"].visititems(take)
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: damaged (HDF5 cannot read it: {' '.join(str(e).split())})") from None
    if int(attrs.get("format", -1)) != FORMAT:
        raise CheckpointError(f"{path}: a checkpoint of format {attrs.get('format')}; this jaxchute reads {FORMAT}")
    texts = [attrs.get(k) for k in ("tree", "meta", "config_toml")]
    texts = [t.decode() if isinstance(t, bytes) else t for t in texts]
    if not all(isinstance(t, str) for t in texts) or _digest(arrays, *texts) != attrs.get("sha256"):
        raise CheckpointError(f"{path}: damaged (the sha256 of its arrays and structure does not match)")
    tree_text, meta_text, config_toml = texts
    try:
        tree, meta = json.loads(tree_text), json.loads(meta_text)
    except ValueError:
        raise CheckpointError(f"{path}: damaged (its structure is not JSON)") from None
    if not isinstance(meta, dict) or any(k not in meta for k in REQUIRED_META):
        raise CheckpointError(f"{path}: its meta lacks {[k for k in REQUIRED_META if k not in meta]} (another version)")
    meta["config_toml"] = config_toml
    return Checkpoint(path=path, meta=meta, tree=tree, arrays=arrays)


def load(path) -> tuple[dict, dict]:
    """(meta, loop state) of a checkpoint file; CheckpointError if it is not a sound one."""
    ckpt = read(path)
    return ckpt.meta, ckpt.state()
