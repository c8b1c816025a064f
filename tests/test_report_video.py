"""The report's MJX rollout GIF: frame assembly (always) and headless MuJoCo rendering (skipped without GL)."""

import numpy as np
import pytest
from PIL import Image

from fabric_jax.analysis.video import BODIES, assemble_gif, render_poses


def test_frames_become_a_looping_gif_with_every_frame(tmp_path):
    frames = np.zeros((5, 24, 32, 3), np.uint8)
    for i in range(5):
        frames[i, :, : 6 * (i + 1)] = (255, 0, 0)  # a red bar growing frame by frame
    path = assemble_gif(frames, tmp_path / "v.gif", fps=10)
    im = Image.open(path)
    assert im.format == "GIF" and im.size == (32, 24) and im.n_frames == 5 and im.info.get("loop") == 0
    im.seek(2)
    rgb = np.asarray(im.convert("RGB"))
    assert (rgb[:, :18] == (255, 0, 0)).all() and (rgb[:, 18:] == 0).all()
    assert im.info["duration"] == 100
    with pytest.raises(ValueError, match="uint8"):
        assemble_gif(frames.astype(float), tmp_path / "x.gif")
    with pytest.raises(ValueError, match="shape"):
        assemble_gif(frames[0], tmp_path / "x.gif")


def test_rendered_frames_follow_the_poses(tmp_path):
    rest = np.zeros((len(BODIES), 7))
    rest[:, 3] = 1.0
    rest[0, :3] = (-0.5, 0.0, 0.025)
    rest[1, :3], rest[2, :3], rest[3, :3] = (0.0, -0.4, 0.1), (0.0, -0.6, 0.45), (0.0, 0.55, 0.3)
    moved = rest.copy()
    moved[0, :3] = (0.4, 0.0, 0.025)  # the cube further down the belt
    frames = render_poses(np.stack([rest, rest, moved]), size=(96, 128))
    if frames is None:
        pytest.skip("no headless OpenGL context for MuJoCo's renderer (MUJOCO_GL=egl/osmesa unavailable)")
    assert frames.shape == (3, 96, 128, 3) and frames.dtype == np.uint8 and frames.std() > 1
    np.testing.assert_array_equal(frames[0], frames[1])
    assert np.abs(frames[2].astype(int) - frames[0]).sum() > 0, "moving the cube changes the picture"
    with pytest.raises(ValueError, match="poses"):
        render_poses(np.zeros((2, 3, 7)))
