"""Bit-for-bit repeatable runs on a GPU (`train.py --deterministic`, `eval.py --deterministic`).

MJX's physics on a GPU does not repeat by default. The likely source: XLA's GPU scatter-adds use atomics,
whose order of floating-point additions varies from call to call, and a contact-rich scene amplifies the
last bit (not isolated here; the flag also fixes the choice of autotuned kernels).
Measured on one NVIDIA H200 (session 39, `bench/determinism.py`, 4096 envs x 100 control steps of
random actions): the same compiled rollout called three times on the same inputs differed in 4,085 of
4,096 envs; with XLA's `--xla_gpu_deterministic_ops=true` the three calls, and two processes compiling
on their own, gave the same bits, at 23% less env throughput (71,170 -> 54,878 env steps/s) and 20%
less for the fine-tuning iteration (65,199 -> 52,051 at 4096 x 25). The CPU repeats either way.

Repeatable is not yet shown to be right: the flag makes XLA rewrite scatters into a deterministic form
(its ScatterDeterminismExpander), which in 2025 gave wrong results for some scatters (jax-ml/jax#27796,
fixed in openxla/xla#31063, #31746 and #34870 in late 2025). This project has not yet compared a
run under the flag with the default one by its outcomes (the scripted expert's table under the flag is
the check: `XLA_FLAGS=--xla_gpu_deterministic_ops=true bash scripts/gpu_solver.sh`), so the flag is
off by default and its results should be read with that in mind.

The flag must reach XLA before JAX starts a backend, so `request()` goes first in a command-line tool;
processes it starts (the pipeline's workers) inherit it through the environment.
"""

from __future__ import annotations

import os

FLAG = "--xla_gpu_deterministic_ops=true"


def request() -> None:
    """Adds FLAG to XLA_FLAGS (idempotent). Raises RuntimeError when a JAX backend already runs."""
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG in flags.split():
        return
    try:  # a private helper of JAX's; where a version lacks it, the caller's order is trusted
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:
        backends_are_initialized = lambda: False  # noqa: E731

    if backends_are_initialized():
        raise RuntimeError("deterministic ops must be requested before JAX starts a backend")
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()


def requested() -> bool:
    """Whether this process's XLA_FLAGS ask for deterministic GPU ops."""
    return FLAG in os.environ.get("XLA_FLAGS", "").split()
