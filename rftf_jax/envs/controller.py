"""Rotation helpers and the damped least-squares IK that turns Cartesian targets into joint targets.

Euler angles follow CALVIN (PyBullet's getEulerFromQuaternion): (roll, pitch, yaw) with
R = Rz(yaw) @ Ry(pitch) @ Rx(roll). All functions are unbatched; callers vmap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def euler_to_mat(euler: jax.Array) -> jax.Array:
    """[3] (roll, pitch, yaw) -> [3, 3] rotation matrix Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = euler[0], euler[1], euler[2]
    cr, sr, cp, sp, cy, sy = jnp.cos(r), jnp.sin(r), jnp.cos(p), jnp.sin(p), jnp.cos(y), jnp.sin(y)
    return jnp.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def mat_to_euler(mat: jax.Array) -> jax.Array:
    """[3, 3] rotation matrix -> [3] (roll, pitch, yaw), the inverse of `euler_to_mat` (pitch in
    [-pi/2, pi/2])."""
    pitch = jnp.arcsin(jnp.clip(-mat[2, 0], -1.0, 1.0))
    roll = jnp.arctan2(mat[2, 1], mat[2, 2])
    yaw = jnp.arctan2(mat[1, 0], mat[0, 0])
    return jnp.stack([roll, pitch, yaw])


def quat_to_mat(quat: jax.Array) -> jax.Array:
    """[4] unit quaternion (w, x, y, z), MuJoCo's order -> [3, 3] rotation matrix."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_to_euler(quat: jax.Array) -> jax.Array:
    """[4] quaternion (w, x, y, z) -> [3] (roll, pitch, yaw)."""
    return mat_to_euler(quat_to_mat(quat))


def euler_to_quat(euler: jax.Array) -> jax.Array:
    """[3] (roll, pitch, yaw) -> [4] quaternion (w, x, y, z)."""
    hr, hp, hy = 0.5 * euler[0], 0.5 * euler[1], 0.5 * euler[2]
    cr, sr, cp, sp, cy, sy = (
        jnp.cos(hr),
        jnp.sin(hr),
        jnp.cos(hp),
        jnp.sin(hp),
        jnp.cos(hy),
        jnp.sin(hy),
    )
    return jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def rotation_error(target: jax.Array, current: jax.Array) -> jax.Array:
    """Axis-angle vector [3] (world frame) of the rotation taking `current` to `target`, both [3, 3].

    Uses the skew part of R_err = target @ current.T, scaled to the exact angle, so the IK sees the
    true error up to 180 degrees.
    """
    r = target @ current.T
    skew = 0.5 * jnp.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sin_a = jnp.linalg.norm(skew)
    cos_a = 0.5 * (jnp.trace(r) - 1.0)
    angle = jnp.arctan2(sin_a, cos_a)
    scale = jnp.where(sin_a > 1e-6, angle / jnp.maximum(sin_a, 1e-6), 1.0)
    return skew * scale


def dls_step(jac: jax.Array, error: jax.Array, damping: float, posture: jax.Array | None = None) -> jax.Array:
    """Damped least squares, with an optional secondary motion in the task's null space:
    dq = J+ e + (I - J+ J) p,  J+ = J^T (J J^T + damping^2 I)^-1.

    Args:
      jac: [6, n] task Jacobian (3 translational rows, then 3 rotational).
      error: [6] task-space error (position, then axis-angle).
      damping: the damping lambda (metres-equivalent); keeps dq bounded near singularities.
      posture: [n] joint displacement wanted besides the task (e.g. towards a rest pose), applied
        only as far as it leaves the tcp's pose unchanged; None for none.
    Returns:
      [n] joint displacement.
    """
    jjt = jac @ jac.T + (damping**2) * jnp.eye(jac.shape[0], dtype=jac.dtype)
    if posture is None:
        return jac.T @ jnp.linalg.solve(jjt, error)
    return jac.T @ jnp.linalg.solve(jjt, error - jac @ posture) + posture


def dls_step_within_limits(
    jac: jax.Array,
    error: jax.Array,
    q: jax.Array,
    lo: jax.Array,
    hi: jax.Array,
    damping: float,
    posture: jax.Array | None = None,
    passes: int = 2,
) -> jax.Array:
    """`dls_step` that respects joint limits by clamping: a joint the step would carry past its limit
    is held where it is (its Jacobian column and posture entry zeroed) and the task is solved again with the
    others, `passes` times. Clipping the plain step instead moves the other joints as if the held one
    had moved too: at the elbow's limit (the arm stretched out) that drove the tcp down through the
    table while the task asked for up.

    Args:
      jac: [6, n]; error: [6]; damping, posture: as in `dls_step`.
      q, lo, hi: [n] joint positions and their limits.
    Returns:
      [n] joint displacement with lo <= q + dq <= hi.
    """
    dq = dls_step(jac, error, damping, posture)
    free = jnp.ones(q.shape, bool)
    for _ in range(passes):  # static: a few more 6x6 solves
        free = free & ~(((q + dq > hi) & (dq > 0)) | ((q + dq < lo) & (dq < 0)))
        dq = dls_step(jac * free, error, damping, None if posture is None else posture * free) * free
    return jnp.clip(q + dq, lo, hi) - q
