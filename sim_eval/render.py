"""Headless MP4 rendering of SMPL-22 motions on the MuJoCo humanoid of :mod:`mjcf`.

``avatarposer render MOTION [--reference GT] [--layout ghost|side] --out video.mp4``

What a frame shows:

* the motion (the prediction) on the humanoid built from its own skeleton;
* with a reference (the ground truth), a second humanoid in the same scene:
  a translucent blue ghost overlapping the prediction (``layout="ghost"``) or an
  opaque one beside it (``layout="side"``, 1 m to the camera's right);
* with a reference, every predicted body coloured by its joint position error
  against the reference, green (0 cm) to yellow to red (``ERROR_RANGE_M``, 15 cm);
* boxes at the three tracker poses (head cyan, hands magenta) of the reference,
  or of the motion itself when there is no reference: the inputs AvatarPoser sees;
* a camera that follows the pelvis (exponentially smoothed, time constant
  ``CAMERA_SMOOTHING_S``), facing the body's first-frame front at a 3/4 angle.

Video frames are taken at ``fps`` from the motion by nearest frame (no
interpolation). The MP4 (H.264, yuv420p) is written by imageio-ffmpeg's bundled
ffmpeg into a temporary file that replaces ``out`` only when complete.

Rendering backend: ``MUJOCO_GL`` is set to ``osmesa`` (software) before MuJoCo
is imported, unless it is already set. If OSMesa cannot create a context, EGL
(Mesa's llvmpipe or a GPU driver) is used instead and a message says so. If
``mujoco`` was imported earlier with ``MUJOCO_GL`` unset (MuJoCo then picks
GLFW, which needs a display), its ``Renderer`` is pointed at the headless
context instead, with a message.
Speed settings for software GL (see ``benchmarks/bench_render.py``): no
shadows or reflections, no multisampling, no haze, 12x8 capsule tessellation.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import importlib
import math
import os
import sys
import time
from pathlib import Path

from avatarposer.errors import AvatarPoserError


def select_gl_backend(environ=os.environ, osmesa_library: str = "OSMesa") -> tuple[str, str | None]:
    """The ``MUJOCO_GL`` backend to use and, if it is a fallback, a message saying why.

    An explicit ``MUJOCO_GL`` other than ``osmesa`` is kept as it is. Otherwise
    OSMesa is probed by creating (and destroying) a context through ``ctypes``;
    if that fails the answer is ``"egl"``.
    """
    wanted = environ.get("MUJOCO_GL", "osmesa").strip().lower()
    if wanted != "osmesa":
        return wanted, None
    path = ctypes.util.find_library(osmesa_library)
    try:
        lib = ctypes.CDLL(path or f"lib{osmesa_library}.so")
        lib.OSMesaCreateContextExt.restype = ctypes.c_void_p
        lib.OSMesaDestroyContext.argtypes = [ctypes.c_void_p]
        context = lib.OSMesaCreateContextExt(0x1908, 24, 8, 0, None)  # OSMESA_RGBA, depth, stencil, accum bits
        if not context:
            raise OSError("OSMesaCreateContextExt returned NULL")
        lib.OSMesaDestroyContext(context)
    except (OSError, AttributeError) as exc:
        return "egl", f"OSMesa could not create an OpenGL context ({exc}); falling back to MUJOCO_GL=egl"
    return "osmesa", None


def _switch_loaded_mujoco_to_headless_gl() -> None:
    """If ``mujoco`` was imported before this module with ``MUJOCO_GL`` unset (GLFW, which needs a display),
    point its ``Renderer`` at an OSMesa (or EGL) context instead, while no OpenGL platform is loaded yet."""
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # other MuJoCo versions: Renderer creation fails with a clear message instead
        return
    loaded = getattr(getattr(gl_context, "GLContext", None), "__module__", "")
    if "MUJOCO_GL" in os.environ or loaded.startswith(("mujoco.osmesa", "mujoco.egl")) or "OpenGL" in sys.modules:
        return
    backend, message = select_gl_backend({})
    gl_context.GLContext = importlib.import_module(f"mujoco.{backend}").GLContext
    print(f"avatarposer render: mujoco was imported before sim_eval.render with MUJOCO_GL unset; "
          f"rendering with {backend}{f' ({message})' if message else ''}", file=sys.stderr)


if "mujoco" not in sys.modules:
    _backend, _message = select_gl_backend()
    os.environ["MUJOCO_GL"] = _backend
    if _message:
        print(f"avatarposer render: {_message}", file=sys.stderr)
else:
    _switch_loaded_mujoco_to_headless_gl()

import imageio.v3 as iio  # noqa: E402
import imageio_ffmpeg  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import mjcf  # noqa: E402
from avatarposer.atomic import atomic_path  # noqa: E402
from avatarposer.geometry.heading import heading_angle_np  # noqa: E402
from avatarposer.data.motion import Motion  # noqa: E402
from avatarposer.geometry.skeleton import TRACKED_JOINTS  # noqa: E402
from sim_eval.replay import CHUNK_FRAMES, check_motion, poses_to_qpos  # noqa: E402

LAYOUTS = ("ghost", "side")
ERROR_RANGE_M = 0.15  # joint error [m] shown fully red
GHOST_RGBA = (0.3, 0.6, 1.0, 0.3)  # translucent reference in the "ghost" layout
SIDE_RGBA = (0.45, 0.6, 0.85, 1.0)  # opaque reference in the "side" layout
SIDE_OFFSET_M = 1.0  # reference beside the prediction, along the camera's right
TRACKER_RGBA = ((0.0, 0.9, 0.9, 0.9), (0.9, 0.1, 0.9, 0.9), (0.9, 0.1, 0.9, 0.9))  # head, left hand, right hand
TRACKER_HALF_SIZE = (0.03, 0.02, 0.04)  # [m] marker box half sizes (x, y, z of the joint frame)
CAMERA_DISTANCE_M = 3.5
CAMERA_ELEVATION_DEG = -12.0
CAMERA_AZIMUTH_OFFSET_DEG = 30.0  # 3/4 view: turned away from straight in front of the body
CAMERA_SMOOTHING_S = 0.4  # time constant [s] of the camera's pelvis following
_REFERENCE_PREFIX = "gt_"


def _error_rgba(error: np.ndarray) -> np.ndarray:
    """(N,) joint errors [m] -> (N,4) colours: green at 0, yellow at half range, red at ``ERROR_RANGE_M``."""
    t = np.clip(np.asarray(error) / ERROR_RANGE_M, 0.0, 1.0)
    return np.stack([np.minimum(1.0, 2 * t), np.minimum(1.0, 2 * (1 - t)), np.full_like(t, 0.15),
                     np.ones_like(t)], -1) * [0.9, 0.8, 1.0, 1.0]


def _check_reference(motion: Motion, reference: Motion) -> None:
    if reference.num_frames != motion.num_frames or abs(reference.fps - motion.fps) > 1e-6:
        raise AvatarPoserError(f"reference {reference.source or 'motion'!r} has {reference.num_frames} frames at "
                               f"{reference.fps:g} fps but motion {motion.source or 'motion'!r} has "
                               f"{motion.num_frames} at {motion.fps:g} fps: they must match")


def _build_scene(motion: Motion, reference: Motion | None, layout: str, width: int, height: int) -> mujoco.MjModel:
    """The prediction's humanoid plus, with a reference, its humanoid attached with prefix ``gt_``."""
    spec = mjcf.build_humanoid(motion.skeleton)
    if reference is not None:
        ref = mjcf.build_humanoid(reference.skeleton)
        rgba = GHOST_RGBA if layout == "ghost" else SIDE_RGBA
        for geom in ref.geoms:
            geom.rgba = rgba
            geom.contype = geom.conaffinity = 0
        spec.worldbody.add_frame().attach_body(ref.body(mjcf.BODY_NAMES[0]), _REFERENCE_PREFIX, "")
    spec.visual.global_.offwidth = max(width, spec.visual.global_.offwidth)
    spec.visual.global_.offheight = max(height, spec.visual.global_.offheight)
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.quality.numslices = 12
    spec.visual.quality.numstacks = 8
    return spec.compile()


