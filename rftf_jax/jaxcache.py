"""JAX's persistent compilation cache for the command-line tools.

Compiling an MJX scene step takes tens of seconds on a GPU and minutes on a 2-core CPU; with the cache a
rerun (or a second fine-tuning run whose program is the same) loads the compiled program instead.
`RFTF_JAX_CACHE` chooses the directory (default ~/.cache/rftf_jax/xla); set it to an empty string to
turn the cache off.
"""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT = Path.home() / ".cache" / "rftf_jax" / "xla"


def enable(path: str | os.PathLike | None = None) -> str | None:
    """Turns the cache on (idempotent); returns its directory, or None when disabled."""
    import jax

    where = os.environ.get("RFTF_JAX_CACHE", str(DEFAULT)) if path is None else str(path)
    if not where:
        return None
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return where
