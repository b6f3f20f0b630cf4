"""Browser view of an SMPL-22 avatar, built on ``viser`` (its web client ships in the wheel; nothing is downloaded).

API::

    view_motion(motion, reference=None, *, host="127.0.0.1", port=8080) -> None
        Serve a motion's view, print its address, block until Ctrl-C (what ``avatarposer view`` runs).

    MotionView(motion, reference=None, *, host="127.0.0.1", port=8080)
        .url, .port, .server (the viser.ViserServer, to add your own scene nodes)
        .num_frames, .frame (get/set the shown frame, same as the time slider)
        .playing, .play(), .pause(), .wait(), .close(); a context manager

    LiveView(host="127.0.0.1", port=8080)          # for ``avatarposer live serve --view``
        .update(joint_positions, tracker_positions=None, tracker_rotations=None, status="ok", frames=1)
            joint_positions (22,3) [m] world, SMPL order; tracker_positions (K,3) [m] world;
            tracker_rotations (K,3,3) world (device or joint frames, drawn as small axes).
            Thread-safe and cheap (copies the arrays, never waits on the browser): call it every
            frame at any rate. A drawing thread sends the newest pose to the browser at most
            ``LIVE_DRAW_HZ`` times a second; older undrawn poses are dropped.
            Non-finite values are not drawn: a skeleton with NaN keeps the last drawn pose,
            a tracker with NaN or a degenerate rotation (det <= 0) is hidden. Wrong shapes raise
            ``ViewInputError``.
        .url, .port, .server, .received_frames, .drawn_frames, .close(); a context manager

Every view listens on loopback only (``host`` is ``127.0.0.1``, ``::1`` or ``localhost``; any
other address is a ``ViewInputError``): viser's socket checks neither ``Origin`` nor ``Host``, so it
must not be reachable from other machines. Strings from files (a motion's ``source``) and from
streams (a status) are shown as text, escaped (:func:`as_markdown_text`): never as markup.
A ``port`` in use makes viser take the next free one
(``.port`` and ``.url`` tell which); 0 asks the OS for any free port. After ``close()``,
``update()``, ``frame`` and ``play()`` raise ``ViewClosedError``.

What the page shows: the world is z-up, metres; the floor is a grid at z = 0; the avatar is the
SMPL-22 skeleton (bones as lines between each joint and its ``skeleton.PARENTS`` parent, joints as
dots, a larger dot for the head) in ``AVATAR_COLOR``; the tracker markers (head and wrists)
are small coordinate frames (x red, y green, z blue); an optional ground truth is a second
skeleton in ``GHOST_COLOR``. File views have a time slider and a play/pause button.
"""
from __future__ import annotations

import math
import threading
import time
import warnings

import numpy as np
import viser

from .data.motion import Motion
from .errors import AvatarPoserError
from .geometry.heading import heading_angle_np
from .geometry.rotations import matrix_to_quaternion_np
from .geometry.skeleton import HEAD, NUM_JOINTS, PARENTS, TRACKED_JOINTS
from .live.access import is_loopback

# Colours (RGB 0-255); lines and dots are unlit, so the page shows exactly these.
# Both differ from the page's own orange and blue (Mantine's #fd7e14, #228be6) by > 50 in a channel.
AVATAR_COLOR: tuple[int, int, int] = (255, 72, 0)   # the motion / the live avatar: orange-red
GHOST_COLOR: tuple[int, int, int] = (70, 70, 255)   # the ground truth: blue
LIVE_DRAW_HZ = 30.0           # the most poses a LiveView sends to the browser per second
BONE_THICKNESS_M = 0.035      # bone lines, world units
JOINT_RADIUS_M = 0.025        # joint dots (viser's point_size is a dot's radius in world units)
HEAD_RADIUS_M = 0.1           # the head: a dot centred HEAD_OFFSET_M beyond the head joint,
HEAD_OFFSET_M = 0.09          #   along the neck -> head direction
TRACKER_AXES_M = 0.15         # tracker frame axes, length
STATUS_REFRESH_S = 0.5        # how often a LiveView refreshes its "frames received" text

_BONES = np.array([(PARENTS[j], j) for j in range(1, NUM_JOINTS)])  # (21,2) parent, child
_NECK = PARENTS[HEAD]  # 12, the neck


class ViewInputError(AvatarPoserError):
    """Input a view cannot show (wrong array shapes, mismatched motions, a bad port); says what is wrong."""


class ViewClosedError(RuntimeError):
    """The view was closed; make a new one."""


