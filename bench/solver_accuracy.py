"""What capping MJX's constraint solver costs in accuracy: one `mjx.forward` from the same states with
each solver variant, its accelerations against the same solve run to convergence.

    python bench/solver_accuracy.py --batch 32 --variants 6:8: 6:4: 4:4: 6:2: --out F.json

MJX's JAX implementation runs every Newton iteration's line search for all `ls_iterations` steps (a
fixed-length scan, session 36), so halving them halves the line search's cost; whether the answer
changes is a question of the arithmetic MJX does (float32), not of what native MuJoCo (float64, early
exit) needs, so the reference is MJX itself with caps no state reaches (`--reference`, default
100:100:0, a tolerance of 0 running every iteration). The states: scene D's `env.reset` states (the
physics benchmark's), then `--control-steps` control steps of native MuJoCo with the arm driven at
random (`bench/solver_iters.py`'s drive), so the arm moves and the blocks rest on the table; grasps
are not among them. Per variant: the relative error of `qacc` per state, ||qacc - qacc_ref|| /
||qacc_ref|| (median, 95th percentile, max over the states), and the largest velocity error one
substep of that acceleration makes, max |qacc - qacc_ref| * timestep; and the batched forward's
best time on this machine (a CPU's times say what the caps cost relative to each other, not a GPU's
rate). Native MuJoCo's own solve of the same states (float64, its XML options) is listed beside them
as the arithmetic's scale.
A variant is "IT:LS:TOL"; an empty field keeps the XML's 6:8:1e-8.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time

import benchlib
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import physics
import solver_iters
from mujoco import mjx

from rftf_jax.envs import EnvConfig, make_env

SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def parse_variant(v: str) -> tuple[int | None, int | None, float | None]:
    """ "IT:LS:TOL" -> (iterations, ls_iterations, tolerance), None where the field is empty."""
    parts = v.split(":")
    if len(parts) != 3:
        raise ValueError(f"a solver variant is IT:LS:TOL (fields may be empty), got {v!r}")
    it, ls, tol = parts
    return (int(it) if it else None, int(ls) if ls else None, float(tol) if tol else None)


def with_options(m: mujoco.MjModel, variant: tuple) -> mujoco.MjModel:
    """A copy of `m` (MjModel's copy is a deep one) with the variant's solver options, set as the env
    sets them (`EnvConfig.solver_options`, which also refuses counts under 1 and a negative
    tolerance)."""
    return EnvConfig(**dict(zip(benchlib.SOLVER_FLAGS, variant, strict=True))).solver_options(copy.copy(m))


def batched_data(m: mujoco.MjModel, states: np.ndarray) -> mjx.Data:
    """[B] native states -> one batched mjx.Data (JAX implementation)."""
    d = mujoco.MjData(m)
    out = []
    for s in states:
        mujoco.mj_setState(m, d, s, SPEC)
        out.append(mjx.put_data(m, d, impl="jax"))
    return jax.tree.map(lambda *x: jnp.stack(x), *out)


def mjx_qacc(m: mujoco.MjModel, dx: mjx.Data, reps: int = 0) -> tuple[np.ndarray, float | None]:
    """([B, nv] accelerations of one batched `mjx.forward` with `m`'s solver options, the best of
    `reps` timed calls after the compiling one in seconds, None for none)."""
    mx = mjx.put_model(m, impl="jax")
    # the model a constant of the program, as in the env's step: passed as an argument, one forward of
    # 64 states took 156 s on the 2-core CPU (session 37), against 0.8 s for 16 states held constant
    fwd = jax.jit(jax.vmap(lambda d: mjx.forward(mx, d)))
    qacc = np.asarray(fwd(dx).qacc, np.float64)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(dx))
        times.append(time.perf_counter() - t0)
    return qacc, (min(times) if times else None)


def native_forward(m: mujoco.MjModel, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Native MuJoCo's `mj_forward` of each state: ([B, nv] accelerations, [B] contact counts)."""
    d = mujoco.MjData(m)
    qacc, ncon = np.empty((len(states), m.nv)), np.empty(len(states), np.int32)
    for i, s in enumerate(states):
        mujoco.mj_setState(m, d, s, SPEC)
        mujoco.mj_forward(m, d)
        qacc[i], ncon[i] = d.qacc, d.ncon
    return qacc, ncon


def errors(qacc: np.ndarray, ref: np.ndarray, dt: float) -> dict:
    rel = np.linalg.norm(qacc - ref, axis=1) / np.maximum(np.linalg.norm(ref, axis=1), 1e-9)
    return {
        "rel_err_median": float(np.median(rel)),
        "rel_err_p95": float(np.percentile(rel, 95)),
        "rel_err_max": float(rel.max()),
        "max_dqvel_per_substep": float(np.abs(qacc - ref).max() * dt),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--control-steps", type=int, default=3)
    p.add_argument("--variants", nargs="+", default=["6:8:", "6:4:", "4:4:", "6:2:"])
    p.add_argument("--reference", default="100:100:0")
    p.add_argument("--reps", type=int, default=3, help="timed calls per variant (the best is kept; 0: none)")
    p.add_argument(
        "--cold",
        action="store_true",
        help="no warm start (the previous qacc zeroed), as where contacts change abruptly",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    env = make_env("D", impl="jax")
    m = env.mj_model_for("D")
    try:  # every variant's model before the states are made: a bad one stops at once
        models = {v: with_options(m, parse_variant(v)) for v in args.variants}
        reference = with_options(m, parse_variant(args.reference))
    except ValueError as err:
        p.error(str(err))
    _, data = physics.initial_states(env, args.batch, args.seed)
    states = physics.native_states(m, data, SPEC)
    drive = solver_iters.make_random_drive(env)
    rng = np.random.default_rng(args.seed)
    _, states = solver_iters.run(m, states, drive, args.control_steps, env.n_substeps, rng)
    dx = batched_data(m, states)
    if args.cold:  # MJX then starts from 0 or the unconstrained qacc_smooth, whichever costs less
        dx = dx.replace(qacc_warmstart=jnp.zeros_like(dx.qacc_warmstart))
    dt = float(m.opt.timestep)
    ref, _ = mjx_qacc(reference, dx)
    native, ncon = native_forward(m, states)
    rows = {"native (float64, the XML's options)": errors(native, ref, dt)}
    for name, mv in models.items():
        qacc, best = mjx_qacc(mv, dx, args.reps)
        rows[name] = errors(qacc, ref, dt) | {"forward_best_s": best}
        print(name, json.dumps(rows[name]), flush=True)
    result = {
        "benchmark": "solver_accuracy",
        "meta": benchlib.meta(),
        "settings": {
            "batch": args.batch,
            "control_steps": args.control_steps,
            "scene": "D",
            "reference": args.reference,
            "warm_start": not args.cold,
            "xml_options": [int(m.opt.iterations), int(m.opt.ls_iterations), float(m.opt.tolerance)],
            "timestep": dt,
            "contacts_per_state_mean": float(np.mean(ncon)),
        },
        "rows": rows,
    }
    benchlib.report(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
