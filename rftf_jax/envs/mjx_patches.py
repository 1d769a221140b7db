"""Fixes to MJX's JAX implementation (mujoco-mjx 3.17.0), installed by `PlaytableEnv(impl="jax")`.

Each one makes MJX's JAX implementation compute what MuJoCo C (and MuJoCo Warp) computes; all three
were found by replaying the same controls in native MuJoCo (docs/scenes.md, "Known gaps").

1. implicitfast adds the velocity derivative of actuator forces to the mass matrix. MuJoCo C and
   MuJoCo Warp leave out an actuator whose force is clamped at its `forcerange` (mujoco_warp/_src/
   derivative.py: "skip if force is clamped by forcerange"); MJX's `deriv_smooth_vel` does not, so it
   keeps damping joints whose servos are saturated. Our wrist servos (kp 2000, 12 N m) saturate
   often, and unpatched a 50-step trajectory drifted 0.016 rad from native on joints 5 and 7.
2. MuJoCo C keeps that derivative in the sparsity pattern of the mass matrix (a dof couples only to
   its ancestors and descendants: `mjModel.D_colind`), so a tendon across two branches adds no
   cross term. MJX's is dense. The gripper is such a tendon (kv 640 over both fingers, J = 0.5 each),
   and the dense cross term doubled the implicit damping of the fingers' common motion: unpatched,
   the fingers closing on a block ran 4 mm apart from native within 10 steps.
3. MJX's box-box collision reports only penetrating points: a pair within its `margin` but apart
   gets no contact, where MuJoCo C reports one at the true distance. The pads grip through a 5 mm
   margin (scenes/playtable.xml), so unpatched the JAX implementation let them close further and
   squeeze the block out of the hand during the lift (the scene-D grasp test). The patched collider
   runs MJX's own box-box test on the boxes grown by half the pair's margin each and adds the margin
   back to the distances; contact points go midway between the surfaces, as MuJoCo C puts them (MJX
   puts them on one face), and back inside the true faces. For face contacts (a grip, a block on
   the table) that gives native's contacts; for edge and corner contacts a box grown that way
   reaches up to (sqrt(3) - 1) / 2 margin further than MuJoCo's rounded margin.
With all three, the scene-D grasp test's controls replayed in native MuJoCo and in MJX's JAX
implementation give arm and finger joints within 3e-5 and the block within 3 mm through the lift
and the hold (measured on this project's CPU, single env).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import collision_convex, collision_driver, derivative, mesh
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src.collision_types import GeomInfo
from mujoco.mjx._src.types import BiasType, DisableBit, DynType, GainType, GeomType

_original = derivative.deriv_smooth_vel
_original_box_box = collision_driver._COLLISION_FUNC[(GeomType.BOX, GeomType.BOX)]


def _ancestry_mask(dof_parentid: np.ndarray) -> np.ndarray:
    """[nv, nv] bool: True where dof i is dof j, an ancestor or a descendant (the pattern of qM)."""
    nv = dof_parentid.shape[0]
    mask = np.zeros((nv, nv), bool)
    for i in range(nv):
        j = i
        while j >= 0:
            mask[i, j] = mask[j, i] = True
            j = dof_parentid[j]
    return mask


def deriv_smooth_vel_native(m, d):
    """MJX's deriv_smooth_vel minus the terms of actuators whose force sits at its limit, kept to the
    mass matrix's sparsity pattern (fixes 1 and 2)."""
    qderiv = _original(m, d)
    if qderiv is None:
        return None
    if not (m.opt.disableflags & DisableBit.ACTUATION) and m.nu:
        bias_vel = m.actuator_biasprm[:, 2] * (m.actuator_biastype == BiasType.AFFINE)
        gain_vel = m.actuator_gainprm[:, 2] * (m.actuator_gaintype == GainType.AFFINE)
        ctrl = d.ctrl.at[m.actuator_dyntype != DynType.NONE].set(d.act)
        vel = bias_vel + gain_vel * ctrl
        force = d.actuator_force
        lo, hi = m.actuator_forcerange[:, 0], m.actuator_forcerange[:, 1]
        clamped = m.actuator_forcelimited & ((force <= lo) | (force >= hi))
        moment = d._impl.actuator_moment
        qderiv = qderiv - moment.T @ (moment * jnp.where(clamped, vel, 0.0)[:, None])
    # MJX builds it dense, [nv, nv], with either mass-matrix layout
    return qderiv * jnp.asarray(_ancestry_mask(np.asarray(m.dof_parentid)), qderiv.dtype)


