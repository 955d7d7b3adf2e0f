# Copyright 2019 Google LLC
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     https://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.
#
# Modified for jaxchute (2026-12-16): a copy of the neighbour-list types of jax-md 0.2.29
# (`jax_md/partition.py`: PartitionErrorCode, PartitionError, NeighborListFormat, NeighborList,
# NeighborListFns) and of its pytree dataclass decorator (`jax_md/dataclasses.py`: dataclass,
# static_field), docstrings shortened, code reformatted; nothing else of jax-md (its cell lists,
# neighbour-list builders, the deprecated `NeighborListFns.__call__`) is copied.
# Source: https://github.com/jax-md/jax-md (jax-md 0.2.29 from PyPI).

"""jax-md's neighbour-list format, without jax-md.

jaxchute builds its own lists (`neighbors.py`) in jax-md's `NeighborList` pytree of format
`OrderedSparse`, with jax-md's error codes and `NeighborListFns(allocate, update)`. Those types
are all it uses of jax-md, and jax-md's release requires flax and pymatgen (82 more
distributions, 532 MB: docs/measurements.md, "Install"), so they are copied here and jax-md is
an optional extra (`pip install ".[jaxmd]"`). tests/test_jaxmd.py checks, where jax-md is
installed, that these types have jax-md's fields, static fields, pytree leaves, codes and
methods, and that a list converted to jax-md's class field by field (`_to_jax_md` there: the
error and the format as jax-md's) is read by jax-md's own functions.
"""

from __future__ import annotations

import dataclasses as _dataclasses
from collections.abc import Callable
from enum import Enum, IntEnum
from typing import Any

import jax
import jax.numpy as jnp

Array = jax.Array


# ---------------------------------------------------------------------------- jax_md.dataclasses


def dataclass(clz=None, *, frozen: bool = True, **dataclass_kwargs: Any):
    """A frozen dataclass registered as a JAX pytree (`jax.tree_util.register_dataclass`): fields
    made with `static_field` are static (part of the tree's structure), the others its leaves.
    Instances get `set(**changes)`, a `dataclasses.replace`."""

    def decorate(target):
        registered = jax.tree_util.register_dataclass(_dataclasses.dataclass(frozen=frozen, **dataclass_kwargs)(target))
        registered.set = lambda self, **changes: _dataclasses.replace(self, **changes)
        return registered

    return decorate if clz is None else decorate(clz)


def static_field(*, metadata: dict[str, Any] | None = None, **field_kwargs: Any):
    """A dataclass field that JAX treats as static (not a pytree leaf)."""
    combined = dict(metadata or {})
    combined.setdefault("static", True)
    combined["pytree_node"] = False
    return _dataclasses.field(metadata=combined, **field_kwargs)


# ---------------------------------------------------------------------------- jax_md.partition


class PartitionErrorCode(IntEnum):
    """Bits of a neighbour list's error code: NEIGHBOR_LIST_OVERFLOW (no room for every pair),
    CELL_LIST_OVERFLOW (a cell, here a row of three cells, held more particles than its room),
    CELL_SIZE_TOO_SMALL and MALFORMED_BOX (unused by jaxchute's lists)."""

    NONE = 0
    NEIGHBOR_LIST_OVERFLOW = 1 << 0
    CELL_LIST_OVERFLOW = 1 << 1
    CELL_SIZE_TOO_SMALL = 1 << 2
    MALFORMED_BOX = 1 << 3


PEC = PartitionErrorCode


@dataclass
class PartitionError:
    """The error code (uint8 array) of a list's builds; bits stay set until it is allocated anew."""

    code: Array

    def update(self, bit: int, pred: Array) -> PartitionError:
        """This error with `bit` set where `pred` holds."""
        zero = jnp.zeros((), jnp.uint8)
        bit = jnp.array(bit, dtype=jnp.uint8)
        return PartitionError(self.code | jnp.where(pred, bit, zero))

    def __str__(self) -> str:
        if not jnp.any(self.code):
            return ""
        if jnp.any(self.code & PEC.NEIGHBOR_LIST_OVERFLOW):
            return "Partition Error: Neighbor list buffer overflow."
        if jnp.any(self.code & PEC.CELL_LIST_OVERFLOW):
            return "Partition Error: Cell list buffer overflow"
        if jnp.any(self.code & PEC.CELL_SIZE_TOO_SMALL):
            return "Partition Error: Cell size too small"
        if jnp.any(self.code & PEC.MALFORMED_BOX):
            return "Partition Error: Incorrect box format. Expecting upper triangular."
        raise ValueError(f"Unexpected Error Code {self.code}.")

    __repr__ = __str__


class NeighborListFormat(Enum):
    """Dense: idx (N, max_neighbours), the partners of each particle. Sparse: idx (2, max_pairs),
    the (i, j) of each pair, both ways. OrderedSparse: as Sparse, each pair once (i < j)."""

    Dense = 0
    Sparse = 1
    OrderedSparse = 2


Dense = NeighborListFormat.Dense
Sparse = NeighborListFormat.Sparse
OrderedSparse = NeighborListFormat.OrderedSparse


@dataclass
class NeighborList:
    """A neighbour list: idx (its format's shape; padded with N), the positions it was built on,
    its error code; static: the room of its cells (`cell_list_capacity`) and for pairs
    (`max_occupancy`, changing it recompiles), its format, its cell size and cell-list function
    (None in jaxchute), and the function that rebuilds it (`update_fn(position, nbrs)`)."""

    idx: Array
    reference_position: Array
    error: PartitionError
    cell_list_capacity: int | None = static_field()
    max_occupancy: int = static_field()
    format: NeighborListFormat = static_field()
    cell_size: float | None = static_field()
    cell_list_fn: Callable | None = static_field()
    update_fn: Callable[..., NeighborList] = static_field()

    def update(self, position: Array, **kwargs) -> NeighborList:
        """The list rebuilt on `position`, with this list's room."""
        return self.update_fn(position, self, **kwargs)

    @property
    def did_buffer_overflow(self) -> Array:
        """Nonzero when the pairs or a cell outgrew their room."""
        return self.error.code & (PEC.NEIGHBOR_LIST_OVERFLOW | PEC.CELL_LIST_OVERFLOW)

    @property
    def cell_size_too_small(self) -> Array:
        return self.error.code & PEC.CELL_SIZE_TOO_SMALL

    @property
    def malformed_box(self) -> Array:
        return self.error.code & PEC.MALFORMED_BOX


@dataclass
class NeighborListFns:
    """`allocate(position, ...)` a new list (sizes fixed here, outside jit) and
    `update(position, nbrs)` it (jittable); iterates as (allocate, update)."""

    allocate: Callable[..., NeighborList] = static_field()
    update: Callable[..., NeighborList] = static_field()

    def __iter__(self):
        return iter((self.allocate, self.update))