def _check_port(port: int) -> int:
    if isinstance(port, bool) or not isinstance(port, (int, np.integer)) or not 0 <= int(port) <= 65535:
        raise ViewInputError(f"port must be an integer in [0, 65535], got {port!r}")
    return int(port)


def as_markdown_text(text: str, limit: int = 200) -> str:
    """``text`` (at most ``limit`` characters) escaped for viser's Markdown: shown as typed, never as
    HTML or Markdown (a motion's ``source`` holding ``<iframe srcdoc=...>`` shows those characters)."""
    text = str(text)
    if len(text) > limit:
        text = text[:limit - 1] + "\u2026"
    text = text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")
    text = "".join("\\" + c if c in _MARKDOWN_SPECIAL else c for c in text)
    return " ".join(text.split())  # no line breaks: one line, no Markdown blocks


_MARKDOWN_SPECIAL = frozenset("\\`*_{}[]()#+-.!|~:'")


def _start_server(host: str, port: int, label: str) -> viser.ViserServer:
    """A z-up viser server with a floor grid at z = 0 and no fog (it would wash out the avatar's colour)."""
    if not is_loopback(str(host)):
        raise ViewInputError(f"the browser view listens on loopback only (127.0.0.1, ::1, localhost), got "
                             f"host {str(host)[:60]!r}: its socket checks neither Origin nor Host")
    server = viser.ViserServer(host=host, port=_check_port(port), label=label, verbose=False)
    server.scene.set_up_direction("+z")
    server.scene.configure_fog(near=0.0, far=1.0, enabled=False)
    server.gui.configure_theme(show_share_button=False)  # sharing needs a tunnel to the internet
    server.scene.add_grid("/floor", plane="xy", infinite_grid=True, cell_size=0.5, section_size=1.0,
                          fade_distance=40.0, position=(0.0, 0.0, 0.0))
    return server


def _url(server: viser.ViserServer) -> str:
    host = server.get_host()
    if host in ("", "0.0.0.0", "::"):
        host = "127.0.0.1"
    if ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{server.get_port()}"


