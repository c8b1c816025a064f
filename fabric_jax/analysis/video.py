"""A short GIF of an MJX rollout for the report: MuJoCo's renderer, headless (EGL, or OSMesa), frames to GIF.

- ``render_poses(poses, cfg=None, size=(240, 320))``: frames (n, H, W, 3) uint8 of the conveyor scene
  with the cube, hand, head and effector at the recorded body poses (n, 4, 7: x, y, z, qw, qx, qy, qz;
  the order of ``fabric_jax.sim.recording``); None, with a log line saying why, where no headless GL
  context can be made (no EGL/OSMesa library, no GPU driver).
- ``assemble_gif(frames, path, fps=8)``: the frames as a looping GIF (Pillow, matplotlib's dependency).
- ``rollout_gif(recording, path, pair=None, task=0, max_frames=60)``: both, from a recording with
  poses (the MJX backend's ``abps_models/rollouts.mcap``); None where it has no poses or no GL.

``MUJOCO_GL`` defaults to ``egl`` here (set before MuJoCo is first imported; an explicit value wins).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

__all__ = ["render_poses", "assemble_gif", "rollout_gif", "BODIES"]

log = logging.getLogger("fabric_jax.analysis.video")
BODIES = ("cube", "hand", "head", "effector")


def assemble_gif(frames, path, fps: float = 8.0) -> Path:
    """Write ``frames`` ((n, H, W, 3) uint8, n >= 1) as a looping GIF at ``fps`` frames per second."""
    from PIL import Image

    a = np.asarray(frames)
    if a.ndim != 4 or a.shape[-1] != 3 or a.shape[0] < 1:
        raise ValueError(f"assemble_gif: frames must be (n >= 1, H, W, 3), got shape {a.shape}")
    if a.dtype != np.uint8:
        raise ValueError(f"assemble_gif: frames must be uint8, got {a.dtype}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"assemble_gif: fps must be > 0, got {fps!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imgs = [Image.fromarray(f) for f in a]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(round(1000 / fps)), loop=0,
                 optimize=False)
    return path


def render_poses(poses, cfg=None, size=(240, 320)):
    """Frames of the scene at each step's body poses (see the module docstring); None without headless GL."""
    p = np.asarray(poses, np.float64)
    if p.ndim != 3 or p.shape[1:] != (len(BODIES), 7):
        raise ValueError(f"render_poses: poses must be (n, {len(BODIES)}, 7), got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("render_poses: poses contain NaN or inf")
    try:
        import mujoco

        from fabric_jax.sim.scene import mj_model

        m = mj_model(cfg)
        d = mujoco.MjData(m)
        renderer = mujoco.Renderer(m, int(size[0]), int(size[1]))
    except Exception as e:  # noqa: BLE001 -- no GL library / context: the report goes on without the video
        log.warning("MJX rollout video skipped: no headless OpenGL context (MUJOCO_GL=%s): %s: %s",
                    os.environ.get("MUJOCO_GL"), type(e).__name__, e)
        return None
    cam = mujoco.MjvCamera()
    cam.lookat[:] = (0.0, 0.0, 0.1)
    cam.distance, cam.azimuth, cam.elevation = 2.2, -90.0, -35.0
    mocap = {b: int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b)]) for b in BODIES[1:]}
    qadr = [int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"cube_{c}")]) for c in "xyz"]
    frames = []
    try:
        for step in p:
            d.qpos[qadr] = step[0, :3]
            for i, b in enumerate(BODIES[1:], start=1):
                d.mocap_pos[mocap[b]] = step[i, :3]
                q = step[i, 3:7]
                d.mocap_quat[mocap[b]] = q / max(np.linalg.norm(q), 1e-12)
            mujoco.mj_forward(m, d)
            renderer.update_scene(d, camera=cam)
            frames.append(np.array(renderer.render(), dtype=np.uint8))
    finally:
        renderer.close()
    return np.stack(frames)


def rollout_gif(recording, path, pair: int | None = None, task: int = 0, max_frames: int = 60, fps: float = 8.0):
    """A GIF of one task of a recording with body poses; None (logged) without poses or headless GL."""
    from fabric_jax.sim.recording import read_recording

    df = read_recording(recording, poses=True)
    cols = [f"pose_{b}_{c}" for b in BODIES for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    if df.empty or not set(cols) <= set(df.columns):
        log.info("MJX rollout video skipped: %s has no body poses (the MJX backend did not run)", recording)
        return None
    pair = int(df.pair.min()) if pair is None else int(pair)
    d = df[(df.pair == pair) & (df.task == task)].sort_values("step").head(int(max_frames))
    if d.empty:
        raise ValueError(f"rollout_gif: {recording} has no steps for pair {pair}, task {task}")
    poses = d[cols].to_numpy(np.float64).reshape(len(d), len(BODIES), 7)
    frames = render_poses(poses)
    if frames is None:
        return None
    return assemble_gif(frames, path, fps=fps)
