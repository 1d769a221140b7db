"""Batched single-task episodes with any policy in the loop, as one `lax.scan`.

A policy here is a pair of pure functions for one env (callers never vmap them; `rollout` does):

    init(key, task_id, env_state) -> carry
    act(key, task_id, phrasing_id, env_state, carry) -> (action [A], carry)

The scripted experts fit it with their ExpertState as the carry; a learned policy's carry can be ().
An episode ends at the first step whose state satisfies the task's success rule against the start
state, or after `horizon` actions. After it ends the env keeps its last state (the step is still
computed, as everything in a vmapped batch is, but its result is discarded), so the recorded arrays
are padded and `valid` marks the real frames.

Prefix tasks (optional, `prefix_task_ids`): tasks the same policy runs first, *unrecorded*, one after
the other as in a CALVIN chain: each ends when its rule holds against the state it began in, the
policy's carry is then re-initialised (`init`) for the next one, and the recorded episode, with the
rule's start state, begins at the step the last prefix task succeeds. This gives episodes of tasks that
no reset state admits (place_in_slider after lift_X_block_table, unstack_block after a stack, ...),
starting exactly where they start in an evaluation chain. The scan then runs `start_steps + horizon`
steps; the recorded part is still at most `horizon` actions, shifted to the front of the arrays.

Settling (`settle_steps`, default SETTLE_STEPS): `PlaytableEnv.reset` spawns the blocks 1 mm above
their surfaces, so no contact sensor fires in the reset state, and every rule that asks what a block
touched at the start (lift, push, push_into_drawer, and the prefix tasks' lifts) can never hold
against it. With
`settle_steps = n > 0` the env first takes n resting steps (no motion, gripper open), unrecorded, and
the settled state is the episode's s_0 and the rules' start state (its `step` counter is reset to 0).
Every consumer (demonstrations, fine-tuning rollouts, `evaluate`) settles by the same SETTLE_STEPS.
Here the settling steps are the first steps of the episode's scan (the policy's action replaced by
the resting one), not a loop of their own: a second loop would hold a second copy of the whole MJX
step, traced and compiled again (docs/benchmarks.md: a third of the fine-tuning iteration's tracing).
For the same reason a settled episode's reset runs the kinematics alone (`reset(..., forward=False)`):
the first settling step recomputes the contacts and forces that `mjx.forward` would have given it.

Execution noise (`exec_noise`, static, default 0): the env executes the policy's action plus Gaussian
noise of that std on every dim but the last (the gripper), clipped to [-1, 1], while `actions`
records the policy's own action. This is DART (Laskey et al., 2017) for demonstrations: the expert is
pushed off its path and the dataset holds its correction from there, with clean labels.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rftf_jax.envs.playtable import EnvState, PlaytableEnv, where_state
from rftf_jax.tasks import instructions, rules

# Resting steps after a reset (see the module docstring): 3 control steps let the blocks fall their
# 1 mm and touch their surfaces, so the start state's contacts are those of a resting scene.
SETTLE_STEPS = 3

PolicyInit = Callable[[jax.Array, jax.Array, EnvState], Any]
PolicyAct = Callable[[jax.Array, jax.Array, jax.Array, EnvState, Any], tuple[jax.Array, Any]]


@struct.dataclass
class Episodes:
    """A padded batch of episodes (B episodes, horizon T).

    Attributes:
      robot_obs: [B, T+1, 15] frames s_0..s_T.
      scene_obs: [B, T+1, 24].
      layout: [B, T+1, 12].
      actions: [B, T, A], action t taken in frame t.
      valid: [B, T+1] bool, True on s_0..s_L (a prefix; L = length).
      length: [B] int32, L, the number of actions taken.
      success: [B] bool, the task's rule held at s_L.
      scene_id, task_id, phrasing_id: [B] int32.
      start_step: [B] int32, the env step of s_0: 0 without prefix tasks, else the number of
        unrecorded prefix steps; -1 where the prefix never completed (then length 0 and no valid
        frame: such an episode holds nothing to keep).
      diverged: [B] bool, the physics went non-finite before the episode ended (`EnvState.diverged`):
        the frames after that repeat the last finite state, and the episode is not a success.
    """

    robot_obs: jax.Array
    scene_obs: jax.Array
    layout: jax.Array
    actions: jax.Array
    valid: jax.Array
    length: jax.Array
    success: jax.Array
    scene_id: jax.Array
    task_id: jax.Array
    phrasing_id: jax.Array
    start_step: jax.Array | None = None
    diverged: jax.Array | None = None


def tree_where(pred, a, b):
    """`a` where `pred` (a scalar bool) else `b`, leaf by leaf over two pytrees of one structure (a
    policy carry, an info); env states go through `envs.where_state`."""
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def _vary_with(tree, ref: jax.Array):
    """`tree` unchanged in value, every leaf made to depend on the scalar `ref`.

    Why: under `vmap`, a `lax.scan` / `fori_loop` whose carry starts with unbatched leaves (the
    reset's constants: step 0, flags, parts of mjx.Data; a policy carry's zeros) that its body makes
    batched is batched a second time (JAX's fixpoint over the carry), which doubles the tracing of
    the body: on the 2-core CPU, settling 3 steps traced in 9.1 s instead of 4.9 s. With every leaf
    batched from the start the body is batched once. `where(p, x, x)` keeps the bits (no -0.0 -> 0.0)
    and XLA folds it away; env states go through `where_state` (Warp's shared contact buffers).
    """
    same = jnp.asarray(ref) == jnp.asarray(ref)
    one = lambda x: where_state(same, x, x) if isinstance(x, EnvState) else jnp.where(same, x, x)
    return jax.tree.map(one, tree, is_leaf=lambda x: isinstance(x, EnvState))


def perturb(key: jax.Array, action: jax.Array, std: float) -> jax.Array:
    """[A] -> [A]: `action` + N(0, std^2) on all dims but the last (gripper), clipped to [-1, 1]
    (the executed action under `exec_noise`; std = 0 returns `action`)."""
    if std <= 0:
        return action
    eps = std * jax.random.normal(jax.random.fold_in(key, 1), action.shape[:-1] + (action.shape[-1] - 1,))
    return action.at[..., :-1].set(jnp.clip(action[..., :-1] + eps, -1.0, 1.0))


def episode(
    env: PlaytableEnv,
    init: PolicyInit,
    act: PolicyAct,
    key: jax.Array,
    scene_id: jax.Array,
    init_codes: jax.Array,
    task_id: jax.Array,
    phrasing_id: jax.Array,
    horizon: int,
    prefix_task_ids: jax.Array | None = None,
    prefix_phrasing_ids: jax.Array | None = None,
    start_steps: int = 0,
    settle_steps: int = SETTLE_STEPS,
    exec_noise: float = 0.0,
) -> tuple[Episodes, EnvState]:
    """One episode of one env (unbatched; `rollout` vmaps it). Returns the episode's arrays (without
    the batch axis) and the final env state.

    prefix_task_ids: optional [K] int32 tasks to run unrecorded before `task_id` (-1 entries are
    skipped, so one batch can mix prefixes of different lengths); prefix_phrasing_ids: [K] their
    phrasings (None: each task's first training phrasing); start_steps (static): extra scan steps
    for the prefix; settle_steps (static): resting steps after the reset; exec_noise (static): std
    of the execution noise. See the module docstring.
    """
    if prefix_task_ids is not None:
        return _prefixed_episode(
            env, init, act, key, scene_id, init_codes, task_id, phrasing_id, horizon,
            prefix_task_ids, prefix_phrasing_ids, start_steps, settle_steps, exec_noise,
        )  # fmt: skip
    k_reset, k_init, k_steps = jax.random.split(key, 3)
    # settled, the reset's own contacts are never read: its kinematics do (one physics copy compiled)
    reset = env.reset(k_reset, scene_id, init_codes, forward=settle_steps == 0)
    n = settle_steps + horizon

    def body(c, inp):
        state, pcarry, start_info, done = c
        t, k = inp
        begin = t == settle_steps
        state, pcarry, start_info = _begin(begin, init, k_init, task_id, state, pcarry, start_info)
        with jax.named_scope("policy"):  # these scopes name the ops in a profile
            action, pcarry_next = act(k, task_id, phrasing_id, state, pcarry)
        nxt = env.step(state, settling_action(env, t < settle_steps, perturb(k, action, exec_noise)))
        with jax.named_scope("task_rules"):
            ok = rules.success(task_id, start_info, nxt.info) & ~nxt.diverged & (t >= settle_steps)
        live = ~done
        with jax.named_scope("episode_end"):
            state = where_state(live, nxt, state)
            pcarry = tree_where(live, pcarry_next, pcarry)
        out = (state.obs, action, live, live & ok)
        return (state, pcarry, start_info, done | ok), out

    c0 = (reset, init(k_init, task_id, reset), reset.info, jnp.bool_(False))
    xs = (jnp.arange(n, dtype=jnp.int32), _step_keys(k_steps, horizon, n))
    (final, *_), (obs, actions, live, ok) = jax.lax.scan(body, _vary_with(c0, reset.scene_id), xs)
    frames = lambda first, rest: jnp.concatenate([first[None], rest], axis=0)[settle_steps:]
    ep = Episodes(
        robot_obs=frames(reset.obs.robot_obs, obs.robot_obs),
        scene_obs=frames(reset.obs.scene_obs, obs.scene_obs),
        layout=frames(reset.obs.layout, obs.layout),
        actions=actions[settle_steps:],
        valid=frames(jnp.bool_(True), live),
        length=live[settle_steps:].sum().astype(jnp.int32),
        success=ok.any(),
        scene_id=jnp.asarray(scene_id, jnp.int32),
        task_id=jnp.asarray(task_id, jnp.int32),
        phrasing_id=jnp.asarray(phrasing_id, jnp.int32),
        start_step=jnp.int32(0),
        diverged=final.diverged,
    )
    return ep, final


def _step_keys(key: jax.Array, horizon: int, n: int) -> jax.Array:
    """[n] keys for a scan of n = settle + recorded steps: the recorded steps take
    `split(key, horizon)`, as they would without settling; the settling steps, which draw nothing,
    take copies of `key`."""
    unused = jnp.broadcast_to(key, (n - horizon,) + key.shape)
    return jnp.concatenate([unused, jax.random.split(key, horizon)])


def _rest_action(env: PlaytableEnv) -> jax.Array:
    """The resting action: no motion, gripper open."""
    size = 8 if env.config.action_mode == "joint" else 7
    return jnp.zeros(size, jnp.float32).at[-1].set(1.0)


def settling_action(env: PlaytableEnv, settling: jax.Array, action: jax.Array) -> jax.Array:
    """The resting action where `settling` (bool), else `action` (the settling steps of a scan)."""
    return jnp.where(settling, _rest_action(env), action)


def _begin(begin, init, k_init, task_id, state, pcarry, start_info):
    """At the settled state (`begin`): its step counter set to 0, the policy's carry initialised from
    it, and its info kept as the rules' start state."""
    state = state.replace(step=jnp.where(begin, jnp.zeros_like(state.step), state.step))
    pcarry = tree_where(begin, init(k_init, task_id, state), pcarry)
    return state, pcarry, tree_where(begin, state.info, start_info)


def settle(env: PlaytableEnv, state: EnvState, n: int) -> EnvState:
    """`n` (static) resting steps (no motion, gripper open) for one env; the result's step counter is
    0. n = 0 returns `state` unchanged."""
    if n <= 0:
        return state
    rest = _rest_action(env)
    state = jax.lax.fori_loop(0, n, lambda _, s: env.step(s, rest), _vary_with(state, state.scene_id))
    return state.replace(step=jnp.zeros_like(state.step))


def _prefixed_episode(
    env, init, act, key, scene_id, init_codes, task_id, phrasing_id, horizon,
    prefix_task_ids, prefix_phrasing_ids, start_steps, settle_steps, exec_noise=0.0,
):  # fmt: skip
    """`episode` after unrecorded prefix tasks (see the module docstring)."""
    task_id = jnp.asarray(task_id, jnp.int32)
    phrasing_id = jnp.asarray(phrasing_id, jnp.int32)
    prefix = jnp.asarray(prefix_task_ids, jnp.int32)
    n_prefix = prefix.shape[0]
    if prefix_phrasing_ids is None:
        first_train = jnp.asarray(instructions.phrasing_index("train")[0][:, 0])
        prefix_phr = first_train[jnp.maximum(prefix, 0)]
    else:
        prefix_phr = jnp.asarray(prefix_phrasing_ids, jnp.int32)
    slots = jnp.arange(n_prefix)

    def next_stage(stage):
        """The first stage >= `stage` with a real prefix task, or n_prefix (the recorded task)."""
        cand = (slots >= stage) & (prefix >= 0)
        return jnp.where(jnp.any(cand), jnp.argmax(cand), n_prefix).astype(jnp.int32)

    def current(stage):
        i = jnp.minimum(stage, n_prefix - 1)
        rec = stage >= n_prefix
        return jnp.where(rec, task_id, prefix[i]), jnp.where(rec, phrasing_id, prefix_phr[i])

    k_reset, k_init, k_steps = jax.random.split(key, 3)
    # settled, the reset's own contacts are never read: its kinematics do (one physics copy compiled)
    reset = env.reset(k_reset, scene_id, init_codes, forward=settle_steps == 0)
    stage0 = next_stage(jnp.int32(0))
    t_start0 = jnp.where(stage0 >= n_prefix, 0, -1).astype(jnp.int32)

    def body(c, inp):
        state, pcarry, stage, start_info, n_rec, t_start, done = c
        t, k = inp
        settling = t < settle_steps
        state, pcarry, start_info = _begin(
            t == settle_steps, init, k_init, current(stage)[0], state, pcarry, start_info
        )
        t = t - settle_steps  # the step index after settling (frames count from the settled state)
        k_act, k_new = jax.random.split(k)
        task_now, phr_now = current(stage)
        action, pcarry_next = act(k_act, task_now, phr_now, state, pcarry)
        nxt = env.step(state, settling_action(env, settling, perturb(k_act, action, exec_noise)))
        ok = rules.success(task_now, start_info, nxt.info) & ~nxt.diverged & ~settling
        live = ~done
        recording = live & ~settling & (stage >= n_prefix)
        ok_main = recording & ok
        n_rec = n_rec + recording.astype(jnp.int32)
        switched = live & (stage < n_prefix) & ok
        stage = jnp.where(switched, next_stage(stage + 1), stage)
        begins = switched & (stage >= n_prefix)
        t_start = jnp.where(begins, t + 1, t_start)
        fresh = init(k_new, current(stage)[0], nxt)
        pcarry_next = tree_where(switched, fresh, pcarry_next)
        start_info = tree_where(switched, nxt.info, start_info)
        state = where_state(live, nxt, state)
        pcarry = tree_where(live, pcarry_next, pcarry)
        done = done | ok_main | (n_rec >= horizon)
        out = (state.obs, action, ok_main)
        return (state, pcarry, stage, start_info, n_rec, t_start, done), out

    total = horizon + start_steps
    n = settle_steps + total
    carry0 = init(k_init, current(stage0)[0], reset)
    c0 = (reset, carry0, stage0, reset.info, jnp.int32(0), t_start0, jnp.bool_(False))
    xs = (jnp.arange(n, dtype=jnp.int32), _step_keys(k_steps, total, n))
    (final, _, _, _, n_rec, t_start, _), (obs, actions, ok) = jax.lax.scan(
        body, _vary_with(c0, reset.scene_id), xs
    )
    cat = lambda first, rest: jnp.concatenate([first[None], rest], axis=0)[settle_steps:]
    actions, ok = actions[settle_steps:], ok[settle_steps:]
    started = t_start >= 0
    # the recorded part, frames t_start .. t_start + horizon, moved to the front (later indices clip
    # to the last frame, which is frozen once the episode is over)
    i_frame = jnp.minimum(jnp.maximum(t_start, 0) + jnp.arange(horizon + 1), total)
    i_act = jnp.minimum(jnp.maximum(t_start, 0) + jnp.arange(horizon), total - 1)
    length = jnp.where(started, n_rec, 0).astype(jnp.int32)
    ep = Episodes(
        robot_obs=cat(reset.obs.robot_obs, obs.robot_obs)[i_frame],
        scene_obs=cat(reset.obs.scene_obs, obs.scene_obs)[i_frame],
        layout=cat(reset.obs.layout, obs.layout)[i_frame],
        actions=actions[i_act],
        valid=started & (jnp.arange(horizon + 1) <= length),
        length=length,
        success=ok.any(),
        scene_id=jnp.asarray(scene_id, jnp.int32),
        task_id=task_id,
        phrasing_id=phrasing_id,
        start_step=t_start,
        diverged=final.diverged,
    )
    return ep, final


def rollout(
    env: PlaytableEnv,
    init: PolicyInit,
    act: PolicyAct,
    key: jax.Array,
    scene_ids: jax.Array,
    init_codes: jax.Array,
    task_ids: jax.Array,
    phrasing_ids: jax.Array,
    horizon: int,
    prefix_task_ids: jax.Array | None = None,
    prefix_phrasing_ids: jax.Array | None = None,
    start_steps: int = 0,
    settle_steps: int = SETTLE_STEPS,
    exec_noise: float = 0.0,
) -> tuple[Episodes, EnvState]:
    """B episodes at once: scene_ids, task_ids, phrasing_ids [B] int32, init_codes [B, 8] int32;
    optionally prefix_task_ids (and prefix_phrasing_ids) [B, K] int32 (see `episode`).
    Pure; jit it with `horizon`, `start_steps`, `settle_steps` and `exec_noise` static (see
    `make_rollout`)."""
    env.check_batch(scene_ids.shape[0])
    keys = jax.random.split(key, scene_ids.shape[0])
    if prefix_task_ids is None:
        fn = lambda k, s, i, t, p: episode(
            env, init, act, k, s, i, t, p, horizon, settle_steps=settle_steps, exec_noise=exec_noise
        )
        return jax.vmap(fn)(keys, scene_ids, init_codes, task_ids, phrasing_ids)
    fn = lambda k, s, i, t, p, pt, pp: episode(
        env, init, act, k, s, i, t, p, horizon, pt, pp, start_steps, settle_steps, exec_noise
    )
    return jax.vmap(fn)(
        keys, scene_ids, init_codes, task_ids, phrasing_ids, prefix_task_ids, prefix_phrasing_ids
    )


def make_rollout(
    env: PlaytableEnv,
    init: PolicyInit,
    act: PolicyAct,
    horizon: int,
    start_steps: int = 0,
    settle_steps: int = SETTLE_STEPS,
    exec_noise: float = 0.0,
):
    """`rollout` jitted for one env, policy and horizon: (key, scene_ids, init_codes, task_ids,
    phrasing_ids[, prefix_task_ids[, prefix_phrasing_ids]]) -> (Episodes, final EnvState).
    `start_steps` is used by calls with prefix tasks only."""

    def run(
        key, scene_ids, init_codes, task_ids, phrasing_ids, prefix_task_ids=None, prefix_phrasing_ids=None
    ):
        return rollout(
            env, init, act, key, scene_ids, init_codes, task_ids, phrasing_ids, horizon,
            prefix_task_ids, prefix_phrasing_ids, start_steps, settle_steps, exec_noise,
        )  # fmt: skip

    return jax.jit(run)
