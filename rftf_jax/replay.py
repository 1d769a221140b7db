"""Replaying a recorded episode: its frames back into MuJoCo states, and pictures of them.

A dataset holds observations, not simulator states, so the replay is kinematic: each frame's arm
joints, finger opening, fixture positions and block poses are written into a native MuJoCo model of
the episode's scene (`PlaytableEnv.mj_model_for`), and `mj_forward` places the bodies. Nothing is
simulated, so what it shows is exactly what was recorded (velocities and contacts aside); the LED
and the lightbulb are drawn lit when the frame says they are.

    python -m rftf_jax.replay --data runs/demos/ABC --episode 3 --out runs/replay/3 [--every 4] [--gif]

Rendering needs an OpenGL context: on a machine without a display set MUJOCO_GL=egl (or osmesa).
Without one, --no-render still writes the replayed states (qpos.npy) and a summary.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from rftf_jax.envs import controller
from rftf_jax.envs.playtable import PlaytableEnv

CAMERA = "static"  # the fixed camera of scenes/playtable.xml
LIT_RGBA = {"led": (0.2, 1.0, 0.2, 1.0), "lightbulb": (1.0, 0.95, 0.4, 1.0)}


def frame_qpos(env: PlaytableEnv, robot_obs: np.ndarray, scene_obs: np.ndarray) -> np.ndarray:
    """qpos [T, nq] of the frames robot_obs [T, 15] and scene_obs [T, 24] (`PlaytableEnv._obs`'s
    layout): the arm's 7 joints, each finger at half the recorded opening, slider, drawer, button
    and switch, and every block's position with the quaternion of its recorded Euler angles."""
    robot_obs, scene_obs = np.asarray(robot_obs, np.float64), np.asarray(scene_obs, np.float64)
    if robot_obs.ndim != 2 or robot_obs.shape[-1] != 15 or scene_obs.shape != (robot_obs.shape[0], 24):
        got = f"{robot_obs.shape}, {scene_obs.shape}"
        raise ValueError(f"expected robot_obs [T, 15] and scene_obs [T, 24], got {got}")
    qpos = np.tile(np.asarray(env.mj_model.qpos0, np.float64), (robot_obs.shape[0], 1))
    qpos[:, env._arm_qadr] = robot_obs[:, 7:14]
    qpos[:, env._finger_qadr] = robot_obs[:, 6:7] / 2.0
    qpos[:, env._fixture_qadr] = scene_obs[:, 0:4]
    blocks = scene_obs[:, 6:24].reshape(-1, 3, 6)
    euler = jnp.asarray(blocks[..., 3:].reshape(-1, 3), jnp.float32)
    quat = np.asarray(jax.vmap(controller.euler_to_quat)(euler), np.float64).reshape(-1, 3, 4)
    for b, adr in enumerate(env._block_qadr):
        qpos[:, adr : adr + 3] = blocks[:, b, :3]
        qpos[:, adr + 3 : adr + 7] = quat[:, b]
    return qpos


def replay(env: PlaytableEnv, episode: dict) -> tuple[mujoco.MjModel, np.ndarray, np.ndarray]:
    """(model of the episode's scene, qpos [T, nq], lamps [T, 2] (lightbulb, led) as recorded) of an
    episode from `data.Dataset.episode`."""
    model = env.mj_model_for(episode["scene"])
    qpos = frame_qpos(env, episode["robot_obs"], episode["scene_obs"])
    return model, qpos, np.asarray(episode["scene_obs"])[:, 4:6] > 0.5


def render(
    model: mujoco.MjModel, qpos: np.ndarray, lamps: np.ndarray | None = None, *, width: int = 320,
    height: int = 240, camera: str = CAMERA,
) -> np.ndarray:  # fmt: skip
    """uint8 [T, height, width, 3] pictures of the states qpos [T, nq] from `camera`; lamps [T, 2]
    (lightbulb, led) colours those geoms lit. Needs an OpenGL context (MUJOCO_GL)."""
    data = mujoco.MjData(model)
    geoms = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("lightbulb", "led")]
    dark = [model.geom_rgba[g].copy() for g in geoms]
    option = mujoco.MjvOption()
    option.geomgroup[3] = 1  # the table top, the blocks and the moving fixture parts are collision geoms
    frames = []
    with mujoco.Renderer(model, height, width) as renderer:
        for t, q in enumerate(qpos):
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            if lamps is not None:
                for g, name, off, on in zip(geoms, ("lightbulb", "led"), dark, lamps[t], strict=True):
                    model.geom_rgba[g] = LIT_RGBA[name] if on else off
            renderer.update_scene(data, camera=camera, scene_option=option)
            frames.append(renderer.render())
    for g, off in zip(geoms, dark, strict=True):
        model.geom_rgba[g] = off
    return np.stack(frames)


def save_pictures(frames: np.ndarray, out: Path, gif: bool = False, fps: int = 10) -> list[Path]:
    """frame_<t>.png per picture (and replay.gif with --gif) with Pillow, which the `plot` extra
    brings; without it a frames.npy. Returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    try:
        from PIL import Image
    except ImportError:
        np.save(out / "frames.npy", frames)
        return [out / "frames.npy"]
    images = [Image.fromarray(f) for f in frames]
    paths = []
    for t, image in enumerate(images):
        paths.append(out / f"frame_{t:04d}.png")
        image.save(paths[-1])
    if gif:
        paths.append(out / "replay.gif")
        images[0].save(paths[-1], save_all=True, append_images=images[1:], duration=1000 // fps, loop=0)
    return paths


def main(argv: list[str] | None = None) -> int:
    from rftf_jax import data
    from rftf_jax.tasks import symbolic

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset directory (`train.py --stage demos`)")
    p.add_argument("--episode", type=int, default=0, help="episode index (negative counts from the end)")
    p.add_argument("--out", required=True, help="directory for the pictures, qpos.npy and replay.json")
    p.add_argument("--every", type=int, default=1, help="keep every k-th frame (the last one always)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--gif", action="store_true", help="also a replay.gif (Pillow)")
    p.add_argument("--no-render", action="store_true", help="only the replayed states, no pictures")
    args = p.parse_args(argv)
    if args.every < 1:
        p.error("--every must be at least 1")
    try:
        ds = data.Dataset.open(args.data)
        ep = ds.episode(args.episode, with_actions=False)
    except (FileNotFoundError, ValueError, IndexError) as err:
        p.error(str(err))
    env = PlaytableEnv("ABCD", "jax")
    model, qpos, lamps = replay(env, ep)
    keep = sorted(set(range(0, len(qpos), args.every)) | {len(qpos) - 1})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "qpos.npy", qpos)
    written = []
    if not args.no_render:
        frames = render(model, qpos[keep], lamps[keep], width=args.width, height=args.height)
        written = [str(x) for x in save_pictures(frames, out, gif=args.gif)]
    summary = {
        "data": str(args.data), "episode": int(args.episode) % ds.num_episodes, "scene": ep["scene"],
        "task": symbolic.TASK_NAMES[ep["task"]], "success": bool(ep["success"]), "frames": len(qpos),
        "rendered": keep if written else [], "files": written,
    }  # fmt: skip
    (out / "replay.json").write_text(json.dumps(summary, indent=1))
    what = f"{len(written)} files" if written else "states only"
    name = f"episode {summary['episode']} ({summary['task']}, scene {ep['scene']})"
    print(f"{name}, success {summary['success']}: {len(qpos)} frames -> {out} ({what})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
