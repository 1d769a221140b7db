"""Shared test setup: a persistent XLA compilation cache, since compiling an MJX scene step on a
2-core CPU takes tens of seconds and every test module would otherwise pay it again."""

import os
from pathlib import Path

import jax

_CACHE = os.environ.get("RFTF_JAX_CACHE", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
