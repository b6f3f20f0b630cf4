"""Headless rendering: MP4 frame count and size, contact sheet, layouts, GL backend choice, errors."""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tracemalloc
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.data.motion import Motion
from avatarposer.geometry.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS
from sim_eval import render

REPO = Path(__file__).resolve().parents[1]


def _clip(num_frames=10, fps=30.0, lift=0.0) -> Motion:
    """A standing T-pose that turns slowly about the vertical; ``lift`` raises it [m]."""
    poses = np.zeros((num_frames, 22, 3))
    yaw = Rotation.from_euler("z", np.linspace(0.0, 0.5, num_frames)[:, None])
    poses[:, 0] = (yaw * Rotation.from_matrix(BODY_TO_WORLD)).as_rotvec()
    trans = np.zeros((num_frames, 3))
    trans[:, 2] = 0.95 + lift
    return Motion(poses, trans, NEUTRAL_REST_JOINTS, fps, "test:tpose")


def _read_video(path: Path) -> np.ndarray:
    return np.stack(list(iio.imiter(path)))


def test_render_writes_mp4_with_frame_count_size_and_contact_sheet(tmp_path):
    gt = _clip()
    pred = _clip(lift=0.1)
    out = tmp_path / "clip.mp4"
    sheet = tmp_path / "sheet.png"
    result = render.render_motion(pred, out, gt, width=160, height=120, contact_sheet_path=sheet, sheet_frames=4)
    frames = _read_video(out)
    assert frames.shape == (10, 120, 160, 3)
    assert result.num_frames == 10
    # 4 tiles -> 2 x 2 grid of 160x120 tiles.
    assert iio.imread(sheet).shape[:2] == (240, 320)
    assert frames.std() > 5  # not a blank image
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


def test_error_colours_and_trackers_show(tmp_path):
    """A prediction 10 cm off is drawn yellow-orange; a perfect one green."""
    gt = _clip(num_frames=2)
    with render.MotionRenderer(gt, gt, width=160, height=120) as r:
        r.frame(0)
        good = r.model.geom_rgba[r._pred_geoms].copy()
    with render.MotionRenderer(_clip(num_frames=2, lift=0.1), gt, width=160, height=120) as r:
        r.frame(0)
        bad = r.model.geom_rgba[r._pred_geoms].copy()
        assert r.renderer.scene.ngeom > r.model.ngeom  # tracker boxes added to the scene
    assert np.allclose(good[:, :2], [0.0, 0.8])  # green
    assert np.allclose(bad[:, 0], 0.9) and np.allclose(bad[:, 1], 0.8 * (1 - 0.1 / render.ERROR_RANGE_M) * 2)


def test_video_fps_resamples_by_nearest_frame(tmp_path):
    motion = _clip(num_frames=31, fps=60.0)  # 0.5 s
    result = render.render_motion(motion, tmp_path / "a.mp4", width=64, height=48, fps=20.0)
    assert result.num_frames == 11  # frames at 0, 1/20, ..., 0.5 s
    assert len(_read_video(tmp_path / "a.mp4")) == 11


def test_side_layout_renders_reference_beside(tmp_path):
    gt = _clip(num_frames=2)
    with render.MotionRenderer(gt, gt, layout="side", width=64, height=48) as r:
        r.frame(0)
        d = r.data
        pelvis, gt_pelvis = d.xpos[1], d.xpos[r.model.body("gt_pelvis").id]
        assert np.linalg.norm(pelvis - gt_pelvis) == pytest.approx(render.SIDE_OFFSET_M)


def test_contact_sheet_grid():
    frames = [np.full((4, 6, 3), i, np.uint8) for i in range(5)]
    sheet = render.contact_sheet(frames)
    assert sheet.shape == (8, 18, 3)  # 3 columns, 2 rows
    assert sheet[4, 6, 0] == 4 and sheet[7, 17, 0] == 255  # 5th tile, empty 6th cell


