"""jax-md's `partition` module (its neighbour-list types), without the cost of the rest of jax-md.

jaxchute's lists are jax-md's `partition.NeighborList` values (format OrderedSparse) with its
error codes (`PartitionError`, `PEC`) and `NeighborListFns`. `import jax_md.partition` runs
`jax_md/__init__.py` first, which imports every module of the package (its neural networks with
flax and e3nn-jax, rigid bodies, energies): ~7 s over `import jax` on this project's 2-core CPU,
for a module that needs a fraction of a second (docs/measurements.md, "jax-md a requirement").

`partition` is imported on its first use, not with this module. When jax_md is not imported
yet, this module then registers a bare package module `jax_md` (the
installed package's own spec and `__path__`, none of its code run) and imports
`jax_md.partition` through Python's normal machinery, which runs only that module and what it
imports (`jax_md.space`, `jax_md.util`, `jax_md.dataclasses`, absl, jraph). They are the
installed modules under their own names, loaded once: `partition.NeighborList is
jax_md.partition.NeighborList` for any code that imports jax_md itself, before or after. The
bare package imports any other submodule on first use (`jax_md.energy`, `from jax_md import
simulate`); only `__init__`'s own side effect, loading `jax_md.colab_tools` where IPython is
installed, is skipped. If jax_md was imported already, its modules are used as they are.

(This project's `_jaxmd.py` of 2026-12-16, commit e6d42d2, again, for partition alone.)
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types


def _bare_package(name: str) -> types.ModuleType:
    """sys.modules[name], or a package module for `name` that runs none of its __init__ code and
    imports its submodules as attributes on first use (PEP 562)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)  # finds the package; runs none of its code
    if spec is None or spec.submodule_search_locations is None:
        raise ImportError(f"{name} is not installed (jaxchute's neighbour lists are its own: pip install jax-md)")
    package = importlib.util.module_from_spec(spec)

    def __getattr__(attr: str):
        if attr.startswith("__"):
            raise AttributeError(attr)
        try:
            return importlib.import_module(f"{name}.{attr}")
        except ModuleNotFoundError as error:
            if error.name != f"{name}.{attr}":
                raise
            raise AttributeError(f"module {name!r} has no attribute {attr!r}") from None

    package.__getattr__ = __getattr__
    sys.modules[name] = package
    return package


def __getattr__(name: str):
    """`partition`, imported on first use (PEP 562): a module that imports this one only to use
    the lists in its functions (neighbors.py) costs nothing at import."""
    if name != "partition":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    _bare_package("jax_md")
    module = importlib.import_module("jax_md.partition")
    globals()["partition"] = module
    return module