class _ServedView:
    """What both views share: the viser server, its address, and an idempotent :meth:`close`
    (also as a context manager). Subclasses set ``_server``, ``_lock``, ``_closed`` and stop
    their own threads in ``_stop_threads``."""

    _server: viser.ViserServer

    @property
    def server(self) -> viser.ViserServer:
        """The viser server, to add your own scene nodes."""
        return self._server

    @property
    def port(self) -> int:
        """The port served on (the one viser took when ``port`` was in use or 0)."""
        return self._server.get_port()

    @property
    def url(self) -> str:
        """The page's address, e.g. ``http://127.0.0.1:8080``."""
        return _url(self._server)

    def close(self) -> None:
        """Stop the view's threads and the server. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop_threads()
        self._server.stop()

    def _stop_threads(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Skeleton:
    """Scene nodes of one SMPL-22 skeleton: bones, joint dots, a head dot."""

    def __init__(self, scene, name: str, color: tuple[int, int, int], joints: np.ndarray):
        self._bones = scene.add_line_segments(f"{name}/bones", self._segments(joints), color,
                                              thickness=BONE_THICKNESS_M, thickness_units="world")
        self._joints = scene.add_point_cloud(f"{name}/joints", joints.astype(np.float32), color,
                                             point_size=JOINT_RADIUS_M, point_shape="circle",
                                             point_shading="flat", precision="float32")
        self._head = scene.add_point_cloud(f"{name}/head", self._head_centre(joints), color,
                                           point_size=HEAD_RADIUS_M, point_shape="circle",
                                           point_shading="flat", precision="float32")

    @staticmethod
    def _segments(joints: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(joints[_BONES], dtype=np.float32)  # (21,2,3)

    @staticmethod
    def _head_centre(joints: np.ndarray) -> np.ndarray:
        up = joints[HEAD] - joints[_NECK]
        norm = float(np.linalg.norm(up))
        up = up / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])
        return (joints[HEAD] + HEAD_OFFSET_M * up).astype(np.float32)[None]

    def show(self, joints: np.ndarray) -> None:
        """Move to ``joints`` (22,3) [m] world."""
        self._bones.points = self._segments(joints)
        self._joints.points = joints.astype(np.float32)
        self._head.points = self._head_centre(joints)

    @property
    def visible(self) -> bool:
        return self._bones.visible

    @visible.setter
    def visible(self, value: bool) -> None:
        for node in (self._bones, self._joints, self._head):
            node.visible = bool(value)


class _Trackers:
    """Small coordinate frames at tracker poses (any number K, instanced)."""

    def __init__(self, scene, name: str):
        self._axes = scene.add_batched_axes(name, np.array([[1.0, 0.0, 0.0, 0.0]]), np.zeros((1, 3)),
                                            axes_length=TRACKER_AXES_M, axes_radius=0.008, visible=False)

    def show(self, positions: np.ndarray | None, wxyz: np.ndarray | None) -> None:
        """Frames at ``positions`` (K,3) [m] with orientations ``wxyz`` (K,4); rows with NaN are hidden."""
        if positions is None:
            self._axes.visible = False
            return
        if wxyz is None:
            wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (len(positions), 1))
        keep = np.isfinite(positions).all(1) & np.isfinite(wxyz).all(1)
        if not keep.any():
            self._axes.visible = False
            return
        self._axes.batched_positions = positions[keep].astype(np.float32)
        self._axes.batched_wxyzs = wxyz[keep].astype(np.float32)
        self._axes.visible = True


class MotionView(_ServedView):
    """A served view of a motion file: avatar, tracker frames, optional ground-truth ghost, time slider.

    Args:
        motion: the motion to show (its world joints come from ``Motion.forward_kinematics``).
        reference: optional ground truth drawn as a ghost, matched by time (nearest frame at its fps).
        host, port: where to listen (see the module docstring).
    """

    def __init__(self, motion: Motion, reference: Motion | None = None, *, host: str = "127.0.0.1",
                 port: int = 8080):
        if not isinstance(motion, Motion):
            raise ViewInputError(f"motion must be an avatarposer.data.motion.Motion, got {type(motion).__name__}")
        if reference is not None and not isinstance(reference, Motion):
            raise ViewInputError(f"reference must be a Motion or None, got {type(reference).__name__}")
        self._motion = motion
        positions, rotations = motion.forward_kinematics()
        self._positions = positions                                           # (T,22,3)
        self._tracker_wxyz = matrix_to_quaternion_np(rotations[:, list(TRACKED_JOINTS)])  # (T,3,4)
        self._ref_positions = None
        if reference is not None:
            self._ref_positions = reference.forward_kinematics()[0]
            times = np.arange(motion.num_frames) / motion.fps
            self._ref_index = np.minimum(np.round(times * reference.fps).astype(int), reference.num_frames - 1)

        self._lock = threading.RLock()
        self._closed = False
        self._frame = 0
        self._playing = threading.Event()
        self._stop = threading.Event()
        self._server = _start_server(host, port, label="avatarposer view")
        scene, gui = self._server.scene, self._server.gui
        self._set_camera()

        self._ghost = None
        if self._ref_positions is not None:
            self._ghost = _Skeleton(scene, "/reference", GHOST_COLOR, self._ref_positions[self._ref_index[0]])
        self._avatar = _Skeleton(scene, "/avatar", AVATAR_COLOR, positions[0])
        self._trackers = _Trackers(scene, "/trackers")

        title = as_markdown_text(motion.source or "motion")
        gui.add_markdown(f"**{title}**  \n{motion.num_frames} frames at {motion.fps:g} fps"
                         + ("  \nblue: reference" if reference is not None else ""))
        last = max(motion.num_frames - 1, 0)
        self._slider = gui.add_slider("frame", min=0, max=last, step=1, initial_value=0,
                                      disabled=motion.num_frames < 2)
        self._time = gui.add_markdown(self._time_text(0))
        self._button = gui.add_button("Play", disabled=motion.num_frames < 2)
        if self._ghost is not None:
            self._ghost_box = gui.add_checkbox("show reference", True)
            self._ghost_box.on_update(lambda _: setattr(self._ghost, "visible", self._ghost_box.value))
        self._slider.on_update(lambda _: self._draw(int(self._slider.value)))
        self._button.on_click(lambda _: self.pause() if self._playing.is_set() else self.play())
        self._draw(0)
        self._player = threading.Thread(target=self._play_loop, name="avatarposer-view-player", daemon=True)
        self._player.start()

    # ---------------------------------------------------------------- API ---
    @property
    def num_frames(self) -> int:
        """Frames of the motion."""
        return self._motion.num_frames

    @property
    def frame(self) -> int:
        """The frame shown (0-based); setting it moves the time slider in every open page."""
        return self._frame

    @frame.setter
    def frame(self, index: int) -> None:
        self._check_open()
        index = int(index)
        if not 0 <= index < self.num_frames:
            raise ViewInputError(f"frame {index} is outside [0, {self.num_frames - 1}]")
        self._slider.value = index  # a changed value draws through the slider's callback
        if self._frame != index:
            self._draw(index)

    @property
    def playing(self) -> bool:
        """True while playing."""
        return self._playing.is_set()

    def play(self) -> None:
        """Play at the motion's fps from the current frame, looping."""
        self._check_open()
        if self.num_frames > 1:
            self._button.label = "Pause"
            self._playing.set()

    def pause(self) -> None:
        """Stop playing at the current frame."""
        self._check_open()
        self._playing.clear()
        self._button.label = "Play"

    def wait(self) -> None:
        """Block until :meth:`close` is called from another thread (or Ctrl-C)."""
        while not self._stop.wait(0.5):
            pass

    def _stop_threads(self) -> None:
        self._playing.clear()
        self._stop.set()
        self._player.join(timeout=5.0)

    # ----------------------------------------------------------- internals ---
    def _check_open(self) -> None:
        if self._closed:
            raise ViewClosedError("this MotionView is closed")

    def _time_text(self, index: int) -> str:
        return f"t = {index / self._motion.fps:.2f} s of {self._motion.duration:.2f} s"

    def _draw(self, index: int) -> None:
        with self._lock:
            if self._closed:
                return
            index = min(max(index, 0), self.num_frames - 1)
            self._frame = index
            with self._server.atomic():
                self._avatar.show(self._positions[index])
                self._trackers.show(self._positions[index, list(TRACKED_JOINTS)], self._tracker_wxyz[index])
                if self._ghost is not None:
                    self._ghost.show(self._ref_positions[self._ref_index[index]])
                self._time.content = self._time_text(index)

    def _play_loop(self) -> None:
        """While playing, advance the slider by wall-clock time x fps, drawing at most 30 times a second."""
        period = 1.0 / min(self._motion.fps, LIVE_DRAW_HZ)
        position = None  # fractional frame
        last = time.perf_counter()
        while not self._stop.is_set():
            if not self._playing.wait(0.2):
                position = None
                continue
            now = time.perf_counter()
            if position is None or int(position) != self._frame:  # started, or the slider was moved
                position, last = float(self._frame), now
            position = (position + (now - last) * self._motion.fps) % self.num_frames
            last = now
            with self._lock:
                if self._closed or not self._playing.is_set():
                    continue
                self._slider.value = int(position)
            self._stop.wait(period)

    def _set_camera(self) -> None:
        """Look at the middle of everything the motion (and reference) covers, from its first frame's front."""
        pts = self._positions.reshape(-1, 3)
        if self._ref_positions is not None:
            pts = np.concatenate([pts, self._ref_positions.reshape(-1, 3)])
        lo, hi = pts.min(0), pts.max(0)
        centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, max((lo[2] + hi[2]) / 2, 0.5)])
        extent = max(float(np.linalg.norm(hi[:2] - lo[:2])), float(hi[2] - min(lo[2], 0.0)), 1.0)
        # The camera is 30 degrees off the front of the first frame's root (its heading, heading.py).
        heading = float(heading_angle_np(self._motion.local_rotmats()[0, 0])) - math.radians(30.0)
        fov = self._server.initial_camera.fov
        distance = max(3.0, 0.9 * extent / math.tan(fov / 2))
        eye = centre + distance * np.array([math.cos(heading), math.sin(heading), 0.25])
        self._server.initial_camera.position = tuple(eye)
        self._server.initial_camera.look_at = tuple(centre)
        self._server.initial_camera.up = (0.0, 0.0, 1.0)


