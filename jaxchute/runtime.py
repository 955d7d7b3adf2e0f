"""Process-wide JAX settings, made by the command line or by an explicit `configure()`:
importing jaxchute changes none of them."""

from __future__ import annotations

import os
from pathlib import Path

import jax


def default_cache_dir() -> str:
    """$JAXCHUTE_CACHE_DIR (empty: no cache), else ~/.cache/jaxchute/xla."""
    return os.environ.get("JAXCHUTE_CACHE_DIR", str(Path.home() / ".cache" / "jaxchute" / "xla"))


def configure(x64: bool = True, cache_dir: str | None = None) -> None:
    """Switch on 64-bit JAX (float64 runs need it; float32 arrays stay float32) and keep
    compiled programs on disk in `cache_dir` (default `default_cache_dir()`; "" turns it off;
    a cache set through JAX's own JAX_COMPILATION_CACHE_DIR is kept)."""
    jax.config.update("jax_enable_x64", bool(x64))
    folder = default_cache_dir() if cache_dir is None else cache_dir
    if folder and not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", folder)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
