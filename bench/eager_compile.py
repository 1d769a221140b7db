"""What one eager small program costs on this device: `jnp.asarray` of host arrays (since jax 0.10 a
trivial 'stage' program compiled per shape and dtype) against `jax.device_put` (no program), and an
eager cast, each over --shapes distinct shapes, in a fresh process with the compilation cache off.

    python bench/eager_compile.py [--shapes 20] [--out docs/cpu/eager_compile.json]

Session 41: this CPU 11-21 ms a `jnp.asarray` (0.1 ms a `device_put`); one NVIDIA H100 34.8 ms
(0.4 ms), an eager bfloat16 cast 68.3 ms.
"""

from __future__ import annotations

import argparse
import time

import benchlib  # noqa: F401  (puts the repo root on sys.path)
import jax
import jax.numpy as jnp
import numpy as np

WAYS = {
    "jnp.asarray": jnp.asarray,
    "jax.device_put": jax.device_put,
    "device_put + astype(bfloat16)": lambda x: jax.device_put(x).astype(jnp.bfloat16),
}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shapes", type=int, default=20)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    jax.block_until_ready(jax.device_put(np.ones(3, np.float32)))  # backend start, not timed
    rows = []
    for i, (name, fn) in enumerate(WAYS.items()):
        before = benchlib.compile_snapshot()
        t0 = time.perf_counter()
        for j in range(args.shapes):  # shapes no other way used, so every one is new
            jax.block_until_ready(fn(np.ones((1000 * (i + 1) + j, 3), np.float32)))
        dt = time.perf_counter() - t0
        events = benchlib.compile_delta(before)
        rows.append(
            {
                "way": name,
                "shapes": args.shapes,
                "total_s": round(dt, 4),
                "ms_each": round(1000 * dt / args.shapes, 2),
                "backend_compiles": events["backend_compiles"],
            }
        )
        print(
            f"{name:30s} {args.shapes} shapes: {dt:7.3f} s, {events['backend_compiles']} compiles, "
            f"{1000 * dt / args.shapes:6.1f} ms each",
            flush=True,
        )
    result = {"benchmark": "eager_compile", "meta": benchlib.meta(), "rows": rows}
    if args.out:
        benchlib.write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
