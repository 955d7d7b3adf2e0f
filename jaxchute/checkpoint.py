"""Checkpoints of long runs: the driver's loop state at a chunk boundary, written every
`run.checkpoint_every` seconds of wall time (and when a run is interrupted), read back by
`jaxchute resume`.

    checkpointer = Checkpointer("out.h5.checkpoint", every_s=600, meta={...})
    driver.run(model, cases, checkpoint=checkpointer)          # writes it when due
    meta, state = load("out.h5.checkpoint")
    driver.run(model, cases, resume=state)                     # goes on as if never stopped

A checkpoint holds everything the loop needs to go on: every slot's state (positions,
velocities, spins, forces, status, exits), its list of every particle with the open contacts'
tangential history, the inflow's particles, which case each slot runs and which wait, the
records so far, the finished cases, the lists' learned capacities, and `meta` (the command,
its config as TOML, its cases, its output). The inflow needs no RNG state: it is drawn once,
before the run, and lives in the particles. Lists are rebuilt at a chunk's first step and
summed in canonical order (neighbors.py), so a resumed run gives the same bits as one that
never stopped.

The file is a Python pickle (numpy arrays and the jaxchute pytrees), written atomically: a
temporary file beside it, moved onto its name once complete. Load only checkpoints you wrote:
unpickling runs code named in the file.
"""

from __future__ import annotations

import os
import pickle
import tempfile
import time
from pathlib import Path

FORMAT = 1  # the layout of the file; a checkpoint of another layout is refused


class CheckpointError(ValueError):
    """A file that is not a jaxchute checkpoint of this version (one line: path and reason)."""


class Checkpointer:
    """Writes the driver's loop state to `path` once `every_s` seconds of wall time have passed
    since the last write (or the start), and on an interrupt; removes it when the run is done
    (`keep=True` leaves it)."""

    def __init__(self, path, every_s: float, meta: dict, keep: bool = False):
        self.path, self.every_s, self.meta, self.keep = Path(path), float(every_s), dict(meta), keep
        self.last = time.monotonic()
        self.n_saved = 0

    def due(self) -> bool:
        return time.monotonic() - self.last >= self.every_s

    def save(self, state: dict) -> None:
        payload = {"format": FORMAT, "meta": self.meta, "state": state}
        handle, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent or ".")
        try:
            with os.fdopen(handle, "wb") as f:
                pickle.dump(payload, f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, self.path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self.last = time.monotonic()
        self.n_saved += 1

    def done(self) -> None:
        """The run ended: its results are the caller's to write; the checkpoint goes (unless kept)."""
        if not self.keep:
            self.path.unlink(missing_ok=True)


def load(path) -> tuple[dict, dict]:
    """(meta, loop state) of a checkpoint file; CheckpointError if it is not one."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            payload = pickle.load(f)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such file; allowed: a FILE.h5.checkpoint that a run wrote") from None
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError) as e:
        raise CheckpointError(f"{path}: not a jaxchute checkpoint ({type(e).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a jaxchute checkpoint of format {FORMAT}")
    return payload["meta"], payload["state"]
