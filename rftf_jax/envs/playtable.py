"""The Panda playtable as a pure environment: `reset(key, scene_id, init) -> EnvState`,
`step(state, action) -> EnvState`, for one env (callers vmap).

One MjModel serves all four scenes. What differs per scene is data, looked up by `state.scene_id`
inside `step`: fixture mounts are mocap bodies (their `mocap_pos` lives in `mjx.Data`), block sizes are
per-scene tables swapped into the model (`geom_size` and what follows from it: bounding sphere and box,
inertia, solver weights). So a single `jax.vmap` steps envs of A, B, C and
D together with no per-env model copies.

Scene ids are global: A=0, B=1, C=2, D=3, whatever subset the env was made for; the subset only
restricts `sample_scene`.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from rftf_jax.envs import controller, layouts

SCENE_DIR = Path(__file__).resolve().parents[2] / "scenes"
SCENE_XML = SCENE_DIR / "playtable.xml"

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
FIXTURE_JOINTS = ("base__slide", "base__drawer", "base__button", "base__switch")
BLOCK_BODIES = ("block_red", "block_blue", "block_pink")
BLOCK_GEOMS = ("red_block", "blue_block", "pink_block")
HANDLE_GEOMS = ("drawer_handle", "slider_handle", "button_cap", "switch_handle")
# What a block can touch, in the column order of `SceneInfo.contacts`.
SURFACES = ("robot", "table", "slider", "drawer", "red", "blue", "pink")
_SURFACE_OF_GEOM = {
    "left_pad": "robot",
    "right_pad": "robot",
    "hand_capsule": "robot",
    "table_top": "table",
    "slider_shelf": "slider",
    "drawer_bottom": "drawer",
    "red_block": "red",
    "blue_block": "blue",
    "pink_block": "pink",
}

# CALVIN's initial arm configuration (calvin_facts.md).
INITIAL_JOINTS = (
    -1.21779206,
    1.03987646,
    2.11978261,
    -2.34205014,
    -0.87015947,
    1.64119353,
    0.55344866,
)
# Franka's joint speed limits (rad/s); IK steps are clipped to what one control step allows.
JOINT_SPEED = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)
FINGER_OPEN = 0.04

# Fixture thresholds: the middle of each travel (calvin_facts.md).
BUTTON_MIDDLE = 0.0125
# A press counts once: the button re-arms only after it comes back above this depth, so a pressing
# finger that chatters around the middle does not toggle the LED again (CALVIN's edge trigger has no
# such guard; contact chatter in MJX made it necessary).
BUTTON_RELEASE = 0.005
SWITCH_MIDDLE = 0.055
SLIDER_MIDDLE = 0.175
DRAWER_MIDDLE = 0.1375
# The shelf board's centre relative to the slider mount (scenes/playtable.xml).
SHELF_OFFSET_X = 0.005


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Environment settings.

    Attributes:
      control_hz: control rate; the XML timestep must divide its period.
      pos_scale: metres per unit of the position part of a cartesian_rel action (CALVIN: 0.02).
      rot_scale: radians per unit of the rotation part (CALVIN: 0.05).
      joint_scale: radians per unit of a joint-space action.
      action_mode: "cartesian" (CALVIN's 7-D cartesian_rel) or "joint" (7 joint deltas + gripper).
      ik_damping: damping of the least-squares IK.
      posture_gain: each control step the IK also moves the arm this fraction of the way back to its
        reset joints, in the null space of the tcp's pose (as CALVIN's PyBullet IK pulls towards rest
        poses). Off by default: the expert's programs were tuned without it, and the folding after
        the lightbulb switch it was tried against came from clipping at joint limits (below).
      ik_limit_passes: how many times the IK solves again without the joints its step would carry
        past a limit (`controller.dls_step_within_limits`); 0 clips the plain step (the arm then
        folded under the table at the elbow's limit, docs/experts.md).
      max_lead: the target position stays within this distance (m) of the tcp, so that a blocked arm
        does not wind up an ever larger target (CALVIN accumulates the target without bound).
      workspace_lo, workspace_hi: box (world m) the target position is clipped to.
      contact_caps: keep the XML's max_geom_pairs / max_contact_points (MJX JAX implementation only);
        False removes them, for benchmarks that measure what they save.
      warp_max_envs: the largest batch one vmapped Warp call may hold (Warp sizes its contact buffer
        for the whole batch: 32 contacts an env); larger batches silently lose contacts.
      solver_iterations, ls_iterations, solver_tolerance: the constraint solver's `opt.iterations`,
        `opt.ls_iterations` and `opt.tolerance` instead of the XML's (6, 8, 1e-8); None keeps the
        XML's. For measuring what the solver costs (scripts/gpu_solver.sh): the expert's programs
        and the demonstrations were made with the XML's.
    """

    control_hz: float = 30.0
    pos_scale: float = 0.02
    rot_scale: float = 0.05
    joint_scale: float = 0.05
    action_mode: str = "cartesian"
    ik_damping: float = 0.05
    posture_gain: float = 0.0
    ik_limit_passes: int = 2
    max_lead: float = 0.06
    workspace_lo: tuple[float, float, float] = (-0.5, -0.6, 0.26)
    workspace_hi: tuple[float, float, float] = (0.5, 0.25, 0.85)
    contact_caps: bool = True
    warp_max_envs: int = 64
    solver_iterations: int | None = dataclasses.field(default=None, metadata={"new_field": True})
    ls_iterations: int | None = dataclasses.field(default=None, metadata={"new_field": True})
    solver_tolerance: float | None = dataclasses.field(default=None, metadata={"new_field": True})

    def solver_options(self, m: mujoco.MjModel) -> mujoco.MjModel:
        """Sets `m`'s solver options this config overrides (in place) and returns `m`. A tolerance of
        0 is MuJoCo's "always run to the iteration cap"."""
        for name, value, least in (
            ("iterations", self.solver_iterations, 1),
            ("ls_iterations", self.ls_iterations, 1),
            ("tolerance", self.solver_tolerance, 0),
        ):
            if value is not None:
                if value < least:
                    raise ValueError(f"EnvConfig's solver {name} must be at least {least}, got {value}")
                setattr(m.opt, name, value)
        return m

    def for_batch(self, n: int) -> EnvConfig:
        """This config with room for `n` envs in one vmapped Warp batch (MJX Warp sizes its contact
        buffer for the whole batch; `PlaytableEnv.check_batch`); never smaller than it is."""
        return dataclasses.replace(self, warp_max_envs=max(self.warp_max_envs, int(n)))