def test_bad_inputs_raise_clear_errors(tmp_path):
    gt = _clip()
    with pytest.raises(ValueError, match="must match"):
        render.render_motion(_clip(num_frames=5), tmp_path / "a.mp4", gt, width=64, height=48)
    with pytest.raises(ValueError, match="layout"):
        render.render_motion(gt, tmp_path / "a.mp4", layout="top")
    with pytest.raises(ValueError, match=r"\.mp4"):
        render.render_motion(gt, tmp_path / "a.avi")
    with pytest.raises(ValueError, match="even"):
        render.render_motion(gt, tmp_path / "a.mp4", width=65)
    r = render.MotionRenderer(gt, width=64, height=48)
    r.close()
    with pytest.raises(RuntimeError, match="after close"):
        r.frame(0)


def test_gl_backend_falls_back_to_egl_without_osmesa():
    backend, message = render.select_gl_backend({}, osmesa_library="NoSuchOSMesa")
    assert backend == "egl" and "falling back to MUJOCO_GL=egl" in message
    assert render.select_gl_backend({"MUJOCO_GL": "egl"}) == ("egl", None)
    assert render.select_gl_backend({}) == ("osmesa", None)  # libosmesa6 is installed here
    assert os.environ["MUJOCO_GL"] == "osmesa"  # and this process renders with it


@pytest.mark.slow
def test_egl_backend_renders_through_the_cli(tmp_path):
    """EGL in a fresh process (MuJoCo picks its backend at import; this process uses OSMesa)."""
    motion = tmp_path / "m.npz"
    _clip(num_frames=3).save(motion)
    out = tmp_path / "m.mp4"
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(REPO)}
    env.pop("PYOPENGL_PLATFORM", None)
    proc = subprocess.run([sys.executable, "-m", "avatarposer.cli", "render", str(motion), "--out", str(out),
                           "--width", "64", "--height", "48"], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "3 frames, 64x48" in proc.stdout
    assert len(_read_video(out)) == 3


@pytest.mark.slow
def test_renders_when_mujoco_was_imported_first_without_mujoco_gl(tmp_path):
    """MuJoCo alone would pick GLFW (needs a display); importing sim_eval.render afterwards still renders."""
    motion = tmp_path / "m.npz"
    _clip(num_frames=2).save(motion)
    script = ("import mujoco, sys; from avatarposer.data.motion import Motion; from sim_eval.render import render_motion; "
              "print(render_motion(Motion.load(sys.argv[1]), sys.argv[2], width=64, height=48).num_frames)")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["PYTHONPATH"] = str(REPO)
    proc = subprocess.run([sys.executable, "-c", script, str(motion), str(tmp_path / "m.mp4")], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "2" and "rendering with osmesa" in proc.stderr


def test_frames_prepared_in_chunks_render_the_same_pixels():
    """Chunks of 3 video frames (recomputed as the renderer reaches them, also backwards) and one chunk agree."""
    gt = _clip(num_frames=40, fps=60.0)
    pred = dataclasses.replace(gt, trans=gt.trans + np.linspace([0, 0, 0], [0.3, 0.1, 0.05], 40))
    for layout in render.LAYOUTS:
        images = []
        for chunk in (3, 1000):
            with render.MotionRenderer(pred, gt, layout=layout, width=64, height=48, fps=20.0, chunk_frames=chunk) as r:
                images.append(np.stack([r.frame(k) for k in (*range(r.num_frames), 2, 10)]))
        assert images[0].std() > 5
        np.testing.assert_array_equal(images[0], images[1])


def test_renderer_memory_is_flat_in_the_clip_length():
    """Setting up and rendering the first and last frame of a 3,000- and a 12,000-frame clip with a reference
    peaks at the same traced memory (the whole-clip arrays took 8 KB a frame)."""
    peaks = []
    for frames in (3_000, 12_000):
        motion = _clip(num_frames=frames)
        tracemalloc.start()
        with render.MotionRenderer(motion, motion, width=16, height=16, fps=30.0, chunk_frames=100) as r:
            r.frame(0)
            r.frame(r.num_frames - 1)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert (peaks[1] - peaks[0]) / 9_000 < 100, [p / 1e6 for p in peaks]
