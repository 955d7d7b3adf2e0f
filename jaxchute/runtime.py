"""Process-wide JAX settings of jaxchute, in one call: ``jaxchute.runtime.configure()``.

Importing jaxchute should change no global JAX setting; the command line (or a user, once, at the
top of a script) calls :func:`configure` instead. It

* switches on ``jax_enable_x64`` (``precision_x64``), so that ``run.precision = "float64"`` is
  available; float32 arrays stay float32;
* keeps compiled programs on disk (JAX's persistent compilation cache), so that a later process
  loads a chunk instead of compiling it again (on the project's 2-core CPU: 4.5 s to compile one
  chunk of the paper case, 0.9 s to load it; a run compiles one per subset size of the particles
  in play). The folder is ``cache_dir``, by default ``$JAXCHUTE_CACHE_DIR`` or
  ``~/.cache/jaxchute/xla`` (``JAXCHUTE_CACHE_DIR=""`` turns the cache off); a cache set through
  JAX's own ``JAX_COMPILATION_CACHE_DIR`` is kept as it is. Programs live in a subfolder named
  after the machine (:func:`machine_key`: CPU architecture, model and instruction-set flags), so a
  cache folder shared between machines of different kinds (a network home, a cluster of mixed
  nodes) never hands one machine code compiled for another;
* silences XLA:CPU's false alarm on every load from that cache (see below);
* splits the host's CPU into ``cpu_devices`` XLA devices (by default one per core this process
  may run on, or ``$JAXCHUTE_CPU_DEVICES``), so that a sweep shards its cases over every core
  (sweep.py) as it shards them over GPUs: XLA:CPU runs one program on one core, apart from the
  few large operations it splits over threads. It sets ``--xla_force_host_platform_device_count``,
  which only the CPU backend reads (a GPU's devices are unchanged), unless ``XLA_FLAGS`` already
  carry it. A single run takes the first device;
* with ``reproducible`` (or ``JAXCHUTE_REPRODUCIBLE=1``), makes a case give the same bits on a
  CPU however it is run: alone, in a sweep's batch of any size and position, sharded or not,
  or as the primal of a forward-mode run, on any number of devices (a sharded batch runs the
  single-device program on each device's slots: per_device.py). XLA:CPU contracts ``a * b + c`` into fused
  multiply-adds where its vectoriser chooses, and that choice follows the shapes of a
  program: a batch of two cases rounds differently from a single run, and chaos amplifies the
  last bit. ``--xla_cpu_max_isa=AVX`` leaves out the FMA instructions; with the canonical pair
  order (neighbors.py), closed-form waiting particles (state.py) and host-side gravity
  (model.case_inputs) nothing else depends on how a case is run; the chunk then vmaps every
  batch, a single run's too (chunk.make_chunk). It costs speed (docs/measurements.md), so it is
  off by default.

The false alarm. On x86 CPUs where LLVM prefers not to emit vector gathers and scatters (recent
Intel cores), XLA:CPU records the tuning attributes ``+prefer-no-gather`` and
``+prefer-no-scatter`` among the "features" of the machine a program was compiled for. When it
loads that program from the cache it checks each recorded feature against the host's
instruction-set features, which never list tuning attributes, so every load logs, at ERROR level
from ``cpu_aot_loader.cc``, about 1.9 KB of "Target machine feature +prefer-no-scatter is not
supported on the host machine ... This could lead to execution errors such as SIGILL", even on the
machine that wrote the cache (jax-ml/jax#38445, openxla/xla#44565). The two attributes only tell
LLVM's vectoriser to avoid gather/scatter instructions: they can make code avoid instructions,
never need one the host lacks. On the project's machine the compile-time list differs from the
host's in these two entries only, and the load goes ahead (a warm ``configs/small.toml`` run: 19 s
against 48 s cold). With the cache keyed to the machine (above), a load can only meet programs
compiled on a machine with the same instruction set, so the check has nothing left to catch.

The C++ side of XLA takes its log threshold from ``TF_CPP_MIN_LOG_LEVEL`` once, when jaxlib's
library is loaded, i.e. at the first ``import jax`` of the process: setting it later has no
effect. So while the cache is on and the user has not set ``TF_CPP_MIN_LOG_LEVEL`` themselves,
:func:`configure` sets it to 3 (C++ ERROR lines hidden, fatal ones kept) *before it imports jax*,
and warns if jax had already been imported. Call it first, before anything imports jax (the CLI:
first thing in ``main``). Errors that stop a computation still reach the user as Python exceptions;
``TF_CPP_MIN_LOG_LEVEL=0`` brings XLA's C++ log lines back.
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
import warnings
from pathlib import Path

__all__ = [
    "configure",
    "cache_folder",
    "default_cache_dir",
    "default_cpu_devices",
    "machine_key",
    "REPRODUCIBLE_XLA_FLAG",
]

REPRODUCIBLE_XLA_FLAG = "--xla_cpu_max_isa=AVX"  # no FMA instructions: see `reproducible` above
CPU_DEVICES_XLA_FLAG = "--xla_force_host_platform_device_count"

# XLA's C++ log threshold: 0 all, 1 no INFO, 2 no WARNING, 3 no ERROR (FATAL stays).
QUIET_XLA_LOG_LEVEL = "3"
MIN_COMPILE_TIME_S = 1.0  # programs that compile faster than this are not worth a file

_DEFAULT = object()  # configure(cache_dir=...) not given: $JAXCHUTE_CACHE_DIR or ~/.cache/...
_folder: str | None = None  # where configure() keeps compiled programs (None: no cache of its own)


def cache_folder() -> str | None:
    """The folder :func:`configure` keeps compiled programs in, and runs their lists' room
    (room.py); None before it is called, or with no cache of its own."""
    return _folder


def default_cache_dir() -> str | None:
    """$JAXCHUTE_CACHE_DIR (empty: no cache), else ~/.cache/jaxchute/xla."""
    folder = os.environ.get("JAXCHUTE_CACHE_DIR", str(Path.home() / ".cache" / "jaxchute" / "xla"))
    return folder or None


def check_cache_dir(folder: str | None, name: str = "JAXCHUTE_CACHE_DIR") -> None:
    """Refuse a cache folder that cannot be one (ValueError, one line naming `name` and it): a
    file at it or above it, or an existing folder this process cannot write in. None or "": no
    cache, nothing to check."""
    if not folder:
        return
    here = Path(folder).expanduser()
    while not here.exists() and here != here.parent:
        here = here.parent
    what = f"{name} = {folder!r}"
    if not here.is_dir():
        raise ValueError(f'{what}: {here} is a file; allowed: a directory (made if missing), or "" for no cache')
    if not os.access(here, os.W_OK | os.X_OK):
        raise ValueError(f'{what}: cannot write in {here}; allowed: a writable directory, or "" for no cache')


MAX_CPU_DEVICES = 256  # XLA devices of one host CPU; XLA makes each at start (100000: 19 GB, minutes)


def default_cpu_devices() -> int:
    """$JAXCHUTE_CPU_DEVICES (1 to MAX_CPU_DEVICES; ValueError otherwise), else the number of
    cores this process may run on."""
    text = os.environ.get("JAXCHUTE_CPU_DEVICES", "")
    if text:
        if not text.isascii() or not text.isdigit() or not 1 <= int(text) <= MAX_CPU_DEVICES:
            raise ValueError(
                f"JAXCHUTE_CPU_DEVICES = {text!r}: allowed: a whole number of devices from 1 to {MAX_CPU_DEVICES}"
            )
        return int(text)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def machine_key() -> str:
    """A short name for the kind of machine compiled code is for: the architecture and a hash of
    the CPU model and its instruction-set flags (Linux: /proc/cpuinfo), e.g. ``x86_64-3f9c0a1b2c4d``."""
    arch = platform.machine() or "unknown"
    described = [arch, platform.processor()]
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            fields = {}
            for line in f:
                if not line.strip():
                    break  # the first processor is enough
                name, _, value = line.partition(":")
                fields[name.strip()] = value.strip()
        for name in ("vendor_id", "model name", "CPU implementer", "CPU part"):
            described.append(fields.get(name, ""))
        described.append(" ".join(sorted((fields.get("flags") or fields.get("Features") or "").split())))
    except OSError:  # not Linux: architecture and processor only
        pass
    return f"{arch}-{hashlib.sha256(chr(0).join(described).encode()).hexdigest()[:12]}"


def reproducible_mode() -> bool:
    """Whether this process runs in reproducible mode (XLA_FLAGS carry REPRODUCIBLE_XLA_FLAG)."""
    return REPRODUCIBLE_XLA_FLAG in os.environ.get("XLA_FLAGS", "")


def _reproducible_requested(reproducible: bool | None) -> bool:
    """`reproducible`, or where None $JAXCHUTE_REPRODUCIBLE: "1" on, "0" or unset off (ValueError
    for anything else: "false" or "no" must not turn it on)."""
    if reproducible is None:
        text = os.environ.get("JAXCHUTE_REPRODUCIBLE", "")
        if text not in ("", "0", "1"):
            raise ValueError(f'JAXCHUTE_REPRODUCIBLE = {text!r}: allowed: "1" (on), "0" or unset (off)')
        return text == "1"
    return bool(reproducible)


def configure(
    precision_x64: bool = True,
    cache_dir: str | None = _DEFAULT,  # type: ignore[assignment]
    reproducible: bool | None = None,
    cpu_devices: int | None = None,
) -> str | None:
    """Set jaxchute's process-wide JAX settings (see the module docstring); returns the folder
    compiled programs are kept in (None: no persistent cache, or JAX's own
    ``JAX_COMPILATION_CACHE_DIR``, left alone).

    precision_x64: switch on ``jax_enable_x64`` (float64 on request; float32 arrays stay float32).
    cache_dir: the cache's base folder (programs go to its subfolder :func:`machine_key`);
        None or "" turns the cache off; by default :func:`default_cache_dir`. A file there (or
        above it) is refused with a ValueError before jax starts (:func:`check_cache_dir`).
    reproducible: the same bits however a case is run, on a CPU (the module docstring);
        default: $JAXCHUTE_REPRODUCIBLE ("1": on).
    cpu_devices: XLA devices the host CPU is split into (default :func:`default_cpu_devices`);
        left as it is where ``XLA_FLAGS`` already set it.

    Call it before anything imports jax: XLA reads ``TF_CPP_MIN_LOG_LEVEL`` when jaxlib loads.
    Calling it again is harmless (JAX settings are simply set again)."""
    from_environment = cache_dir is _DEFAULT
    if from_environment:
        cache_dir = default_cache_dir()
    own_jax_cache = bool(os.environ.get("JAX_COMPILATION_CACHE_DIR"))
    if not own_jax_cache:
        check_cache_dir(cache_dir, "JAXCHUTE_CACHE_DIR" if from_environment else "cache_dir")
    cached = bool(cache_dir) or own_jax_cache
    if cached and "TF_CPP_MIN_LOG_LEVEL" not in os.environ:
        if "jaxlib" in sys.modules or "jax" in sys.modules:
            warnings.warn(
                "jaxchute.runtime.configure() was called after jax was imported: XLA's "
                "false 'Target machine feature +prefer-no-scatter' errors on loads from the "
                "compilation cache cannot be silenced any more (call configure() first)",
                RuntimeWarning,
                stacklevel=2,
            )
        else:
            os.environ["TF_CPP_MIN_LOG_LEVEL"] = QUIET_XLA_LOG_LEVEL

    if _reproducible_requested(reproducible) and REPRODUCIBLE_XLA_FLAG not in os.environ.get("XLA_FLAGS", ""):
        if "jaxlib" in sys.modules or "jax" in sys.modules:
            warnings.warn(
                "jaxchute.runtime.configure(reproducible=True) was called after jax was imported: "
                "XLA_FLAGS are read when jax starts (call configure() first)",
                RuntimeWarning,
                stacklevel=2,
            )
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + REPRODUCIBLE_XLA_FLAG).strip()
        os.environ["JAXCHUTE_REPRODUCIBLE"] = "1"  # processes started from this one do the same

    devices = default_cpu_devices() if cpu_devices is None else int(cpu_devices)
    if devices > 1 and CPU_DEVICES_XLA_FLAG not in os.environ.get("XLA_FLAGS", ""):
        if "jaxlib" in sys.modules or "jax" in sys.modules:
            if cpu_devices is not None:
                warnings.warn(
                    f"jaxchute.runtime.configure(cpu_devices={cpu_devices}) was called after jax was imported: "
                    "XLA_FLAGS are read when jax starts (call configure() first)",
                    RuntimeWarning,
                    stacklevel=2,
                )
        else:
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" {CPU_DEVICES_XLA_FLAG}={devices}").strip()

    import jax  # only now: the environment above must be set before jaxlib loads

    global _folder
    jax.config.update("jax_enable_x64", bool(precision_x64))
    if own_jax_cache or not cache_dir:
        _folder = None
        return None
    folder = _folder = str(Path(cache_dir).expanduser() / machine_key())
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return folder