@struct.dataclass
class SceneInfo:
    """What task rules need, for one env.

    Attributes:
      slider, drawer, button, switch: [] joint positions of base__slide, base__drawer, base__button,
        base__switch.
      led, lightbulb: [] int32 logical light states (0 off, 1 on).
      block_pos: [3, 3] red, blue, pink block positions (world).
      block_quat: [3, 4] orientations (w, x, y, z).
      block_euler: [3, 3] orientations as CALVIN's (roll, pitch, yaw).
      block_linvel: [3, 3] linear velocities (world).
      block_angvel: [3, 3] angular velocities (body frame, as MuJoCo's free joint).
      contacts: [3, 7] bool, block b touches surface s (`SURFACES` order: robot, table, slider shelf,
        drawer bottom, red, blue, pink block).
      tcp_pos: [3] tool centre point (world).
      gripper_width: [] finger opening (m), 0..0.08.
      shelf_center_x: [] world x of the cabinet's middle; blocks on the shelf left of it are in
        "slider_left", right of it in "slider_right".
    """

    slider: jax.Array
    drawer: jax.Array
    button: jax.Array
    switch: jax.Array
    led: jax.Array
    lightbulb: jax.Array
    block_pos: jax.Array
    block_quat: jax.Array
    block_euler: jax.Array
    block_linvel: jax.Array
    block_angvel: jax.Array
    contacts: jax.Array
    tcp_pos: jax.Array
    gripper_width: jax.Array
    shelf_center_x: jax.Array


@struct.dataclass
class Observation:
    """A policy's observation, CALVIN's vectors plus the layout.

    Attributes:
      robot_obs: [15] tcp pos (3), tcp euler (3), gripper width (1), arm joints (7), last gripper
        action (1).
      scene_obs: [24] slider, drawer, button, switch, lightbulb, green LED, then red, blue, pink block
        each pos (3) + euler (3).
      layout: [12] world positions of the drawer handle, slider handle, button and switch handle
        (what CALVIN's policies see through their cameras).
    """

    robot_obs: jax.Array
    scene_obs: jax.Array
    layout: jax.Array


@struct.dataclass
class EnvState:
    """State of one env.

    Attributes:
      data: the MJX physics data.
      obs: the observation after the last step.
      info: task-relevant state after the last step.
      scene_id: [] int32, global scene index (A=0 .. D=3).
      target_pos: [3] Cartesian target of the tcp.
      target_euler: [3] target orientation (roll, pitch, yaw), accumulated as CALVIN does.
      last_gripper: [] the last gripper action, -1 (close) or +1 (open).
      button_latched: [] bool, the button went past its middle and has not been released yet.
      step: [] int32 control steps since reset.
      diverged: [] bool, the physics went non-finite at some step since reset; the state has been
        frozen at the last finite one since then (see `PlaytableEnv.step`).
    """

    data: mjx.Data
    obs: Observation
    info: SceneInfo
    scene_id: jax.Array
    target_pos: jax.Array
    target_euler: jax.Array
    last_gripper: jax.Array
    button_latched: jax.Array
    step: jax.Array
    diverged: jax.Array


