"""jaxchute's neighbour lists as jax-md's own values: their classes and error codes are
jax_md.partition's, jax-md's functions read them, and they hold the pairs that jax-md's own
OrderedSparse list holds on the same positions (open and periodic boxes). And what a process
imports: jax_md.partition alone for a run (jaxchute/_jaxmd.py), nothing of jax-md for the CLI's
commands that run no simulation. Fresh subprocesses where the point is what a process imported."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_md import partition, space

from jaxchute import neighbors

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("jax_md.energy", "jax_md.rigid_body", "jax_md.nn", "flax", "e3nn_jax", "pymatgen")

OPEN = neighbors.Grid(
    origin=np.array([-0.02, -0.02, -0.05]), size=np.array([0.04, 0.03, 0.1]), cutoff=0.004, skin=0.001
)
# the periodic chute's layout: x and z periodic, y (the depth above the base) open
PERIODIC = neighbors.Grid(
    origin=np.zeros(3), size=np.array([0.02, 0.015, 0.03]), cutoff=0.003, skin=0.0005, periodic=(True, False, True)
)


def _python(code, cwd=ROOT):
    """The stdout words of `code` run in a fresh Python with this source tree first on its path."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, env=env, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    return p.stdout.split()


def _positions(grid, n, seed):
    """n random positions (m) relative to the grid's origin, inside its box."""
    return np.random.default_rng(seed).random((n, 3)) * grid.size


def _jaxchute_list(grid, position, max_pairs=4000, row_capacity=40):
    fn = neighbors.neighbor_fn(grid)
    return fn, neighbors.allocate(fn, grid, jnp.asarray(position) + grid.origin, max_pairs, row_capacity)


def _pairs(idx, n):
    return {(int(i), int(j)) for i, j in np.asarray(idx).T if i < n}


def test_lists_are_jax_md_values():
    """The list, its error and its functions are jax_md.partition's classes; the format is its
    OrderedSparse; jax-md's update method rebuilds it with jaxchute's builder."""
    position = _positions(OPEN, 300, 5)
    fn, nbrs = _jaxchute_list(OPEN, position)
    assert isinstance(fn, partition.NeighborListFns)
    assert type(nbrs) is partition.NeighborList and type(nbrs.error) is partition.PartitionError
    assert nbrs.format is partition.OrderedSparse
    assert nbrs.error.code.dtype == jnp.uint8 and int(nbrs.error.code) == partition.PEC.NONE
    assert len(jax.tree_util.tree_leaves(nbrs)) == 3  # idx, reference_position, error code
    again = nbrs.update(nbrs.reference_position)
    assert np.array_equal(again.idx, nbrs.idx)


def test_overflow_codes_are_jax_md_codes():
    """Too little room for the pairs, or for the particles of a row of cells: jax-md's
    NEIGHBOR_LIST_OVERFLOW and CELL_LIST_OVERFLOW bits, which its own properties and messages read."""
    position = _positions(OPEN, 300, 5)
    _, full = _jaxchute_list(OPEN, position)
    entries = int(np.sum(np.asarray(full.idx[0]) < len(position)))
    _, short = _jaxchute_list(OPEN, position, max_pairs=entries - 1)
    assert int(short.error.code) == partition.PEC.NEIGHBOR_LIST_OVERFLOW
    assert int(short.did_buffer_overflow) and str(short.error) == "Partition Error: Neighbor list buffer overflow."
    _, narrow = _jaxchute_list(OPEN, position, row_capacity=3)
    assert int(narrow.error.code) == partition.PEC.CELL_LIST_OVERFLOW
    assert int(narrow.did_buffer_overflow) and str(narrow.error).startswith(
        "Partition Error: Cell list buffer overflow"
    )


