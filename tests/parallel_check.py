"""The comparison behind tests/test_parallel.py, run in fresh processes (the device count is fixed when
JAX starts, and the rest of the suite runs on one device).

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/parallel_check.py devices OUT.npz
        one process, 4 CPU devices: the compiled fine-tuning iteration with no mesh, on a 1-device
        mesh and on a 4-device mesh, each from the same state and seed with the same global batch.
    RFTF_COORDINATOR=host:port RFTF_NUM_PROCESSES=2 RFTF_PROCESS_ID=i \\
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/parallel_check.py hosts OUT.npz
        process i of a multi-process run (CPU collectives over gloo): no mesh, then a mesh over the
        devices of all processes. Process 0 writes OUT.

Writes the final params, every iteration's metrics and timings as "<run>/<name>" entries of OUT.
"""

import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

_CACHE = os.environ.get("RFTF_JAX_CACHE", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

from rftf_jax import finetune, models, parallel  # noqa: E402

MCFG = models.ModelConfig.tiny()
# lr 1e-3: the policy moves ~1e-2 in 2 iterations, far more than the float noise between device counts
# (a larger lr makes the comparison chaotic: Adam's first steps are ~lr * sign(g)).
CFG = finetune.FinetuneConfig(num_envs=4, horizon=4, lr=1e-3, epochs=2, minibatches=2)
ITERATIONS = 2


def run(env, mesh):
    """ITERATIONS compiled iterations (with the KL adaptation between them) from a fixed seed."""
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    policy = models.init_policy(k1, MCFG)
    value = models.init_value_from_policy(k2, policy, MCFG)
    out = {f"init{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(policy))}
    state = parallel.replicate(finetune.init_state(CFG, policy, value, k3), mesh)
    step = finetune.make_train_iteration(env, CFG, MCFG, [3], mesh=mesh)
    t0 = time.perf_counter()
    for it in range(ITERATIONS):
        t_it = time.perf_counter()
        state, metrics = step(state)
        metrics = finetune.scalars(metrics)  # waits for the iteration
        out[f"seconds{it}"] = time.perf_counter() - t_it
        out |= {f"metric{it}/{k}": v for k, v in metrics.items()}
        state = finetune.adapt_kl(state, metrics["kl"], CFG)
    out["seconds"] = time.perf_counter() - t0
    out |= {f"param{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state.params))}
    leaf = jax.tree.leaves(state.params)[0]
    out["devices"] = len(leaf.sharding.device_set)
    out["replicated"] = bool(leaf.sharding.is_fully_replicated)
    out["cache_size"] = step._cache_size()
    return out


def main(mode, path):
    from rftf_jax.envs import make_env

    if mode == "hosts":
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        parallel.initialize_distributed()
        runs = [("none", None), ("hosts", parallel.make_mesh())]
    else:
        assert jax.device_count() == 4, jax.devices()
        runs = [("none", None), ("mesh1", parallel.make_mesh(1)), ("mesh4", parallel.make_mesh(4))]
    env = make_env("D")
    result = {"impl": env.impl, "process_count": jax.process_count()}
    for name, mesh in runs:
        out = run(env, mesh)
        result |= {f"{name}/{k}": v for k, v in out.items()}
        print(
            f"{name}: {out['devices']} devices, {out['seconds']:.1f} s (first iteration compiles)", flush=True
        )
    if mode == "devices":  # the batch check, on a real 4-device mesh (raises before any tracing)
        try:
            finetune.make_train_iteration(env, finetune.FinetuneConfig(num_envs=6, horizon=4), MCFG, [3],
                                          mesh=parallel.make_mesh(4))  # fmt: skip
            result["divisibility_error"] = ""
        except ValueError as e:
            result["divisibility_error"] = str(e)
    if parallel.is_main_process():
        np.savez(path, **result)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
