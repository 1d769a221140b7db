"""How many constraint-solver iterations a physics step takes, for the physics benchmark's held controls
against an arm driven at random, in native MuJoCo (same model and options as MJX's).

    python bench/solver_iters.py --batch 64 --control-steps 28 --out F.json

Batched MJX runs the solver's `while_loop` over the whole batch until its slowest env has converged,
so a substep costs the batch's *largest* iteration count (session 35's H200 trace: about 1.2 ms per
iteration at 4096 envs, the solver 56% of the env rollout's timeline). `bench/physics.py` holds each
env's initial joint targets (plus fixed noise) and its timed calls continue from the state the last
one left, where the arm has come to rest; the env rollout moves the arm every control step. This
counts `MjData.solver_niter` per physics step in both, from the same `env.reset` states (scene D):

- `hold`: the physics benchmark's controls, from the reset state (`hold_first`) and continuing for
  as long again (`hold_next`, what its timed calls see);
- `random`: every control step a joint-target step drawn uniformly within the joint speed limits
  (what the env's IK lets a random action do at most) and the fingers opened or closed at random.

Native MuJoCo's Newton solver is the algorithm MJX implements, with the same `iterations` and
tolerances, but not the same arithmetic: in session 35 (64 envs, 2-core CPU) native MuJoCo (float64)
converged in 1.0-1.1 iterations a step in every drive, at most 2, where MJX's JAX implementation
(float32) ran 4.4 on average on the H200 (a third of the substeps at the cap of 6), its line search at
its cap of 8 every time (by construction: MJX's line search is a fixed-length scan, session 36). So
the counts here say what the physics asks for, not what MJX spends.
MJX's JAX implementation leaves `mjx.Data.solver_niter` at 0 (session 35, CPU), so its own count is
read off a GPU trace instead (`bench/trace_steps.py`).
"""

from __future__ import annotations

import argparse
import sys

import benchlib
import mujoco
import numpy as np
import physics

from rftf_jax.envs import make_env
from rftf_jax.envs.playtable import FINGER_OPEN, JOINT_SPEED

# the physics with ctrl: `hold` keeps each env's own controls from its state
SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def run(m, states: np.ndarray, drive, control_steps: int, n_sub: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Step every env `control_steps` x `n_sub` times; `drive(d, rng)` sets ctrl before each control
    step. Returns (iterations [steps, B], the final states)."""
    d = mujoco.MjData(m)
    iters = np.zeros((control_steps * n_sub, len(states)), np.int32)
    out = np.empty_like(states)
    for b, s in enumerate(states):
        mujoco.mj_setState(m, d, s, SPEC)
        for c in range(control_steps):
            drive(d, rng)
            for k in range(n_sub):
                mujoco.mj_step(m, d)
                iters[c * n_sub + k, b] = d.solver_niter[0]
        mujoco.mj_getState(m, d, out[b], SPEC)
    return iters, out


def make_random_drive(env):
    """`drive(d, rng)` for `run`: a joint-target step drawn uniformly within the joint speed limits
    (what the env's IK lets a random action do at most), the fingers opened or closed at random."""
    arm = np.asarray(env._arm_qadr)
    lo, hi = np.asarray(env._joint_lo), np.asarray(env._joint_hi)
    step = np.asarray(JOINT_SPEED) * env.ctrl_dt

    def random_drive(d, rng):
        d.ctrl[:7] = np.clip(d.qpos[arm] + rng.uniform(-1.0, 1.0, 7) * step, lo, hi)
        d.ctrl[7] = FINGER_OPEN if rng.uniform() < 0.5 else 0.0

    return random_drive


def stats(iters: np.ndarray, cap: int) -> dict:
    """Iterations [steps, B]: the mean per env and step, the mean of each step's batch maximum (what
    a vmapped solver runs), and the share of steps whose batch maximum is the cap."""
    return {
        "mean_per_env": round(float(iters.mean()), 3),
        "mean_of_batch_max": round(float(iters.max(axis=1).mean()), 3),
        "share_of_steps_at_cap": round(float((iters.max(axis=1) >= cap).mean()), 3),
        "max": int(iters.max()),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument(
        "--control-steps", type=int, default=28, help="25 steps + 3 settling, as the env benchmark"
    )
    p.add_argument("--impl", default="jax", help="the MJX implementation whose env.reset gives the states")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    env = make_env("D", impl=args.impl)
    _, data = physics.initial_states(env, args.batch, args.seed)
    m = env.mj_model_for("D")
    n_sub = env.n_substeps
    states = physics.native_states(m, data, SPEC)

    random_drive = make_random_drive(env)

    def hold(d, rng):  # the state carries its ctrl: the benchmark's, unchanged
        pass

    rng = np.random.default_rng(args.seed)
    h1, after = run(m, states, hold, args.control_steps, n_sub, rng)
    h2, _ = run(m, after, hold, args.control_steps, n_sub, rng)
    r1, _ = run(m, states, random_drive, args.control_steps, n_sub, rng)
    result = {
        "benchmark": "solver_iters",
        "meta": benchlib.meta(),
        "settings": {
            "batch": args.batch,
            "control_steps": args.control_steps,
            "substeps": n_sub,
            "scene": "D",
            "solver": int(m.opt.solver),
            "iterations": int(m.opt.iterations),
            "ls_iterations": int(m.opt.ls_iterations),
            "tolerance": float(m.opt.tolerance),
        },
        "hold_first": stats(h1, m.opt.iterations),
        "hold_next": stats(h2, m.opt.iterations),
        "random": stats(r1, m.opt.iterations),
    }
    benchlib.report(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