# jax-md 0.2.29's own list build scatters int64 into int32 under float64 mode (its FutureWarning)
@pytest.mark.filterwarnings("ignore:scatter inputs have incompatible types:FutureWarning")
@pytest.mark.parametrize("grid", [OPEN, PERIODIC], ids=["open", "periodic-xz"])
def test_same_pairs_as_jax_md(grid):
    """jaxchute's builder and jax-md's `partition.neighbor_list` (OrderedSparse, no skin, its
    all-pairs build) list the same pairs of a random configuration, each once as (i < j), before
    and after the particles move. The periodic box's displacement is jax-md's `space.periodic`
    with a side along y three times the box's, so that y does not wrap."""
    position = _positions(grid, 600, 11)
    if any(grid.periodic):
        side = np.where(grid.periodic, grid.size, 3 * grid.size)
        displacement, _ = space.periodic(jnp.asarray(side))
    else:
        displacement, _ = space.free()
    theirs_fn = partition.neighbor_list(
        displacement, grid.size, grid.cutoff, dr_threshold=0.0, format=partition.OrderedSparse, disable_cell_list=True
    )
    fn, ours = _jaxchute_list(grid, position)
    theirs = theirs_fn.allocate(jnp.asarray(position))
    n = len(position)
    assert len(_pairs(ours.idx, n)) > 300
    assert _pairs(ours.idx, n) == _pairs(theirs.idx, n)
    assert all(i < j for i, j in _pairs(ours.idx, n))
    # jax-md's own functions read jaxchute's list: its mask and its jraph graph count the pairs
    assert int(partition.neighbor_list_mask(ours).sum()) == len(_pairs(ours.idx, n))
    assert int(partition.to_jraph(ours).n_edge[0]) == len(_pairs(ours.idx, n))
    # moved (and, along periodic axes, wrapped back into the box): both rebuilt lists agree again
    moved = position + np.random.default_rng(12).normal(size=position.shape) * grid.skin
    moved = np.where(grid.periodic, np.mod(moved, grid.size), np.clip(moved, 0, grid.size * (1 - 1e-9)))
    ours, theirs = fn.update(jnp.asarray(moved), ours), theirs_fn.update(jnp.asarray(moved), theirs)
    assert _pairs(ours.idx, n) == _pairs(theirs.idx, n)


def test_a_run_imports_jax_md_partition_alone_the_same_classes_in_either_order():
    """jaxchute's list modules import jax_md.partition without jax-md's package __init__ (no
    energies, rigid bodies, neural networks); a later `import jax_md` gives the same classes, and
    its other modules on first use. Imported the other way round, jaxchute uses jax-md's modules."""
    light_first = _python(
        "import sys\n"
        "from jaxchute import neighbors\n"
        "from jaxchute._jaxmd import partition\n"
        f"print(sum(m in sys.modules for m in {HEAVY!r}))\n"
        "import jax_md\n"
        "from jax_md import partition as theirs\n"
        "print(theirs is partition, jax_md.partition.NeighborList is partition.NeighborList,\n"
        "      partition.OrderedSparse is theirs.NeighborListFormat.OrderedSparse)\n"
        "print(jax_md.energy.__name__, callable(jax_md.space.free))\n"
        "try:\n"
        "    jax_md.no_such_module\n"
        "except AttributeError:\n"
        "    print('AttributeError')\n"
    )
    assert light_first == ["0", "True", "True", "True", "jax_md.energy", "True", "AttributeError"]
    jax_md_first = _python(
        "import jax_md\n"
        "from jaxchute import _jaxmd\n"
        "print(_jaxmd.partition is jax_md.partition,\n"
        "      _jaxmd.partition.PartitionError is jax_md.partition.PartitionError)\n"
    )
    assert jax_md_first == ["True", "True"]


def test_commands_without_a_simulation_do_not_import_jax_md(tmp_path):
    """--help, a config error, plot, export-liggghts and export-lammps (whose periodic start
    uses jax and the state's pytrees) run without importing any of jax-md."""
    deck, lammps, periodic = tmp_path / "deck", tmp_path / "lammps", ROOT / "configs" / "periodic.toml"
    out = _python(
        "import contextlib, io, sys\n"
        "from jaxchute.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try:\n"
        "        main(['--help'])\n"
        "    except SystemExit:\n"
        "        pass\n"
        "    codes = [main(['run', '--set', 'chute.angle_deg=abc']), main(['plot', 'missing.h5']),\n"
        f"             main(['export-liggghts', '--out', {str(deck)!r}]),\n"
        f"             main(['export-lammps', {str(periodic)!r}, '--out', {str(lammps)!r}])]\n"
        "print(*codes, 'jax' in sys.modules, sorted(m for m in sys.modules if m.split('.')[0] == 'jax_md'))\n",
        cwd=tmp_path,
    )
    assert out == ["2", "2", "0", "0", "True", "[]"]
    assert any(deck.iterdir()) and any(lammps.iterdir())