def _heading_azimuth(qpos0: np.ndarray) -> float:
    """MuJoCo camera azimuth [deg] that looks at the front of a body with root quaternion ``qpos0[3:7]``.

    The front is the root's heading (:mod:`avatarposer.geometry.heading`; body +z levelled, body +y up).
    """
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, qpos0[3:7])
    heading = float(heading_angle_np(mat.reshape(3, 3)))
    return math.degrees(math.atan2(-math.sin(heading), -math.cos(heading))) + CAMERA_AZIMUTH_OFFSET_DEG


@dataclasses.dataclass(frozen=True)
class _Block:
    """What video frames ``start:start + len(qpos)`` of a :class:`MotionRenderer` show (arrays per video frame)."""

    start: int
    qpos: np.ndarray  # (n, nq) the motion's qpos
    ref_qpos: np.ndarray | None  # (n, nq) the reference's, moved aside in the "side" layout
    error: np.ndarray | None  # (n, 22) joint position error [m]
    tracker_pos: np.ndarray  # (n, 3, 3) head and hand positions [m]
    tracker_rot: np.ndarray  # (n, 3, 3, 3) and rotations
    camera_target: np.ndarray  # (n, 3) point the camera follows [m]


class MotionRenderer:
    """Renders the frames of a motion (and optional reference) with ``mujoco.Renderer``.

    Use as a context manager or call :meth:`close`. ``frame(k)`` renders video
    frame ``k`` of ``num_frames`` (taken at ``fps`` from the motion). What a frame
    shows (qpos, errors, tracker boxes, camera target) is computed for
    ``chunk_frames`` video frames at a time, as they are rendered, so memory does not
    grow with the clip.

    Args:
        motion: the motion to show (the prediction).
        reference: the ground truth with the same frame count and fps, or None.
        layout: "ghost" (overlapping translucent reference) or "side".
        width, height: image size [pixels].
        fps: video frame rate.
        chunk_frames: video frames prepared at once.
    """

    def __init__(self, motion: Motion, reference: Motion | None = None, *, layout: str = "ghost",
                 width: int = 640, height: int = 480, fps: float = 30.0, chunk_frames: int = CHUNK_FRAMES):
        if layout not in LAYOUTS:
            raise AvatarPoserError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
        if width < 16 or height < 16 or width % 2 or height % 2:
            raise AvatarPoserError(f"width and height must be even and at least 16 pixels, got {width}x{height}")
        if not 1.0 <= fps <= 240.0:
            raise AvatarPoserError(f"fps must be in [1, 240], got {fps}")
        if chunk_frames < 1:
            raise AvatarPoserError(f"chunk_frames must be at least 1, got {chunk_frames}")
        check_motion(motion, chunk_frames=chunk_frames)
        if reference is not None:
            check_motion(reference, chunk_frames=chunk_frames)
            _check_reference(motion, reference)
        self.motion, self.reference, self.layout, self.fps = motion, reference, layout, float(fps)
        self.num_frames = int(math.floor((motion.num_frames - 1) * fps / motion.fps + 1e-6)) + 1
        self._chunk_frames = int(chunk_frames)
        self._block: _Block | None = None
        self.model = _build_scene(motion, reference, layout, width, height)
        self.data = mujoco.MjData(self.model)
        first = poses_to_qpos(motion.poses[:1], motion.trans[:1], motion.rest_joints)
        self._nq = first.shape[1]
        azimuth = _heading_azimuth(first[0])
        self._side = np.zeros(3)
        if reference is not None:
            if layout == "side":
                az = math.radians(azimuth)
                self._side = SIDE_OFFSET_M * np.array([math.sin(az), -math.cos(az), 0.0])
            ref_root = self.model.joint(_REFERENCE_PREFIX + mjcf.ROOT_JOINT).id
            self._ref_adr = int(self.model.jnt_qposadr[ref_root])
        geom_body = self.model.geom_bodyid
        # Predicted bodies 1..22 (the reference's come after them) and their SMPL joints.
        self._pred_geoms = np.flatnonzero((geom_body >= 1) & (geom_body <= len(mjcf.BODY_JOINTS)))
        self._geom_joint = np.asarray(mjcf.BODY_JOINTS)[geom_body[self._pred_geoms] - 1]
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance = CAMERA_DISTANCE_M * motion.skeleton.height / 1.7
        self.camera.elevation = CAMERA_ELEVATION_DEG
        self.camera.azimuth = azimuth
        self._smoothed = np.zeros(3)
        self._last_frame = -1
        self.option = mujoco.MjvOption()
        self.option.sitegroup[:] = 0  # hide the humanoid's sites
        try:
            self.renderer = mujoco.Renderer(self.model, height, width)
        except Exception as exc:  # no display, missing GL library: say what to set
            self.renderer = None
            raise RuntimeError(f"cannot create an OpenGL context for rendering (MUJOCO_GL="
                               f"{os.environ.get('MUJOCO_GL', '')!r}): {exc}. Set MUJOCO_GL=osmesa or egl before "
                               "anything imports mujoco (sim_eval.render does so if it is imported first)") from exc

    def source_frames(self, start: int, stop: int) -> np.ndarray:
        """(stop - start,) the motion frame shown by each of video frames ``start:stop`` (nearest in time)."""
        k = np.arange(start, stop)
        return np.minimum(np.round(k * self.motion.fps / self.fps).astype(int), self.motion.num_frames - 1)

    def _frames(self, k: int) -> _Block:
        """The :class:`_Block` of ``chunk_frames`` video frames that holds frame ``k``."""
        block = self._block
        if block is not None and block.start <= k < block.start + len(block.qpos):
            return block
        start = k - k % self._chunk_frames
        src = self.source_frames(start, min(start + self._chunk_frames, self.num_frames))
        motion = self.motion
        part = Motion(motion.poses[src], motion.trans[src], motion.rest_joints, motion.fps, motion.source)
        qpos = poses_to_qpos(part.poses, part.trans, part.rest_joints)
        pos, rot = part.forward_kinematics()
        target = pos[:, 0]
        ref_qpos = error = None
        if self.reference is not None:
            ref = self.reference
            ref_part = Motion(ref.poses[src], ref.trans[src], ref.rest_joints, ref.fps, ref.source)
            ref_qpos = poses_to_qpos(ref_part.poses, ref_part.trans, ref_part.rest_joints)
            ref_pos, ref_rot = ref_part.forward_kinematics()
            error = np.linalg.norm(pos - ref_pos, axis=-1)  # (n, 22) [m]
            pos, rot = ref_pos, ref_rot  # the trackers shown are the reference's
            if self.layout == "side":
                ref_qpos[:, :3] += self._side
                target = 0.5 * (target + ref_qpos[:, :3])
        tracked = list(TRACKED_JOINTS)
        self._block = _Block(start, qpos, ref_qpos, error, pos[:, tracked], rot[:, tracked], target.copy())
        return self._block

    def __enter__(self) -> "MotionRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Free the OpenGL context; further :meth:`frame` calls raise RuntimeError."""
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()
            self.renderer = None

    def frame(self, k: int) -> np.ndarray:
        """(height, width, 3) uint8 image of video frame ``k``."""
        if self.renderer is None:
            raise RuntimeError("MotionRenderer.frame called after close()")
        if not 0 <= k < self.num_frames:
            raise IndexError(f"video frame {k} out of range [0, {self.num_frames})")
        block = self._frames(k)
        j = k - block.start
        m, d = self.model, self.data
        d.qpos[:self._nq] = block.qpos[j]
        if self.reference is not None:
            d.qpos[self._ref_adr:self._ref_adr + self._nq] = block.ref_qpos[j]
            m.geom_rgba[self._pred_geoms] = _error_rgba(block.error[j, self._geom_joint])
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        self._follow(k, block.camera_target[j])
        self.renderer.update_scene(d, self.camera, self.option)
        scene = self.renderer.scene
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_HAZE):
            scene.flags[flag] = False
        self._add_trackers(scene, block.tracker_pos[j], block.tracker_rot[j])
        return self.renderer.render()

    def _follow(self, k: int, target: np.ndarray) -> None:
        """Move the camera's look-at point towards ``target``, video frame ``k``'s pelvis (exponential smoothing
        over video frames)."""
        if self._last_frame < 0 or k <= self._last_frame:  # first frame, or jumped back: start over
            self._smoothed = target.copy()
        else:
            keep = math.exp(-(k - self._last_frame) / (self.fps * CAMERA_SMOOTHING_S))
            self._smoothed = keep * self._smoothed + (1 - keep) * target
        self._last_frame = k
        self.camera.lookat[:] = self._smoothed

    def _add_trackers(self, scene: mujoco.MjvScene, positions: np.ndarray, rotations: np.ndarray) -> None:
        """Add the (3, 3) tracker ``positions`` [m] with (3, 3, 3) ``rotations`` to ``scene`` as boxes."""
        for p, r, rgba in zip(positions, rotations, TRACKER_RGBA):
            if scene.ngeom >= scene.maxgeom:
                return
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_BOX, np.array(TRACKER_HALF_SIZE),
                                p, r.ravel(), np.array(rgba, dtype=np.float32))
            scene.ngeom += 1


