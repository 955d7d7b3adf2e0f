"""jaxchute._jaxmd: jax-md's partition and dataclasses without jax_md/__init__.py, the same
classes as a normal `import jax_md` gives, in either order. Fresh subprocesses: the point is
what a process has imported."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _python(code):
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    return p.stdout.split()


def test_light_import_first_then_jax_md():
    out = _python(
        "import sys\n"
        "from jaxchute._jaxmd import partition, dataclasses\n"
        "heavy = ('jax_md.rigid_body', 'jax_md.nn', 'jax_md.energy', 'flax', 'e3nn_jax')\n"
        "print(sum(m in sys.modules for m in heavy))\n"
        "import jax_md\n"
        "from jax_md import partition as p2\n"
        "print(p2.NeighborList is partition.NeighborList,\n"
        "      jax_md.partition.NeighborListFns is partition.NeighborListFns,\n"
        "      jax_md.dataclasses.dataclass is dataclasses.dataclass,\n"
        "      partition.OrderedSparse is p2.NeighborListFormat.OrderedSparse)\n"
        "print(callable(jax_md.space.free), 'jax_md.energy' in sys.modules)\n"
    )
    assert out == ["0", "True", "True", "True", "True", "True", "False"]


@pytest.mark.slow
def test_jax_md_first_then_light_import():
    out = _python(
        "import jax_md\n"
        "from jaxchute import _jaxmd\n"
        "print(_jaxmd.partition is jax_md.partition,\n"
        "      _jaxmd.partition.NeighborList is jax_md.partition.NeighborList,\n"
        "      _jaxmd.partition.PartitionError is jax_md.partition.PartitionError,\n"
        "      _jaxmd.dataclasses is jax_md.dataclasses)\n"
    )
    assert out == ["True"] * 4


def test_submodules_on_demand():
    out = _python(
        "from jaxchute._jaxmd import partition\n"
        "import jax_md\n"
        "print(jax_md.energy.__name__)\n"
        "try:\n"
        "    jax_md.no_such_module\n"
        "except AttributeError:\n"
        "    print('AttributeError')\n"
    )
    assert out == ["jax_md.energy", "AttributeError"]
