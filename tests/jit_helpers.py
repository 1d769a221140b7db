"""Test helpers shared by the math tests."""

import functools

import jax
import numpy as np


def jit_numpy(fun, **kwargs):
    """jax.jit whose concrete outputs come back as numpy arrays.

    Jitting once per shape and checking results in numpy keeps these tests fast: eager jax ops
    in the tests would each compile on first use.
    """
    jitted = jax.jit(fun, **kwargs)

    @functools.wraps(fun)
    def call(*args, **kw):
        out = jitted(*args, **kw)
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(out)):
            return out  # called under a transformation (grad, vmap, jit)
        return jax.tree.map(np.asarray, out)

    return call
