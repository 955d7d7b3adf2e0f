"""jaxchute._partition against jax-md itself: the copied neighbour-list types have jax-md's
fields, static fields, pytree leaves, error codes and methods; a jaxchute list converts to jax-md's
class and back, jax-md's own functions read it, and it holds the pairs jax-md's own OrderedSparse
list holds. Skipped where jax-md is not installed (it is an optional extra: pip install
".[jaxmd]"); that jaxchute imports no jax-md at all is checked everywhere."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxchute import _partition, neighbors
from jaxchute.state import State

ROOT = Path(__file__).resolve().parents[1]


def test_jaxchute_imports_no_jax_md():
    """A fresh process that imports the CLI and runs no command has loaded no module of jax-md,
    flax or pymatgen."""
    code = (
        "import sys, jaxchute.cli, jaxchute.driver, jaxchute.sweep\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'jax_md', 'flax', 'pymatgen', 'jraph'}))"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["[]"]


@pytest.fixture(scope="module")
def jax_md_partition():
    return pytest.importorskip("jax_md.partition")


def _fields(cls):
    """(name, static, pytree node) of each field, in order."""
    return [(f.name, f.metadata.get("static"), f.metadata.get("pytree_node")) for f in dataclasses.fields(cls)]


@pytest.mark.parametrize("name", ["NeighborList", "NeighborListFns", "PartitionError"])
def test_same_fields_and_static_fields(jax_md_partition, name):
    assert _fields(getattr(_partition, name)) == _fields(getattr(jax_md_partition, name))


def test_same_codes_and_formats(jax_md_partition):
    assert {c.name: int(c) for c in _partition.PEC} == {c.name: int(c) for c in jax_md_partition.PEC}
    assert {f.name: f.value for f in _partition.NeighborListFormat} == {
        f.name: f.value for f in jax_md_partition.NeighborListFormat
    }
    for name in ("Dense", "Sparse", "OrderedSparse"):
        assert getattr(_partition, name).value == getattr(jax_md_partition, name).value


def test_error_update_and_messages(jax_md_partition):
    """Every code set by every bit, with and without its predicate: the same codes, messages and
    overflow flags as jax-md's PartitionError."""
    for code in range(16):
        for bit in jax_md_partition.PEC:
            for pred in (False, True):
                ours = _partition.PartitionError(jnp.uint8(code)).update(bit, jnp.asarray(pred))
                theirs = jax_md_partition.PartitionError(jnp.uint8(code)).update(bit, jnp.asarray(pred))
                assert ours.code.dtype == theirs.code.dtype == jnp.uint8
                assert int(ours.code) == int(theirs.code)
                if int(ours.code) < 16:
                    assert str(ours) == str(theirs)


GRID = neighbors.Grid(
    origin=np.array([-0.02, -0.02, -0.05]), size=np.array([0.04, 0.03, 0.1]), cutoff=0.004, skin=0.001
)


@pytest.fixture(scope="module")
def listed():
    """(positions relative to the grid, jaxchute's list on them): 300 particles, ~600 pairs."""
    rng = np.random.default_rng(5)
    position = rng.random((300, 3)) * GRID.size * 0.5
    fn = neighbors.neighbor_fn(GRID)
    return position, neighbors.allocate(fn, GRID, jnp.asarray(position) + GRID.origin, 2000, 200)


def _to_jax_md(nbrs, jax_md_partition):
    values = {f.name: getattr(nbrs, f.name) for f in dataclasses.fields(nbrs)}
    values["error"] = jax_md_partition.PartitionError(nbrs.error.code)
    values["format"] = jax_md_partition.NeighborListFormat(nbrs.format.value)
    return jax_md_partition.NeighborList(**values)


def test_a_list_converts_with_the_same_pytree(jax_md_partition, listed):
    _, nbrs = listed
    theirs = _to_jax_md(nbrs, jax_md_partition)
    ours_leaves, ours_tree = jax.tree_util.tree_flatten(nbrs)
    their_leaves, their_tree = jax.tree_util.tree_flatten(theirs)
    assert ours_tree.num_leaves == their_tree.num_leaves == 3
    for a, b in zip(ours_leaves, their_leaves):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    # the static fields (sizes, format, update function) are the pytree's structure in both
    assert [f.name for f in dataclasses.fields(nbrs) if f.metadata.get("static")] == [
        "cell_list_capacity",
        "max_occupancy",
        "format",
        "cell_size",
        "cell_list_fn",
        "update_fn",
    ]
    assert int(nbrs.did_buffer_overflow) == int(theirs.did_buffer_overflow) == 0
    # jax-md's update method calls jaxchute's update function: the same list again
    again = theirs.update(nbrs.reference_position)
    assert np.array_equal(again.idx, nbrs.idx)


# jax-md 0.2.29's own list build scatters int64 into int32 under float64 mode (its FutureWarning)
@pytest.mark.filterwarnings("ignore:scatter inputs have incompatible types:FutureWarning")
def test_jax_md_reads_the_list_as_its_own(jax_md_partition, listed):
    """jax-md's own OrderedSparse list of the same positions and cutoff (no cell list, no skin)
    holds the same ordered pairs (i < j); jax-md's mask and jraph conversion count them."""
    from jax_md import space

    position, nbrs = listed
    displacement, _ = space.free()
    fn = jax_md_partition.neighbor_list(
        displacement,
        GRID.size,
        GRID.cutoff,
        dr_threshold=0.0,
        format=jax_md_partition.OrderedSparse,
        disable_cell_list=True,
    )
    reference = fn.allocate(jnp.asarray(position))
    n = len(position)

    def pairs(idx):
        return {(int(i), int(j)) for i, j in np.asarray(idx).T if i < n}

    ours = pairs(nbrs.idx)
    assert len(ours) > 300
    assert ours == pairs(reference.idx)
    assert all(i < j for i, j in ours)
    theirs = _to_jax_md(nbrs, jax_md_partition)
    assert int(jax_md_partition.neighbor_list_mask(theirs).sum()) == len(ours)
    assert int(jax_md_partition.to_jraph(theirs).n_edge[0]) == len(ours)


def test_dataclass_matches_jax_md(jax_md_partition):
    """The pytree dataclass decorator: a State's leaves and structure as with jax-md's decorator,
    frozen, and `set` replaces fields."""
    from jax_md import dataclasses as jax_md_dataclasses

    fields = {f.name: f.type for f in dataclasses.fields(State)}
    Theirs = jax_md_dataclasses.dataclass(type("State", (), {"__annotations__": fields}))
    values = {name: jnp.full((2,), float(k)) for k, name in enumerate(fields)}
    ours, theirs = State(**values), Theirs(**values)
    assert jax.tree_util.tree_structure(ours).num_leaves == jax.tree_util.tree_structure(theirs).num_leaves
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(theirs)):
        assert np.array_equal(a, b)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ours.step = 1
    assert ours.set(step=7).step == 7 and theirs.set(step=7).step == 7
