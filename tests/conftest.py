"""Test session set-up, as the command line sets it: 64-bit JAX (the physics and gradient checks
run in float64), the compilation cache, and reproducible mode, in which a case gives the same
bits however it is run (runtime.configure): the tests of runs, sweeps and forward mode compare
bit for bit. Subprocesses inherit it through JAXCHUTE_REPRODUCIBLE. The host stays one XLA
device (`cpu_devices=1`), as the suite was sized; the tests that shard over several CPU devices
set XLA_FLAGS in a subprocess of their own.

`python -m pytest -q` runs the everyday suite; `python -m pytest -q --full` adds the tests marked
`slow`; CI runs `python -m pytest -q --full -n auto`, one pytest-xdist worker per core, each
taking whole test files (pyproject's `--dist loadfile`), each its own process with one XLA device.
"""

import pytest

import jaxchute

jaxchute.configure(reproducible=True, cpu_devices=1)


def pytest_addoption(parser):
    parser.addoption("--full", action="store_true", help="also run the tests marked slow (what CI runs)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--full"):
        return
    skip = pytest.mark.skip(reason="slow: run with --full")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