@dataclasses.dataclass(frozen=True)
class RenderResult:
    """What :func:`render_motion` wrote.

    Attributes:
        video: the MP4 path.
        num_frames: video frames written.
        width, height: frame size [pixels].
        fps: video frame rate.
        render_seconds: wall time spent rendering (not encoding) [s].
        contact_sheet: the PNG path, or None.
    """

    video: Path
    num_frames: int
    width: int
    height: int
    fps: float
    render_seconds: float
    contact_sheet: Path | None = None

    @property
    def render_fps(self) -> float:
        """Frames rendered per second of rendering time."""
        return self.num_frames / max(self.render_seconds, 1e-9)


def contact_sheet(frames: list[np.ndarray], columns: int | None = None) -> np.ndarray:
    """Tile equally sized (H,W,3) frames row by row into one image; empty cells are white.

    ``columns`` defaults to ``ceil(sqrt(len(frames)))``.
    """
    if not frames:
        raise AvatarPoserError("contact_sheet needs at least one frame")
    columns = columns or math.ceil(math.sqrt(len(frames)))
    rows = math.ceil(len(frames) / columns)
    h, w, c = frames[0].shape
    sheet = np.full((rows * h, columns * w, c), 255, dtype=np.uint8)
    for n, image in enumerate(frames):
        r, col = divmod(n, columns)
        sheet[r * h:(r + 1) * h, col * w:(col + 1) * w] = image
    return sheet


