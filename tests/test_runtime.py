"""jaxchute.runtime.configure(): x64, the compilation cache keyed to the machine, and no false
'Target machine feature +prefer-no-scatter' errors when programs load from the cache.

Each case runs in a fresh subprocess: the settings are process-wide and XLA reads its log level
when jaxlib loads."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import sys
from jaxchute import runtime
folder = runtime.configure(cache_dir=sys.argv[1])
import jax, jax.numpy as jnp
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # cache even this tiny program
hits = []
jax.monitoring.register_event_listener(
    lambda event, **kw: hits.append(event) if event == "/jax/compilation_cache/cache_hits" else None)

@jax.jit
def f(x):
    return jnp.cumsum(jnp.sin(x) * x[::-1]) + x.sum()

x = jnp.arange(64, dtype=jnp.float64)
print("dtype", f(x).dtype, "hits", len(hits), "folder", folder)
"""

ALARM = "Target machine feature"  # cpu_aot_loader.cc's message


def _run(cache, **env):
    environ = {
        k: v
        for k, v in os.environ.items()
        if k not in ("TF_CPP_MIN_LOG_LEVEL", "JAX_COMPILATION_CACHE_DIR", "JAXCHUTE_CACHE_DIR")
    }
    environ.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT) + os.pathsep + environ.get("PYTHONPATH", ""), **env)
    p = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(cache)], capture_output=True, text=True, env=environ, cwd=ROOT, timeout=300
    )
    assert p.returncode == 0, p.stdout + p.stderr
    words = p.stdout.split()
    return {"dtype": words[1], "hits": int(words[3]), "folder": words[5], "stderr": p.stderr}


def test_cache_loads_without_false_alarm(tmp_path):
    cold = _run(tmp_path)
    assert cold["dtype"] == "float64"  # x64 on
    assert cold["hits"] == 0 and Path(cold["folder"]).parent == tmp_path
    assert any(Path(cold["folder"]).iterdir()), "nothing was written to the cache"
    warm = _run(tmp_path)
    assert warm["hits"] >= 1, "the second process did not load from the cache"
    assert warm["folder"] == cold["folder"]
    assert ALARM not in warm["stderr"], warm["stderr"][:3000]
    # the same load with XLA's C++ log lines on (a user's TF_CPP_MIN_LOG_LEVEL is kept): on a
    # machine whose compiler records +prefer-no-gather/scatter this prints the alarm, which is what
    # configure() hides above; elsewhere there is nothing to hide
    loud = _run(tmp_path, TF_CPP_MIN_LOG_LEVEL="0")
    assert loud["hits"] >= 1
    if ALARM in loud["stderr"]:
        assert "prefer-no-" in loud["stderr"]


def test_no_cache_and_machine_key():
    from jaxchute import runtime

    key = runtime.machine_key()
    assert key == runtime.machine_key() and key.count("-") >= 1 and "/" not in key
    p = subprocess.run(
        [
            sys.executable,
            "-c",
            "from jaxchute import runtime; import os; "
            "print(runtime.configure(cache_dir=None), os.environ.get('TF_CPP_MIN_LOG_LEVEL'))",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
        env={**{k: v for k, v in os.environ.items() if k != "TF_CPP_MIN_LOG_LEVEL"}, "PYTHONPATH": str(ROOT)},
    )
    assert p.returncode == 0, p.stderr
    folder, level = p.stdout.split()
    assert folder == "None" and level != runtime.QUIET_XLA_LOG_LEVEL  # no cache: XLA's log level left to jax


DEVICES = r"""
import sys
from jaxchute import runtime
runtime.configure(cache_dir=None)
import jax
print("devices", len(jax.devices()), jax.devices()[0].platform)
"""


def _devices(**env):
    environ = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXCHUTE_CPU_DEVICES")}
    environ.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT) + os.pathsep + environ.get("PYTHONPATH", ""), **env)
    return subprocess.run(
        [sys.executable, "-c", DEVICES], capture_output=True, text=True, env=environ, cwd=ROOT, timeout=300
    )


def test_the_cpu_is_split_into_devices_one_per_core_by_default():
    p = _devices()
    assert p.returncode == 0, p.stderr
    assert p.stdout.split()[1] == str(len(os.sched_getaffinity(0)))
    p = _devices(JAXCHUTE_CPU_DEVICES="3")
    assert p.stdout.split()[1:] == ["3", "cpu"], p.stderr
    # a count the user gave XLA is kept
    p = _devices(JAXCHUTE_CPU_DEVICES="3", XLA_FLAGS="--xla_force_host_platform_device_count=2")
    assert p.stdout.split()[1] == "2", p.stderr


def test_a_bad_device_count_is_named():
    p = _devices(JAXCHUTE_CPU_DEVICES="two")
    assert p.returncode != 0
    assert "JAXCHUTE_CPU_DEVICES = 'two'" in p.stderr and "from 1 to 256" in p.stderr
