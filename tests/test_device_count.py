"""Reproducible mode holds on any device count (issue 30, part 3): a sweep sharded over 2 CPU
devices, two cases on each, gives its cases the bits of their single runs. Before
jaxchute/per_device.py the partitioned program rounded two divisions otherwise and
configs/small.toml's 30-degree case left its single run at t = 0.056 s (series/velocity_mean,
then every particle). A subprocess of its own: the suite's process has one XLA device."""

import json
import os
import subprocess
import sys

import pytest
from cases import SMALL

SCRIPT = """
import json, sys
import jaxchute
jaxchute.configure(reproducible=True, cpu_devices=2)
import jax
import numpy as np
from jaxchute.config import load_config
from jaxchute.engine import simulate
from jaxchute.sweep import run_cases
assert len(jax.devices()) == 2, jax.devices()
cfg = load_config(sys.argv[1], ["run.t_end=0.065"])
batch = run_cases(cfg, [(30.0, 0), (45.0, 0), (30.0, 1), (45.0, 1)])  # 4 slots, 2 on each device
single = simulate(cfg, angle_deg=30.0, seed=0)
r = batch[0]
# a chunk compiled ahead (Programs.compile_ahead) gives what the called one gives, as sharded
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from jaxchute.per_device import PerDevice
mesh = Mesh(np.array(jax.devices()), ("cases",))
toy = PerDevice(lambda n, x, y: (x * n + y, (x / y)[None]), mesh, (P("cases"), P(None, "cases")))
x, y = (jax.device_put(np.arange(8.0).reshape(4, 2) + k, NamedSharding(mesh, P("cases"))) for k in (1, 3))
like = jax.ShapeDtypeStruct(y.shape, y.dtype, sharding=y.sharding)
ahead, called = toy.lower(np.int32(3), x, like).compile()(np.int32(3), x, y), toy(np.int32(3), x, y)
toy_ok = all(np.array_equal(a, b) and a.sharding == b.sharding for a, b in zip(ahead, called))
toy_ok &= np.array_equal(called[0], np.asarray(x) * 3 + np.asarray(y)) and called[1].shape == (1, 4, 2)
fields = {"exit_time": (r.exit_time, single.exit_time)}
fields.update({"series/" + k: (np.asarray(r.series[k]), np.asarray(single.series[k])) for k in single.series})
print("JSON" + json.dumps({
    "differ": [k for k, (a, b) in fields.items() if not np.array_equal(a, b, equal_nan=True)],
    "n_in_chute": int(np.max(single.series["n_in_chute"])),
    "n_devices": r.extra_attrs["sweep_n_devices"],
    "n_slots": r.extra_attrs["sweep_n_slots"],
    "compiled_ahead": bool(toy_ok),
}))
"""


@pytest.mark.slow
def test_a_sweep_on_two_devices_equals_the_single_run_to_the_bit():
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXCHUTE_REPRODUCIBLE="1")
    env.pop("JAXCHUTE_CPU_DEVICES", None)
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(SMALL)], env=env, capture_output=True, text=True, timeout=900
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(next(x for x in proc.stdout.splitlines() if x.startswith("JSON"))[4:])
    assert (out["n_devices"], out["n_slots"]) == (2, 4)
    assert out["n_in_chute"] == 150  # past t = 0.056 s, where the partitioned program left the single run
    assert out["differ"] == []
    assert out["compiled_ahead"]
