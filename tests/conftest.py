"""Shared test setup: a persistent XLA compilation cache, since compiling an MJX scene step on a
2-core CPU takes tens of seconds and every test module would otherwise pay it again; and MuJoCo's
rendering through EGL, the headless OpenGL (set before mujoco is imported; the render test skips
where there is none)."""

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402

_CACHE = os.environ.get("RFTF_JAX_CACHE", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
