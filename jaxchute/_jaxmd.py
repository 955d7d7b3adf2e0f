"""The two parts of jax-md that jaxchute uses, without the cost of the rest.

jaxchute keeps jax-md's neighbour-list format (``partition.NeighborList``, ``NeighborListFns``,
``PartitionError``, ``PEC``, ``OrderedSparse``) and its pytree dataclasses (``dataclasses``).
``import jax_md`` runs ``jax_md/__init__.py``, which imports every module of the package: its
neural networks (flax, e3nn-jax, scipy), rigid bodies, energies... about 6-9 s on the project's
2-core CPU for two modules that need a fraction of a second after jax itself.

This module imports ``jax_md.partition`` and ``jax_md.dataclasses`` from the installed jax-md
without running its ``__init__``: when jax_md is not imported yet, it registers a bare package
module ``jax_md`` (the installed package's own spec and ``__path__``, no code run), so that
Python's normal import machinery finds and runs the submodules (and only what they import:
``jax_md.space``, ``jax_md.util``, jraph). They are the installed modules, loaded once, under
their own names: ``_jaxmd.partition.NeighborList is jax_md.partition.NeighborList``, and pytrees,
isinstance checks and pickles agree with any code that imports jax_md itself. The bare package
loads any other submodule on first use (``import jax_md; jax_md.energy`` or
``from jax_md import energy`` still work); only the package's own ``__init__`` side effects
(``jax_md.colab_tools``, loaded when IPython is installed) are skipped. If jax_md was imported
already, its modules are simply used.

Use ``from jaxchute._jaxmd import partition, dataclasses``.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types

__all__ = ["partition", "dataclasses"]


def _bare_package(name: str) -> types.ModuleType:
    """sys.modules[name], or a package module for `name` that runs none of its __init__ code and
    imports its submodules as attributes on first use (PEP 562)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)  # finds the package; runs none of its code
    if spec is None or spec.submodule_search_locations is None:
        raise ImportError(f"{name} is not installed (jaxchute needs its neighbour lists: pip install jax-md)")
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


_bare_package("jax_md")
partition = importlib.import_module("jax_md.partition")
dataclasses = importlib.import_module("jax_md.dataclasses")
