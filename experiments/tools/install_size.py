"""What an install of jaxchute brings: the distributions of the running environment that its
requirements pull in, and which of them come only through one requirement (by default jax-md).

Run it with the Python of the environment to measure, after `pip install .`:

    python3 -m venv /tmp/v && /tmp/v/bin/pip install . && /tmp/v/bin/python -m experiments.tools.install_size

Sizes are the installed files listed in each distribution's RECORD (MB = 1e6 bytes; `du` of
site-packages counts also the bytecode Python writes later and the file system's blocks).
"""

from __future__ import annotations

import argparse
import importlib.metadata as metadata
import os

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

DISTRIBUTIONS = {canonicalize_name(d.metadata["Name"]): d for d in metadata.distributions()}


def requirements(name: str, extras: frozenset[str]) -> list[tuple[str, frozenset[str]]]:
    """(name, extras) of each requirement of an installed distribution that applies here."""
    out = []
    for line in DISTRIBUTIONS[name].requires or []:
        req = Requirement(line)
        if req.marker is None or any(req.marker.evaluate({"extra": e}) for e in {"", *extras}):
            out.append((canonicalize_name(req.name), frozenset(req.extras)))
    return out


def closure(roots) -> set[str]:
    """The installed distributions that `roots` [(name, extras)] pull in, themselves included."""
    seen, names, todo = set(), set(), list(roots)
    while todo:
        name, extras = todo.pop()
        if (name, extras) in seen or name not in DISTRIBUTIONS:
            continue
        seen.add((name, extras))
        names.add(name)
        todo += requirements(name, extras)
    return names


def size_mb(name: str) -> float:
    dist = DISTRIBUTIONS[name]
    return sum(os.path.getsize(p) for p in map(dist.locate_file, dist.files or []) if os.path.isfile(p)) / 1e6


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--without", default="jax-md", help="the requirement to single out (default jax-md)")
    parser.add_argument("--extras", default="", help="jaxchute's extras installed, e.g. test,dev")
    args = parser.parse_args()
    extras = frozenset(e for e in args.extras.split(",") if e)
    top = requirements("jaxchute", extras)
    every = closure([("jaxchute", extras)])
    rest = closure([r for r in top if r[0] != canonicalize_name(args.without)]) | {"jaxchute"}
    only = sorted(every - rest, key=size_mb, reverse=True)
    total = sum(map(size_mb, every))
    print(f"jaxchute and its requirements: {len(every)} distributions, {total:.0f} MB")
    print(f"only through {args.without}: {len(only)} distributions, {sum(map(size_mb, only)):.0f} MB")
    for name in only:
        print(f"  {name:30s} {size_mb(name):7.1f} MB  {DISTRIBUTIONS[name].version}")
    print("the largest of the others:")
    for name in sorted(rest, key=size_mb, reverse=True)[:10]:
        print(f"  {name:30s} {size_mb(name):7.1f} MB  {DISTRIBUTIONS[name].version}")


if __name__ == "__main__":
    main()
