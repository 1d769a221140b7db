"""A fix to MJX's JAX implementation (mujoco-mjx 3.17.0), installed by `PlaytableEnv(impl="jax")`.

implicitfast adds the velocity derivative of actuator forces to the mass matrix. MuJoCo C and MuJoCo
Warp leave out an actuator whose force is clamped at its `forcerange` (mujoco_warp/_src/derivative.py:
"skip if force is clamped by forcerange"); MJX's `deriv_smooth_vel` does not, so it keeps damping
joints whose servos are saturated. Our wrist servos (kp 2000, 12 N m) saturate often, and with the
unpatched function a 50-step trajectory drifted 0.016 rad from native MuJoCo on joints 5 and 7; with the
patch the two agree to 1e-5 rad (measured on this project's CPU, single env, scene D).
"""

from __future__ import annotations

import jax.numpy as jnp
from mujoco.mjx._src import derivative
from mujoco.mjx._src.types import BiasType, DisableBit, DynType, GainType

_original = derivative.deriv_smooth_vel


def deriv_smooth_vel_skip_clamped(m, d):
    """MJX's deriv_smooth_vel minus the terms of actuators whose force sits at its limit."""
    qderiv = _original(m, d)
    if qderiv is None or m.opt.disableflags & DisableBit.ACTUATION or not m.nu:
        return qderiv
    bias_vel = m.actuator_biasprm[:, 2] * (m.actuator_biastype == BiasType.AFFINE)
    gain_vel = m.actuator_gainprm[:, 2] * (m.actuator_gaintype == GainType.AFFINE)
    ctrl = d.ctrl.at[m.actuator_dyntype != DynType.NONE].set(d.act)
    vel = bias_vel + gain_vel * ctrl
    force = d.actuator_force
    lo, hi = m.actuator_forcerange[:, 0], m.actuator_forcerange[:, 1]
    clamped = m.actuator_forcelimited & ((force <= lo) | (force >= hi))
    moment = d._impl.actuator_moment
    return qderiv - moment.T @ (moment * jnp.where(clamped, vel, 0.0)[:, None])


def install() -> None:
    """Idempotent: routes MJX's implicitfast integrator through the fixed derivative."""
    derivative.deriv_smooth_vel = deriv_smooth_vel_skip_clamped