def _margin_table(m) -> jax.Array:
    """[ngeom, ngeom] margin of each geom pair as MJX's collision driver takes it: an explicit
    <pair>'s margin, else the sum of the two geoms' margins."""
    gm = jnp.asarray(m.geom_margin)
    table = gm[:, None] + gm[None, :]
    g1, g2 = np.asarray(m.pair_geom1), np.asarray(m.pair_geom2)
    if g1.size:
        pm = jnp.asarray(m.pair_margin)
        table = table.at[g1, g2].set(pm).at[g2, g1].set(pm)
    return table


def _surface_gap(pos: jax.Array, box) -> jax.Array:
    """[P] how far points [P, 3] lie from the surface of a box (ConvexInfo), in its frame."""
    local = (pos - box.pos) @ box.mat
    return jnp.abs(jnp.max(jnp.abs(local) - box.size, axis=-1))


def _clamp_across(pos: jax.Array, box, half: jax.Array, normal: jax.Array) -> jax.Array:
    """Points [P, 3] clamped to a grown box's true extent along its axes across the normal [3]."""
    local = (pos - box.pos) @ box.mat
    size = box.size - half
    across = jnp.abs(box.mat.T @ normal) < 0.5  # [3] box axes lying in the contact plane
    local = jnp.where(across, jnp.clip(local, -size, size), local)
    return box.pos + local @ box.mat.T


def box_box_with_margin(m, d, key, geom):
    """MJX's box-box collision for geom pairs [N, 2], with contacts inside the margin (fix 3).

    Returns (dist [4N], pos [4N, 3], frame [4N, 3, 3]) as MJX's colliders do; points that are not
    contacts keep MJX's dist of 1."""
    del key
    g1, g2 = geom.T
    half = 0.5 * _margin_table(m)[g1, g2]  # [N]
    b1 = mesh.box(GeomInfo(d.geom_xpos[g1], d.geom_xmat[g1], m.geom_size[g1] + half[:, None]))
    b2 = mesh.box(GeomInfo(d.geom_xpos[g2], d.geom_xmat[g2], m.geom_size[g2] + half[:, None]))
    axes = jax.tree_util.tree_map(lambda x: None, b1).replace(pos=0, mat=0, size=0, face=0, vert=0)

    def one(b1, b2, half):
        dist, pos, normal = collision_convex._box_box(b1, b2)  # on the grown boxes
        # MJX puts the points on the reference face (either box's); MuJoCo C midway between the
        # surfaces, which is half the distance along the normal (from box 1 towards box 2).
        on_box2 = _surface_gap(pos, b2) < _surface_gap(pos, b1)
        pos = pos + (jnp.where(on_box2, -0.5, 0.5) * dist)[:, None] * normal
        # the grown faces are wider by `half` too: pull the points back onto the true faces
        for box in (b1, b2):
            pos = _clamp_across(pos, box, half, normal[0])
        dist = jnp.where(dist < 0.5, dist + 2.0 * half, dist)  # MJX marks non-contacts with 1
        return dist, pos, jax.vmap(mjx_math.make_frame)(normal)

    dist, pos, frame = jax.vmap(one, in_axes=(axes, axes, 0))(b1, b2, half)
    return jax.tree_util.tree_map(jnp.concatenate, (dist, pos, frame))


box_box_with_margin.ncon = _original_box_box.ncon


def install() -> None:
    """Idempotent: routes MJX's implicitfast integrator through the fixed derivative and its
    box-box collisions through the collider with margins."""
    derivative.deriv_smooth_vel = deriv_smooth_vel_native
    collision_driver._COLLISION_FUNC[(GeomType.BOX, GeomType.BOX)] = box_box_with_margin
