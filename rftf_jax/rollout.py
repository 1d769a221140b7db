"""Batched single-task episodes with any policy in the loop, as one `lax.scan`.

A policy here is a pair of pure functions for one env (callers never vmap them; `rollout` does):

    init(key, task_id, env_state) -> carry
    act(key, task_id, phrasing_id, env_state, carry) -> (action [A], carry)

The scripted experts fit it with their ExpertState as the carry; a learned policy's carry can be ().
An episode ends at the first step whose state satisfies the task's success rule against the start
state, or after `horizon` actions. After it ends the env keeps its last state (the step is still
computed, as everything in a vmapped batch is, but its result is discarded), so the recorded arrays
are padded and `valid` marks the real frames.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rftf_jax.envs.playtable import EnvState, PlaytableEnv, where_state
from rftf_jax.tasks import rules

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


def _select(pred, a, b):
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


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
) -> tuple[Episodes, EnvState]:
    """One episode of one env (unbatched; `rollout` vmaps it). Returns the episode's arrays (without
    the batch axis) and the final env state."""
    k_reset, k_init, k_steps = jax.random.split(key, 3)
    s0 = env.reset(k_reset, scene_id, init_codes)
    carry0 = init(k_init, task_id, s0)

    def body(c, k):
        state, pcarry, done = c
        action, pcarry_next = act(k, task_id, phrasing_id, state, pcarry)
        nxt = env.step(state, action)
        ok = rules.success(task_id, s0.info, nxt.info)
        live = ~done
        state = where_state(live, nxt, state)
        pcarry = _select(live, pcarry_next, pcarry)
        out = (state.obs, action, live, live & ok)
        return (state, pcarry, done | ok), out

    (final, _, _), (obs, actions, live, ok) = jax.lax.scan(
        body, (s0, carry0, jnp.bool_(False)), jax.random.split(k_steps, horizon)
    )
    cat = lambda first, rest: jnp.concatenate([first[None], rest], axis=0)
    ep = Episodes(
        robot_obs=cat(s0.obs.robot_obs, obs.robot_obs),
        scene_obs=cat(s0.obs.scene_obs, obs.scene_obs),
        layout=cat(s0.obs.layout, obs.layout),
        actions=actions,
        valid=cat(jnp.bool_(True), live),
        length=live.sum().astype(jnp.int32),
        success=ok.any(),
        scene_id=jnp.asarray(scene_id, jnp.int32),
        task_id=jnp.asarray(task_id, jnp.int32),
        phrasing_id=jnp.asarray(phrasing_id, jnp.int32),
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
) -> tuple[Episodes, EnvState]:
    """B episodes at once: scene_ids, task_ids, phrasing_ids [B] int32, init_codes [B, 8] int32.
    Pure; jit it with `horizon` static (see `make_rollout`)."""
    keys = jax.random.split(key, scene_ids.shape[0])
    fn = lambda k, s, i, t, p: episode(env, init, act, k, s, i, t, p, horizon)
    return jax.vmap(fn)(keys, scene_ids, init_codes, task_ids, phrasing_ids)


def make_rollout(env: PlaytableEnv, init: PolicyInit, act: PolicyAct, horizon: int):
    """`rollout` jitted for one env, policy and horizon: (key, scene_ids, init_codes, task_ids,
    phrasing_ids) -> (Episodes, final EnvState)."""
    return jax.jit(lambda *args: rollout(env, init, act, *args, horizon=horizon))