def view_motion(motion: Motion, reference: Motion | None = None, *, host: str = "127.0.0.1",
                port: int = 8080) -> None:
    """Serve a :class:`MotionView` of ``motion`` (and a ``reference`` ghost), print its address, block until Ctrl-C."""
    with MotionView(motion, reference, host=host, port=port) as view:
        print(f"avatarposer view: {motion.source or 'motion'} ({motion.num_frames} frames at {motion.fps:g} fps) "
              f"on {view.url} - Ctrl-C to stop", flush=True)
        try:
            view.wait()
        except KeyboardInterrupt:
            pass


class LiveView(_ServedView):
    """A served live view: call :meth:`update` with each new pose (see the module docstring)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080):
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._closed = False
        self._pending = None
        self._received = 0
        self._drawn = 0
        self._server = _start_server(host, port, label="avatarposer live")
        self._server.initial_camera.position = (1.8, -3.2, 1.6)
        self._server.initial_camera.look_at = (0.0, 0.0, 0.9)
        self._server.initial_camera.up = (0.0, 0.0, 1.0)
        self._avatar = _Skeleton(self._server.scene, "/avatar", AVATAR_COLOR, np.zeros((NUM_JOINTS, 3)))
        self._avatar.visible = False
        self._trackers = _Trackers(self._server.scene, "/trackers")
        self._status = self._server.gui.add_markdown("waiting for poses")
        self._thread = threading.Thread(target=self._draw_loop, name="avatarposer-liveview", daemon=True)
        self._thread.start()

    @property
    def received_frames(self) -> int:
        """Number of stream frames received so far (the ``frames`` of every :meth:`update`)."""
        return self._received

    @property
    def drawn_frames(self) -> int:
        """Number of poses sent to the browser so far (at most ``LIVE_DRAW_HZ`` per second)."""
        return self._drawn

    def update(self, joint_positions, tracker_positions=None, tracker_rotations=None, status: str = "ok",
               frames: int = 1) -> None:
        """Queue a pose to draw; the newest replaces an undrawn one.

        Args:
            joint_positions: (22,3) [m] world joint positions, SMPL order.
            tracker_positions: (K,3) [m] world, or None to hide the tracker frames.
            tracker_rotations: (K,3,3) world rotations of those trackers, or None (frames drawn axis-aligned).
            status: a short word shown in the page, e.g. the stream's ``ok``/``degraded``/``lost``/``reset``.
            frames: the stream frames this pose answers (a live server answers overtaken frames with the
                newest one's pose): the page's "frames/s received" counts frames, not poses.
        """
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
            raise ViewInputError(f"frames must be a positive integer, got {frames!r}")
        if self._closed:
            raise ViewClosedError("this LiveView is closed")
        joints = np.array(joint_positions, dtype=np.float64)
        if joints.shape != (NUM_JOINTS, 3):
            raise ViewInputError(f"joint_positions must have shape (22, 3), got {joints.shape}")
        positions = None
        if tracker_positions is not None:
            positions = np.array(tracker_positions, dtype=np.float64)
            if positions.ndim != 2 or positions.shape[1] != 3:
                raise ViewInputError(f"tracker_positions must have shape (K, 3), got {positions.shape}")
        if tracker_rotations is not None:
            rotations = np.array(tracker_rotations, dtype=np.float64)
            if positions is None or rotations.shape != (len(positions), 3, 3):
                want = "(K, 3, 3) with K rows of tracker_positions" if positions is not None else \
                    "None when tracker_positions is None"
                raise ViewInputError(f"tracker_rotations must be {want}, got shape {rotations.shape}")
        else:
            rotations = None
        with self._lock:  # rotations become quaternions on the drawing thread, off the caller's clock
            self._pending = (joints, positions, rotations, str(status))
            self._received += int(frames)
        self._wake.set()

    def _stop_threads(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5.0)

    def _draw_loop(self) -> None:
        period = 1.0 / LIVE_DRAW_HZ
        status_at, received_at, rate, idle_shown, status = time.perf_counter(), 0, 0.0, True, "waiting"
        while True:
            self._wake.wait(STATUS_REFRESH_S)
            if self._stop.is_set():
                return
            self._wake.clear()
            with self._lock:
                frame, self._pending = self._pending, None
                received = self._received
            now = time.perf_counter()
            if now - status_at >= STATUS_REFRESH_S:
                rate = (received - received_at) / (now - status_at)
                status_at, received_at = now, received
            if frame is None:
                if not idle_shown and rate == 0.0:
                    self._status.content = f"**{as_markdown_text(status)}**  \nno poses for {STATUS_REFRESH_S:g} s"
                    idle_shown = True
                continue
            joints, positions, rotations, status = frame
            try:
                self._show(joints, positions, rotations, status, rate)
            except Exception as exc:  # keep drawing later poses; the caller's stream must not notice
                warnings.warn(f"LiveView could not draw a pose: {exc!r}", RuntimeWarning)
            idle_shown = False
            self._drawn += 1
            self._stop.wait(period)

    def _show(self, joints, positions, rotations, status: str, rate: float) -> None:
        wxyz = None
        if rotations is not None:  # a NaN or degenerate (det <= 0) rotation hides its tracker
            wxyz = np.full((len(rotations), 4), np.nan)
            good = np.isfinite(rotations).all((1, 2))
            good[good] = np.linalg.det(rotations[good]) > 1e-6
            if good.any():
                wxyz[good] = matrix_to_quaternion_np(rotations[good])
        with self._server.atomic():
            if np.isfinite(joints).all():
                self._avatar.show(joints)
                self._avatar.visible = True
            self._trackers.show(positions, wxyz)
            self._status.content = f"**{as_markdown_text(status)}**  \n{rate:.0f} frames/s received"