def where_state(pred: jax.Array, on_true: EnvState, on_false: EnvState) -> EnvState:
    """`on_true` where `pred` else `on_false`, for one env's states (a scalar `pred` inside vmap).

    The physics data goes through `mjx.Data.where`, since Warp's contact buffers are shared by the
    whole batch and must not be selected leaf by leaf.
    """
    data = on_false.data.where(pred, on_true.data)
    rest = jax.tree.map(
        lambda x, y: jnp.where(pred, x, y), on_true.replace(data=None), on_false.replace(data=None)
    )
    return rest.replace(data=data)


def _ids(m: mujoco.MjModel, kind: mujoco.mjtObj, names) -> np.ndarray:
    out = np.array([mujoco.mj_name2id(m, kind, n) for n in names], dtype=np.int32)
    missing = [n for n, i in zip(names, out, strict=True) if i < 0]
    if missing:
        raise ValueError(f"scene XML lacks {missing}")
    return out


def load_mj_model() -> mujoco.MjModel:
    """The base MjModel (scene A as written in scenes/playtable.xml)."""
    if not SCENE_XML.exists():
        raise FileNotFoundError(f"scene file missing: {SCENE_XML}")
    return mujoco.MjModel.from_xml_path(str(SCENE_XML))


# Model fields that differ per scene: the mounts' `body_pos` and what follows from the blocks' sizes
# (bounding sphere and box, inertia, and the solver's weights derived from it; `mj_model_for`).
_SCENE_FIELDS = (
    "body_pos",
    "geom_size",
    "geom_rbound",
    "geom_aabb",
    "body_inertia",
    "body_invweight0",
    "dof_invweight0",
)


