"""Closed-loop Cartesian servoing on privileged state: the building block of scripted motions
(tests, demos) and of the scripted experts."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rftf_jax.envs.playtable import EnvConfig, EnvState


def wrap_angle(x: jax.Array) -> jax.Array:
    """Angle(s) wrapped to [-pi, pi)."""
    return (x + jnp.pi) % (2 * jnp.pi) - jnp.pi


def grasp_yaw(block_yaw: jax.Array, current_yaw: jax.Array) -> jax.Array:
    """The tcp yaw that closes the fingers across a block's short (y) side: the hand's finger axis is
    (sin yaw, -cos yaw) when pointing down, parallel to the block's y axis at yaw = block_yaw (mod pi);
    of the two choices, the one nearer the current yaw."""
    d = wrap_angle(block_yaw - current_yaw)
    d = jnp.where(d > jnp.pi / 2, d - jnp.pi, jnp.where(d < -jnp.pi / 2, d + jnp.pi, d))
    return current_yaw + d


def servo_action(
    state: EnvState,
    goal_pos: jax.Array,
    goal_yaw: jax.Array,
    gripper: jax.Array,
    config: EnvConfig | None = None,
    gain: float = 1.0,
    goal_pitch: jax.Array | float = 0.0,
) -> jax.Array:
    """[7] cartesian_rel action that drives the target pose toward (goal_pos [3], goal_yaw []),
    keeping the tool pointing down (roll pi) and leaning it by `goal_pitch` [] (0: vertical) about
    its finger axis; `gripper` is -1 (close) or +1 (open).

    The position part steers the tcp (not the accumulated target) so that it cannot wind up; the
    rotation part steers the accumulated target orientation, as CALVIN's relative actions do.
    """
    config = config or EnvConfig()
    dpos = gain * (goal_pos - state.info.tcp_pos) / config.pos_scale
    goal_euler = jnp.stack([jnp.pi, jnp.asarray(goal_pitch, jnp.float32), goal_yaw])
    deul = wrap_angle(goal_euler - state.target_euler) / config.rot_scale
    return jnp.concatenate(
        [
            jnp.clip(dpos, -1.0, 1.0),
            jnp.clip(deul, -1.0, 1.0),
            jnp.asarray(gripper, jnp.float32)[None],
        ]
    )
