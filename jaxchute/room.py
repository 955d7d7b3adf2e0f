"""The lists' room a case's runs learned (model.Capacities), kept beside the compilation cache.

    capacities = recall(folder, config, angles)        # None: no run of this case kept one
    remember(folder, config, angles, capacities)       # after a run: its fitted room

A run learns the room of its neighbour and contact lists by overflowing them: each growth
reruns a chunk and compiles a program for the new shape (model.Capacities). A later run of the
same case that starts from the room the earlier one ended with (its contact lists fitted to
the most contacts its steps needed, `Capacities.fitted`) reruns nothing and compiles, or loads
from the cache, only the programs of those shapes. The room is kept per case: the config
(fully resolved, its seed and angle left out: seeds share their statistics) and the angles run
together (a 15 degree bed needs more room than a 60 degree stream), as one small JSON file in
``<cache folder>/capacities/``. A file that cannot be read is ignored (a run learns its room
again); a run that needs more than it recalled grows it as before.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

from jaxchute.config import config_to_toml, replace
from jaxchute.model import Capacities

__all__ = ["recall", "remember", "case_key"]

SUBFOLDER = "capacities"


def case_key(config, angles) -> str:
    """A name for the case of `config` run at `angles` (deg), whatever its seed."""
    plain = replace(config, chute={"angle_deg": 0.0}, insertion={"seed": 0})
    angles = ",".join(f"{float(a):.12g}" for a in sorted(set(angles)))
    return hashlib.sha256(f"{config_to_toml(plain)}\nangles = {angles}\n".encode()).hexdigest()[:24]


def _path(folder, config, angles) -> Path:
    return Path(folder) / SUBFOLDER / f"{case_key(config, angles)}.json"


def recall(folder, config, angles) -> Capacities | None:
    """The room kept for the case (None: none kept, no `folder`, or a file that cannot be read)."""
    if not folder:
        return None
    try:
        d = json.loads(_path(folder, config, angles).read_text())
        return Capacities(
            n=int(d["n"]),
            row=int(d["row"]),
            pairs=tuple((int(m), int(r)) for m, r in d["pairs"]),
            contacts=tuple((int(m), int(r)) for m, r in d["contacts"]),
            facets=int(d.get("facets", 0)),
            facet_pairs=tuple((int(m), int(r)) for m, r in d.get("facet_pairs", [])),
        )
    except (OSError, ValueError, KeyError, TypeError):
        return None


def remember(folder, config, angles, capacities: Capacities) -> None:
    """Keep the fitted room of `capacities` for the case's next runs (nothing without `folder`)."""
    if not folder:
        return
    fitted = capacities.fitted()
    path = _path(folder, config, angles)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(
        {
            "n": fitted.n,
            "row": fitted.row,
            "pairs": fitted.pairs,
            "contacts": fitted.contacts,
            "facets": fitted.facets,
            "facet_pairs": fitted.facet_pairs,
        }
    )
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")  # written whole, then renamed
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)