class PlaytableEnv:
    """The batched-by-vmap playtable. Build with `rftf_jax.envs.make_env`.

    Attributes:
      scenes: the scene subset ("ABC", "D", ...) that `sample_scene` draws from.
      impl: MJX implementation, "jax" or "warp".
      n_substeps: physics steps per control step.
      action_size: 7 (cartesian) or 8 (joint).
    """

    def __init__(self, scenes: str = "ABCD", impl: str = "jax", config: EnvConfig | None = None):
        self.scenes = layouts.parse_scenes(scenes)
        if impl not in ("jax", "warp"):
            raise ValueError(f"impl must be 'jax' or 'warp', got {impl!r}")
        self.impl = impl
        if impl == "jax":
            from rftf_jax.envs import mjx_patches

            mjx_patches.install()
        if impl == "warp":
            import warp

            warp.config.log_level = warp.LOG_WARNING  # its per-kernel load lines drown the progress output
        self.config = config or EnvConfig()
        if self.config.action_mode not in ("cartesian", "joint"):
            raise ValueError(f"action_mode must be 'cartesian' or 'joint', got {self.config.action_mode!r}")
        self.action_size = 7 if self.config.action_mode == "cartesian" else 8

        m = self.config.solver_options(load_mj_model())
        if not self.config.contact_caps:
            m.numeric_data[:] = -1
        self._mj_model = m
        ctrl_dt = 1.0 / self.config.control_hz
        n_sub = ctrl_dt / m.opt.timestep
        if abs(n_sub - round(n_sub)) > 1e-6:
            raise ValueError(f"timestep {m.opt.timestep} does not divide the control period {ctrl_dt}")
        self.n_substeps = int(round(n_sub))
        self.ctrl_dt = ctrl_dt

        # Every name is looked up once, here; traced code only sees these arrays.
        arm_j = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, ARM_JOINTS)
        finger_j = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, FINGER_JOINTS)
        fixture_j = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, FIXTURE_JOINTS)
        self._arm_qadr = m.jnt_qposadr[arm_j]
        self._arm_dadr = m.jnt_dofadr[arm_j]
        self._finger_qadr = m.jnt_qposadr[finger_j]
        self._fixture_qadr = m.jnt_qposadr[fixture_j]
        self._joint_lo = m.jnt_range[arm_j, 0]
        self._joint_hi = m.jnt_range[arm_j, 1]
        block_bodies = _ids(m, mujoco.mjtObj.mjOBJ_BODY, BLOCK_BODIES)
        self._block_body = block_bodies
        block_joint = m.body_jntadr[block_bodies]
        self._block_qadr = m.jnt_qposadr[block_joint]
        self._block_dadr = m.jnt_dofadr[block_joint]
        self._block_geom = _ids(m, mujoco.mjtObj.mjOBJ_GEOM, BLOCK_GEOMS)
        self._handle_geom = _ids(m, mujoco.mjtObj.mjOBJ_GEOM, HANDLE_GEOMS)
        self._tcp_site = int(_ids(m, mujoco.mjtObj.mjOBJ_SITE, ("tcp",))[0])
        self._tcp_body = int(m.site_bodyid[self._tcp_site])
        mount_bodies = _ids(m, mujoco.mjtObj.mjOBJ_BODY, layouts.MOUNTS)
        self._mount_mocap = m.body_mocapid[mount_bodies]
        if (self._mount_mocap < 0).any():
            raise ValueError("every fixture mount must be a mocap body")
        self._contact_index = self._contact_sensor_index(m)

        # Per-scene tables, indexed by the global scene id.
        all_layouts = [layouts.layout(s) for s in layouts.SCENES]
        mocap = np.tile(m.body_pos[m.body_mocapid >= 0][None], (4, 1, 1))
        mocap_order = np.argsort(m.body_mocapid[m.body_mocapid >= 0])
        mocap = mocap[:, mocap_order]
        for s, lay in enumerate(all_layouts):
            mocap[s, self._mount_mocap] = lay.mounts
        self._layouts = all_layouts
        self._scene_mocap = _f32(mocap)
        # The model fields that differ per scene, taken from each scene's native model (`mj_model_for`)
        # so that the MJX batch and the native checks share one definition.
        natives = [self.mj_model_for(s) for s in layouts.SCENES]
        fields = {f: np.stack([getattr(n, f) for n in natives]) for f in _SCENE_FIELDS}
        # mjx.Model keeps a geom's box as [centre, half extents], MjModel as one row of 6
        fields["geom_aabb"] = fields["geom_aabb"].reshape(4, m.ngeom, 2, 3)
        self._scene_model_fields = {f: _f32(x) for f, x in fields.items()}
        self._scene_regions = _f32(np.stack([lay.regions for lay in all_layouts]))
        self._scene_block_half = _f32(np.stack([lay.block_half_sizes for lay in all_layouts]))
        subset = [layouts.SCENES.index(s) for s in self.scenes]
        self._subset_ids = jax.device_put(np.asarray(subset, np.int32))

        # On this process's own device: the default, jax.devices()[0], belongs to process 0 in a
        # multi-host run and cannot be closed over elsewhere.
        device = jax.local_devices()[0]
        self._mjx_model = mjx.put_model(m, device=device, impl=impl)
        # Warp preallocates contacts for the whole vmapped batch (naconmax counts across all envs: at
        # 96 a batch of 12 envs dropped contacts and blocks fell through the table) and constraint
        # rows per env (each pyramidal contact takes 4 rows).
        sizes = {}
        if impl == "warp":
            sizes = {"naconmax": 32 * self.config.warp_max_envs, "njmax": 400}
        self._data0 = mjx.make_data(m, device=device, impl=impl, **sizes)
        self._qpos0 = _f32(m.qpos0)
        if impl == "warp":
            self._mjx_model = _quiet_iteration_warnings(self._mjx_model)

    # ----------------------------------------------------------------------------------------------
    # Construction helpers

    @staticmethod
    def _contact_sensor_index(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For every (block, surface) that a contact sensor watches: (sensor adr, block, surface)."""
        adr, block, surface = [], [], []
        block_names = {"red_block": 0, "blue_block": 1, "pink_block": 2}
        for i in range(m.nsensor):
            if m.sensor_type[i] != mujoco.mjtSensor.mjSENS_CONTACT:
                continue
            g1 = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, m.sensor_objid[i])
            g2 = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, m.sensor_refid[i])
            for a, b in ((g1, g2), (g2, g1)):
                if a in block_names:
                    adr.append(m.sensor_adr[i])
                    block.append(block_names[a])
                    surface.append(SURFACES.index(_SURFACE_OF_GEOM[b]))
        return np.array(adr), np.array(block), np.array(surface)

    def mj_model_for(self, scene: str) -> mujoco.MjModel:
        """A plain `mujoco.MjModel` with one scene's layout, for native MuJoCo checks and rendering."""
        lay = layouts.layout(scene)
        m = self.config.solver_options(load_mj_model())
        mocap_bodies = np.flatnonzero(m.body_mocapid >= 0)
        body_of_mocap = mocap_bodies[np.argsort(m.body_mocapid[mocap_bodies])]
        m.body_pos[body_of_mocap[self._mount_mocap]] = lay.mounts
        m.geom_size[self._block_geom] = lay.block_half_sizes
        m.geom_rbound[self._block_geom] = np.linalg.norm(lay.block_half_sizes, axis=-1)
        m.geom_aabb[self._block_geom, 3:] = lay.block_half_sizes
        # a solid box of half extents h: I = mass / 3 * (h_y^2 + h_z^2, h_x^2 + h_z^2, h_x^2 + h_y^2)
        h2 = np.square(lay.block_half_sizes)
        mass = m.body_mass[self._block_body][:, None]
        m.body_inertia[self._block_body] = mass / 3.0 * (h2.sum(axis=1, keepdims=True) - h2)
        mujoco.mj_setConst(m, mujoco.MjData(m))  # the invweight0s, from the new inertia
        table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
        m.geom_rgba[table] = lay.table_rgba
        return m

    @property
    def mj_model(self) -> mujoco.MjModel:
        return self._mj_model

    @property
    def mjx_model(self) -> mjx.Model:
        return self._mjx_model

    def check_batch(self, n: int) -> None:
        """ValueError if `n` envs stepped in one vmapped batch would overflow MJX Warp's contact buffer,
        which is sized for the whole batch (`EnvConfig.warp_max_envs`) and otherwise drops contacts
        silently (blocks fall through the table). No limit with the JAX implementation."""
        if self.impl == "warp" and n > self.config.warp_max_envs:
            raise ValueError(
                f"{n} envs in one batch exceed EnvConfig.warp_max_envs = {self.config.warp_max_envs}: MJX "
                f"Warp sizes its contact buffer for the whole batch; build the env with "
                f"make_env(..., batch={n}) or EnvConfig(warp_max_envs={n}) (or more)"
            )

    @staticmethod
    def scene_id(scene: str) -> int:
        """Global index of a scene letter (A=0 .. D=3)."""
        if scene not in layouts.SCENES:
            raise ValueError(f"unknown scene {scene!r}: choose one of {', '.join(layouts.SCENES)}")
        return layouts.SCENES.index(scene)

    def sample_scene(self, key: jax.Array) -> jax.Array:
        """[] int32: a scene id drawn uniformly from this env's subset."""
        return jax.random.choice(key, self._subset_ids)

    def model_for_scene(self, scene_id: jax.Array) -> mjx.Model:
        """The mjx.Model with scene `scene_id`'s block sizes and mount positions (traceable: scene_id
        may be traced).

        The mounts' `body_pos` is swapped in as well as their `mocap_pos`: MJX's JAX implementation
        places a mocap body at `mocap_pos` but computes its child bodies from the model's `body_pos`
        (mjx/_src/smooth.py, kinematics), so without this the fixtures of every scene sat at scene A's
        places there. Warp follows `mocap_pos` alone.

        The blocks' `geom_aabb` must follow their size: Warp's broadphase drops a pair whose boxes
        (`geom_aabb`, not `geom_size`) do not overlap, and with scene A's sizes a pad holding another
        scene's 8 cm block 2-3 cm off its middle lost its contacts and the block was flung out of the
        closed gripper, where native MuJoCo from the same state held it (docs/scenes.md).
        """
        return self._mjx_model.replace(**{f: t[scene_id] for f, t in self._scene_model_fields.items()})

    # ----------------------------------------------------------------------------------------------
    # Reset

    def reset(
        self, key: jax.Array, scene_id: jax.Array, init: jax.Array | None = None, *, forward: bool = True
    ) -> EnvState:
        """Arm at CALVIN's initial joints, fixtures and blocks in a symbolic initial state.

        Args:
          key: PRNG key.
          scene_id: [] int32 global scene id.
          init: [8] int32 symbolic state codes (`rftf_jax.tasks.symbolic.encode_state`) or None for a
            random CALVIN initial state. Blocks may start on the table or on either side of the
            shelf; other locations are not initial states and are placed on the table.
          forward: (static) False computes the kinematics alone (poses, frames and the quantities IK
            reads) instead of `mjx.forward`: `info.contacts` is then all False and the data's
            contacts, forces, accelerations and sensors empty until the first `step`, which
            recomputes them all from qpos, qvel, ctrl and mocap (forward writes no warm start), so
            a step after it gives the same state as after a full reset. For callers that step
            before they read the state (the settling steps): their program then holds one copy of
            the collision and constraint solve instead of two, which XLA compiles once less.
        Returns:
          The initial EnvState.
        """
        from rftf_jax.tasks import symbolic  # the env's only dependency on tasks: the state codes

        k_init, k_fix, k_blocks = jax.random.split(key, 3)
        if init is None:
            codes = jnp.asarray(symbolic.initial_state_codes(), jnp.int32)
            init = codes[jax.random.randint(k_init, (), 0, codes.shape[0])]
        init = jnp.asarray(init, jnp.int32)
        sv = symbolic.STATE_VALUES
        led = (init[symbolic.STATE_KEYS.index("led")] == sv["led"].index(1)).astype(jnp.int32)
        bulb = (init[symbolic.STATE_KEYS.index("lightbulb")] == sv["lightbulb"].index(1)).astype(jnp.int32)
        slider_left = init[symbolic.STATE_KEYS.index("slider")] == sv["slider"].index("left")
        drawer_open = init[symbolic.STATE_KEYS.index("drawer")] == sv["drawer"].index("open")
        loc_codes = init[jnp.asarray([symbolic.STATE_KEYS.index(f"{b}_block") for b in layouts.BLOCKS])]
        region_of_code = np.zeros(len(sv["red_block"]), np.int32)
        for r, name in enumerate(layouts.REGIONS):
            region_of_code[sv["red_block"].index(name)] = r
        regions = jnp.asarray(region_of_code)[loc_codes]

        u = jax.random.uniform(k_fix, (3,))
        slider = jnp.where(slider_left, 0.27 + 0.06 * u[0], 0.03 * u[0])
        drawer = jnp.where(drawer_open, 0.2 + 0.05 * u[1], 0.02 * u[1])
        switch = jnp.where(bulb == 1, 0.075 + 0.025 * u[2], 0.03 * u[2])
        block_pos, block_quat = self._sample_blocks(k_blocks, scene_id, regions)

        qpos = self._qpos0
        qpos = qpos.at[self._arm_qadr].set(jnp.asarray(INITIAL_JOINTS, jnp.float32))
        qpos = qpos.at[self._finger_qadr].set(FINGER_OPEN)
        qpos = qpos.at[self._fixture_qadr].set(jnp.stack([slider, drawer, 0.0, switch]))
        block_q = jnp.concatenate([block_pos, block_quat], axis=-1)  # [3, 7]
        qpos = qpos.at[self._block_qadr[:, None] + np.arange(7)[None]].set(block_q)
        ctrl = jnp.zeros(self._mj_model.nu, jnp.float32)
        ctrl = ctrl.at[:7].set(jnp.asarray(INITIAL_JOINTS, jnp.float32)).at[7].set(FINGER_OPEN)

        m = self.model_for_scene(scene_id)
        data = self._data0.replace(
            qpos=qpos,
            qvel=jnp.zeros_like(self._data0.qvel),
            ctrl=ctrl,
            mocap_pos=self._scene_mocap[scene_id],
        )
        data = mjx.forward(m, data) if forward else mjx.com_pos(m, mjx.kinematics(m, data))
        tcp_pos = data.site_xpos[self._tcp_site]
        tcp_euler = controller.mat_to_euler(data.site_xmat[self._tcp_site].reshape(3, 3))
        last_gripper = jnp.float32(1.0)
        info = self._info(data, led, bulb)
        return EnvState(
            data=data,
            obs=self._obs(data, info, last_gripper),
            info=info,
            scene_id=jnp.asarray(scene_id, jnp.int32),
            target_pos=tcp_pos,
            target_euler=tcp_euler,
            last_gripper=last_gripper,
            button_latched=jnp.bool_(False),
            step=jnp.int32(0),
            diverged=jnp.bool_(False),
        )

    def _sample_blocks(self, key, scene_id, regions, candidates: int = 16):
        """Block poses inside their spawn regions, without overlaps.

        Draws `candidates` layouts at once and keeps the first whose blocks on a shared region keep
        apart by their bounding circles (vectorised rejection sampling).
        Returns: positions [3, 3], quaternions [3, 4].
        """
        k_xy, k_yaw = jax.random.split(key)
        box = self._scene_regions[scene_id][regions]  # [3, 5]
        half = self._scene_block_half[scene_id]  # [3, 3]
        u = jax.random.uniform(k_xy, (candidates, 3, 2))
        x = box[:, 0] + u[..., 0] * (box[:, 1] - box[:, 0])
        y = box[:, 2] + u[..., 1] * (box[:, 3] - box[:, 2])
        yaw = jax.random.uniform(k_yaw, (candidates, 3), minval=-0.5, maxval=0.5)
        radius = jnp.linalg.norm(half[:, :2], axis=-1)
        ok = jnp.ones(candidates, bool)
        for i, j in ((0, 1), (0, 2), (1, 2)):
            dist = jnp.hypot(x[:, i] - x[:, j], y[:, i] - y[:, j])
            ok &= (regions[i] != regions[j]) | (dist > radius[i] + radius[j] + 0.01)
        pick = jnp.argmax(ok)
        z = box[:, 4] + half[:, 2] + 1e-3
        pos = jnp.stack([x[pick], y[pick], z], axis=-1)
        quat = jnp.stack(
            [jnp.cos(0.5 * yaw[pick]), jnp.zeros(3), jnp.zeros(3), jnp.sin(0.5 * yaw[pick])],
            axis=-1,
        )
        return pos, quat

    # ----------------------------------------------------------------------------------------------
    # Step

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One control step (1/30 s, `n_substeps` physics steps).

        Args:
          state: the current EnvState.
          action: [7] cartesian_rel (dx, dy, dz, droll, dpitch, dyaw, gripper) in [-1, 1], or [8] joint
            deltas + gripper in "joint" mode. Gripper < 0 closes, >= 0 opens.
        Returns:
          The next EnvState.
        """
        cfg = self.config
        action = jnp.clip(action, -1.0, 1.0)
        m = self.model_for_scene(state.scene_id)
        d = state.data
        gripper = jnp.where(action[-1] < 0.0, jnp.float32(-1.0), jnp.float32(1.0))
        q = d.qpos[self._arm_qadr]

        if cfg.action_mode == "cartesian":
            tcp = d.site_xpos[self._tcp_site]
            lead = state.target_pos + cfg.pos_scale * action[:3] - tcp
            lead = lead * jnp.minimum(1.0, cfg.max_lead / (jnp.linalg.norm(lead) + 1e-9))
            target_pos = jnp.clip(tcp + lead, jnp.asarray(cfg.workspace_lo), jnp.asarray(cfg.workspace_hi))
            target_euler = state.target_euler + cfg.rot_scale * action[3:6]
            with jax.named_scope("env_ik"):
                q_target = q + self._ik(m, d, target_pos, target_euler)
        else:
            target_pos, target_euler = state.target_pos, state.target_euler
            q_target = d.ctrl[:7] + cfg.joint_scale * action[:7]
        q_target = jnp.clip(q_target, self._joint_lo, self._joint_hi)
        finger = jnp.where(gripper > 0.0, FINGER_OPEN, 0.0)
        d = d.replace(ctrl=jnp.concatenate([q_target, finger[None]]))

        # The named scopes tag the compiled program's ops, so that a profile can say how the step's
        # time splits (`bench/pipeline.py --profile`).
        with jax.named_scope("env_physics"):
            d = jax.lax.fori_loop(0, self.n_substeps, lambda _, x: mjx.step(m, x), d)
        # mjx.step leaves kinematics at the start of its last substep; refresh them so that the
        # observation, the task info and the next IK step agree with qpos.
        with jax.named_scope("env_refresh"):
            d = mjx.com_pos(m, mjx.kinematics(m, d))

        button = d.qpos[self._fixture_qadr[2]]
        pressed = ~state.button_latched & (button >= BUTTON_MIDDLE)
        latched = (state.button_latched | pressed) & (button >= BUTTON_RELEASE)
        led = jnp.where(pressed, 1 - state.info.led, state.info.led)
        bulb = (d.qpos[self._fixture_qadr[3]] > SWITCH_MIDDLE).astype(jnp.int32)
        if cfg.action_mode == "joint":
            target_pos = d.site_xpos[self._tcp_site]
            target_euler = controller.mat_to_euler(d.site_xmat[self._tcp_site].reshape(3, 3))
        with jax.named_scope("env_info_obs"):
            info = self._info(d, led, bulb)
            obs = self._obs(d, info, gripper)
        nxt = state.replace(
            data=d,
            obs=obs,
            info=info,
            target_pos=target_pos,
            target_euler=target_euler,
            last_gripper=gripper,
            button_latched=latched,
            step=state.step + 1,
        )
        # A diverged simulation (seen on an H200 with MJX's JAX implementation, in the first batch
        # of 1024 x 360-step expert episodes) would spread NaN through observations into datasets,
        # values and gradients. It is frozen instead at its last finite state and flagged; its
        # episode counts as a failure (`rollout`, `evaluate`), demonstrations drop it and
        # fine-tuning leaves it out of the loss.
        with jax.named_scope("env_divergence"):
            checked = (d.qpos, d.qvel, *jax.tree.leaves(nxt.obs))
            finite = jnp.all(jnp.stack([jnp.isfinite(x).all() for x in checked]))
            bad = state.diverged | ~finite
            frozen = state.replace(step=state.step + 1, diverged=jnp.bool_(True))
            return where_state(bad, frozen, nxt)

    def _ik(self, m: mjx.Model, d: mjx.Data, target_pos, target_euler) -> jax.Array:
        """[7] joint displacement toward the target pose by damped least squares on MJX's Jacobian,
        clipped to what Franka's joint speed limits allow in one control step."""
        tcp = d.site_xpos[self._tcp_site]
        jacp, jacr = mjx.jac(m, d, tcp, self._tcp_body)  # [nv, 3] each
        jac = jnp.concatenate([jacp[self._arm_dadr].T, jacr[self._arm_dadr].T], axis=0)  # [6, 7]
        rot = d.site_xmat[self._tcp_site].reshape(3, 3)
        err = jnp.concatenate(
            [
                target_pos - tcp,
                controller.rotation_error(controller.euler_to_mat(target_euler), rot),
            ]
        )
        q = d.qpos[self._arm_qadr]
        posture = None
        if self.config.posture_gain > 0:
            posture = self.config.posture_gain * (jnp.asarray(INITIAL_JOINTS, jnp.float32) - q)
        dq = controller.dls_step_within_limits(
            jac,
            err,
            q,
            self._joint_lo,
            self._joint_hi,
            self.config.ik_damping,
            posture,
            passes=self.config.ik_limit_passes,
        )
        limit = jnp.asarray(JOINT_SPEED, jnp.float32) * self.ctrl_dt
        return jnp.clip(dq, -limit, limit)

    # ----------------------------------------------------------------------------------------------
    # Observation and info

    def _info(self, d: mjx.Data, led: jax.Array, bulb: jax.Array) -> SceneInfo:
        fix = d.qpos[self._fixture_qadr]
        block_quat = d.xquat[self._block_body]
        dadr = self._block_dadr[:, None] + np.arange(6)[None]
        block_vel = d.qvel[dadr]
        adr, b, s = self._contact_index
        found = d.sensordata[adr] > 0
        contacts = jnp.zeros((3, len(SURFACES)), bool).at[b, s].max(found)
        return SceneInfo(
            slider=fix[0],
            drawer=fix[1],
            button=fix[2],
            switch=fix[3],
            led=jnp.asarray(led, jnp.int32),
            lightbulb=jnp.asarray(bulb, jnp.int32),
            block_pos=d.xpos[self._block_body],
            block_quat=block_quat,
            block_euler=jax.vmap(controller.quat_to_euler)(block_quat),
            block_linvel=block_vel[:, :3],
            block_angvel=block_vel[:, 3:],
            contacts=contacts,
            tcp_pos=d.site_xpos[self._tcp_site],
            gripper_width=d.qpos[self._finger_qadr].sum(),
            shelf_center_x=d.mocap_pos[self._mount_mocap[2], 0] + SHELF_OFFSET_X,
        )

    def _obs(self, d: mjx.Data, info: SceneInfo, last_gripper: jax.Array) -> Observation:
        tcp_euler = controller.mat_to_euler(d.site_xmat[self._tcp_site].reshape(3, 3))
        robot_obs = jnp.concatenate(
            [
                info.tcp_pos,
                tcp_euler,
                info.gripper_width[None],
                d.qpos[self._arm_qadr],
                jnp.asarray(last_gripper, jnp.float32)[None],
            ]
        )
        scene_obs = jnp.concatenate(
            [
                jnp.stack([info.slider, info.drawer, info.button, info.switch]),
                jnp.stack([info.lightbulb, info.led]).astype(jnp.float32),
                jnp.concatenate([info.block_pos, info.block_euler], axis=-1).reshape(-1),
            ]
        )
        return Observation(
            robot_obs=robot_obs,
            scene_obs=scene_obs,
            layout=d.geom_xpos[self._handle_geom].reshape(-1),
        )


def _f32(x) -> jax.Array:
    """A host array as a float32 device array, cast on the host and copied with `jax.device_put`:
    `jnp.asarray(x, jnp.float32)` of a float64 array casts on the device, and since jax 0.10 even
    `jnp.asarray` of a float32 host array compiles a (trivial) program per shape, dozens at a run's
    start, each a GPU compile."""
    return jax.device_put(np.asarray(x, np.float32))


def _quiet_iteration_warnings(model):
    """Warp prints a line whenever the solver stops at its iteration cap; the XML's small cap is the
    chosen trade-off, so drop those two bits and keep every buffer-overflow warning."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    impl = model.opt._impl
    quiet = int(impl.warn_overflow) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    opt = model.opt.replace(_impl=dataclasses.replace(impl, warn_overflow=quiet))
    return model.replace(opt=opt)


@functools.lru_cache(maxsize=8)
def _cached_env(scenes: str, impl: str, config: EnvConfig) -> PlaytableEnv:
    return PlaytableEnv(scenes, impl, config)