def render_motion(motion: Motion, out: str | os.PathLike, reference: Motion | None = None, *,
                  layout: str = "ghost", width: int = 640, height: int = 480, fps: float = 30.0,
                  contact_sheet_path: str | os.PathLike | None = None, sheet_frames: int = 12) -> RenderResult:
    """Render ``motion`` (and ``reference``) to an MP4 at ``out``, optionally also a PNG contact sheet.

    Args:
        motion: the motion to show.
        out: output ``.mp4`` path, written atomically.
        reference: ground truth with the same frame count and fps (ghost or side by side, error colours).
        layout: "ghost" or "side".
        width, height: frame size [pixels], even.
        fps: video frame rate; frames are picked from the motion by nearest time.
        contact_sheet_path: if given, a PNG grid of ``sheet_frames`` frames evenly spread over the clip.
        sheet_frames: number of frames in the contact sheet.
    """
    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise AvatarPoserError(f"{out}: the video must be an .mp4 file")
    sheet_path = Path(contact_sheet_path) if contact_sheet_path is not None else None
    if sheet_path is not None and sheet_path.suffix.lower() != ".png":
        raise AvatarPoserError(f"{sheet_path}: the contact sheet must be a .png file")
    if sheet_frames < 1:
        raise AvatarPoserError(f"sheet_frames must be at least 1, got {sheet_frames}")
    with MotionRenderer(motion, reference, layout=layout, width=width, height=height, fps=fps) as renderer:
        sheet_at = set(np.linspace(0, renderer.num_frames - 1, min(sheet_frames, renderer.num_frames)).round()
                       .astype(int).tolist()) if sheet_path else set()
        tiles = []
        render_seconds = 0.0
        with atomic_path(out) as tmp:
            writer = imageio_ffmpeg.write_frames(str(tmp), (width, height), fps=fps, codec="libx264",
                                                 macro_block_size=2, output_params=["-preset", "veryfast"])
            writer.send(None)
            try:
                for k in range(renderer.num_frames):
                    start = time.perf_counter()
                    image = renderer.frame(k)
                    render_seconds += time.perf_counter() - start
                    writer.send(image)
                    if k in sheet_at:
                        tiles.append(image)
            finally:
                writer.close()
        if sheet_path is not None:
            with atomic_path(sheet_path) as tmp:
                iio.imwrite(tmp, contact_sheet(tiles))
        return RenderResult(out, renderer.num_frames, width, height, float(fps), render_seconds, sheet_path)
