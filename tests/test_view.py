"""avatarposer.view and ``avatarposer view``: real viser servers on free ports, a real headless Chromium.

The page tests drive Debian's Chromium over the DevTools protocol (a websocket, no extra packages),
take screenshots, and find the avatar by its colour inside the screen box where the view's camera
projects its joints. Without Chromium they skip (under CI, CI=true, they fail: CI installs it).
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from _chromium import Chromium, find_chromium
from PIL import Image
from scipy.spatial.transform import Rotation

from avatarposer import view
from avatarposer.data.motion import Motion
from avatarposer.geometry.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS, TRACKED_JOINTS

REPO = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT = 1200, 800
COLOR_TOLERANCE = 40  # per channel; edges blend with the background
PAGE_TIMEOUT_S = 120.0  # software WebGL on shared cores is slow; the wait ends as soon as the page is right


def _walk(frames: int = 30, x0: float = -0.8, x1: float = 0.8, y: float = 0.0) -> Motion:
    """An upright arms-down pose gliding along world x from x0 to x1 (feet near z = 0)."""
    poses = np.zeros((frames, 22, 3))
    poses[:, 0] = Rotation.from_matrix(BODY_TO_WORLD).as_rotvec()
    poses[:, 16, 2], poses[:, 17, 2] = -1.2, 1.2  # lower the arms about the body's z
    trans = np.zeros((frames, 3))
    trans[:, 0] = np.linspace(x0, x1, frames)
    trans[:, 1] = y
    trans[:, 2] = 1.12
    return Motion(poses, trans, NEUTRAL_REST_JOINTS.copy(), 30.0, "test:walk")


# ---------------------------------------------------------------- no browser ---
def test_live_view_rejects_bad_shapes_and_closes():
    with view.LiveView(port=0) as live:
        with pytest.raises(view.ViewInputError, match=r"joint_positions must have shape \(22, 3\), got \(21, 3\)"):
            live.update(np.zeros((21, 3)))
        with pytest.raises(view.ViewInputError, match=r"tracker_positions must have shape \(K, 3\)"):
            live.update(np.zeros((22, 3)), np.zeros((3, 4)))
        with pytest.raises(view.ViewInputError, match="tracker_rotations must be .K, 3, 3. with K rows"):
            live.update(np.zeros((22, 3)), np.zeros((3, 3)), np.zeros((2, 3, 3)))
        with pytest.raises(view.ViewInputError, match="None when tracker_positions is None"):
            live.update(np.zeros((22, 3)), None, np.zeros((3, 3, 3)))
        assert live.received_frames == 0
        assert live.url == f"http://127.0.0.1:{live.port}" and live.port > 0
    live.close()  # idempotent
    with pytest.raises(view.ViewClosedError):
        live.update(np.zeros((22, 3)))


def _drawn(live: view.LiveView) -> None:
    """Wait until the drawing thread has taken the last update, and a period more (it draws, then sleeps)."""
    deadline = time.monotonic() + 30.0
    while live._pending is not None and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(2.0 / view.LIVE_DRAW_HZ)


def test_live_view_draws_only_the_newest_pose_at_most_30_hz():
    joints = _walk().forward_kinematics()[0]
    with view.LiveView(port=0) as live:
        start = time.perf_counter()
        for k in range(300):
            live.update(joints[k % 30] + [0.0, 0.0, k * 1e-3], joints[k % 30, list(TRACKED_JOINTS)], None, "ok")
        _drawn(live)
        elapsed = time.perf_counter() - start
        assert live.received_frames == 300
        # The drawer sleeps 1/LIVE_DRAW_HZ after each draw: it cannot have drawn more than this.
        assert 1 <= live.drawn_frames <= 1 + elapsed * view.LIVE_DRAW_HZ
        bones = live._avatar._bones.points  # the bones (parent, child) as sent to the browser
        np.testing.assert_allclose(bones[:, 1], (joints[299 % 30] + [0.0, 0.0, 0.299])[1:], atol=1e-5)
        assert live._trackers._axes.visible and len(live._trackers._axes.batched_positions) == 3

        # A NaN skeleton is not drawn (the last pose stays); NaN trackers are hidden.
        live.update(np.full((22, 3), np.nan), np.full((3, 3), np.nan), np.full((3, 3, 3), np.nan), "lost")
        _drawn(live)
        np.testing.assert_allclose(live._avatar._bones.points, bones)
        assert not live._trackers._axes.visible
        # Degenerate rotations (zero, a reflection) hide their tracker; the drawing thread goes on.
        rotations = np.stack([np.eye(3), np.zeros((3, 3)), np.diag([1.0, 1.0, -1.0])])
        live.update(joints[0], joints[0, list(TRACKED_JOINTS)], rotations, "degraded")
        _drawn(live)
        np.testing.assert_allclose(live._avatar._bones.points[:, 1], joints[0, 1:], atol=1e-5)
        np.testing.assert_allclose(live._trackers._axes.batched_positions, joints[0, [TRACKED_JOINTS[0]]], atol=1e-5)
        assert live._thread.is_alive()


def test_motion_view_frame_play_pause_and_errors():
    motion = _walk()
    with pytest.raises(view.ViewInputError, match="motion must be an avatarposer.data.motion.Motion, got ndarray"):
        view.MotionView(np.zeros((3, 22, 3)), port=0)
    with pytest.raises(view.ViewInputError, match="port must be an integer in"):
        view.MotionView(motion, port=70000)
    with view.MotionView(motion, port=0) as mv:
        assert mv.num_frames == 30 and mv.frame == 0 and not mv.playing
        mv.frame = 12
        assert mv.frame == 12 and mv._slider.value == 12
        with pytest.raises(view.ViewInputError, match=r"frame 30 is outside \[0, 29\]"):
            mv.frame = 30
        mv.play()
        assert mv.playing
        deadline = time.monotonic() + 30.0
        while mv.frame == 12 and time.monotonic() < deadline:
            time.sleep(0.02)
        mv.pause()
        assert mv.frame != 12 and not mv.playing
    with pytest.raises(view.ViewClosedError):
        mv.frame = 3
    with pytest.raises(view.ViewClosedError):
        mv.play()


@pytest.mark.slow
def test_view_command_serves_the_page_and_stops_on_ctrl_c(tmp_path):
    path = _walk().save(tmp_path / "walk.npz")
    bad = subprocess.run([sys.executable, "-m", "avatarposer.cli", "view", str(tmp_path / "missing.npz")],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert bad.returncode == 2 and "missing.npz: no such motion file" in bad.stderr
    proc = subprocess.Popen([sys.executable, "-m", "avatarposer.cli", "view", str(path), "--reference", str(path),
                             "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        url = None
        for line in proc.stdout:
            if line.startswith("avatarposer view:"):
                url = line.split(" on ")[1].split()[0]
                break
        assert url and url.startswith("http://127.0.0.1:"), proc.stderr.read() if proc.poll() is not None else url
        assert "30 frames at 30 fps" in line
        with urllib.request.urlopen(url, timeout=30) as page:
            html = page.read().decode("utf-8", "replace")
        assert page.status == 200 and "<html" in html.lower()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ------------------------------------------------------------- the browser ---
@pytest.fixture(scope="module")
def chromium(tmp_path_factory):
    browser = Chromium(find_chromium(), tmp_path_factory.mktemp("chromium-profile"), WIDTH, HEIGHT)
    yield browser
    browser.close()


def _project(points: np.ndarray, camera) -> np.ndarray:
    """(N,3) world points -> (N,2) pixels (x right, y down) of the page's pinhole camera (vertical fov)."""
    eye, target = np.asarray(camera.position, float), np.asarray(camera.look_at, float)
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = points - eye
    focal = HEIGHT / 2 / np.tan(camera.fov / 2)
    z = d @ forward
    return np.stack([WIDTH / 2 + focal * (d @ right) / z, HEIGHT / 2 - focal * (d @ up) / z], -1)


def _box(joints: np.ndarray, camera, pad: float = 30.0) -> tuple[int, int, int, int]:
    """Screen box (x0, y0, x1, y1) around the projected joints and head dot, padded by ``pad`` pixels."""
    head = joints[15] + view.HEAD_OFFSET_M * (joints[15] - joints[12]) / np.linalg.norm(joints[15] - joints[12])
    px = _project(np.vstack([joints, head + [0, 0, view.HEAD_RADIUS_M]]), camera)
    (x0, y0), (x1, y1) = px.min(0) - pad, px.max(0) + pad
    assert 0 <= x0 and x1 < WIDTH and 0 <= y0 and y1 < HEIGHT, "the test pose must be on screen"
    return int(x0), int(y0), int(np.ceil(x1)), int(np.ceil(y1))


def _mask(image: np.ndarray, color) -> np.ndarray:
    return (np.abs(image.astype(int) - np.asarray(color)) <= COLOR_TOLERANCE).all(-1)


def _count(mask: np.ndarray, box) -> int:
    x0, y0, x1, y1 = box
    return int(mask[y0:y1 + 1, x0:x1 + 1].sum())


def _wait_for_page(browser: Chromium, check, what: str, tmp_path: Path) -> np.ndarray:
    """Screenshots until ``check(image)`` returns None (else a message), or fail with the last one saved."""
    deadline = time.monotonic() + PAGE_TIMEOUT_S
    while True:
        image = browser.screenshot()
        problem = check(image)
        if problem is None:
            return image
        if time.monotonic() > deadline:
            shot = tmp_path / f"{what.replace(' ', '_')}.png"
            Image.fromarray(image).save(shot)
            pytest.fail(f"{what}: {problem} (after {PAGE_TIMEOUT_S:.0f} s; screenshot {shot})")
        time.sleep(0.3)


def _drawn_in(color, box, minimum: int = 150, inside: float = 0.9):
    """A check: at least ``minimum`` pixels of ``color`` in ``box``, and ``inside`` of all of them there."""
    def check(image):
        mask = _mask(image, color)
        n_box, n_all = _count(mask, box), int(mask.sum())
        if n_box < minimum or n_box < inside * n_all:
            return f"{n_box} pixels of {color} in the expected box {box}, {n_all} on the whole page"
        return None
    return check


@pytest.mark.slow
def test_motion_page_draws_the_avatar_and_the_slider_moves_it(chromium, tmp_path):
    motion = _walk()
    reference = _walk(y=0.7)  # the ghost walks 0.7 m beside it
    joints = motion.forward_kinematics()[0]
    ghost = reference.forward_kinematics()[0]
    with view.MotionView(motion, reference, port=0) as mv:
        camera = mv.server.initial_camera
        first, last, ghost_first = _box(joints[0], camera), _box(joints[-1], camera), _box(ghost[0], camera)
        assert first[2] < last[0], "the first and last poses must not overlap on screen"
        chromium.open(mv.url)
        image = _wait_for_page(chromium, _drawn_in(view.AVATAR_COLOR, first), "avatar at frame 0", tmp_path)
        assert _count(_mask(image, view.GHOST_COLOR), ghost_first) >= 100, "the reference ghost is drawn"
        assert _count(_mask(image, view.AVATAR_COLOR), last) == 0

        # Move the page's time slider to the end, as a user would: focus it and press End.
        focus = ("(() => { const s = document.querySelector('[role=slider]');"
                 " if (!s) return false; s.focus(); return document.activeElement === s; })()")
        deadline = time.monotonic() + PAGE_TIMEOUT_S
        while mv.frame != motion.num_frames - 1 and time.monotonic() < deadline:
            if chromium.evaluate(focus):
                chromium.press("End", 35)
            time.sleep(1.0)
        assert mv.frame == motion.num_frames - 1, "the page's time slider did not reach the server"

        before = _count(_mask(image, view.AVATAR_COLOR), first)
        moved = _wait_for_page(chromium, _drawn_in(view.AVATAR_COLOR, last), "avatar at the last frame", tmp_path)
        assert _count(_mask(moved, view.AVATAR_COLOR), first) < 0.1 * before, "the avatar left its first place"
        foreign = [u for u in chromium.requests if not u.startswith((mv.url, "data:", "blob:"))]
        assert chromium.requests and not foreign, "the page loads everything from the view's own server"


@pytest.mark.slow
def test_live_page_shows_each_new_pose(chromium, tmp_path):
    pose = _walk(frames=2, x0=-0.6, x1=0.6)
    joints, rotations = pose.forward_kinematics()
    trackers = list(TRACKED_JOINTS)
    with view.LiveView(port=0) as live:
        camera = live.server.initial_camera
        left, right = _box(joints[0], camera), _box(joints[1], camera)
        assert left[2] < right[0], "the two poses must not overlap on screen"
        live.update(joints[0], joints[0, trackers], rotations[0, trackers], "ok")
        chromium.open(live.url)
        image = _wait_for_page(chromium, _drawn_in(view.AVATAR_COLOR, left), "live pose 1", tmp_path)
        before = _count(_mask(image, view.AVATAR_COLOR), left)

        live.update(joints[1], joints[1, trackers], rotations[1, trackers], "degraded")
        moved = _wait_for_page(chromium, _drawn_in(view.AVATAR_COLOR, right), "live pose 2", tmp_path)
        assert _count(_mask(moved, view.AVATAR_COLOR), left) < 0.1 * before, "the avatar left its first place"
        assert "degraded" in chromium.evaluate("document.body.innerText"), "the page shows the stream status"


@pytest.mark.slow
def test_a_motion_source_holding_script_and_markup_is_shown_as_text(chromium, tmp_path):
    """A ``source`` of ``<iframe srcdoc="<script>...">`` once ran its script in the page."""
    payload = ('<iframe srcdoc="<script>parent.__pwned=1;fetch(\'http://127.0.0.1:9/leak?\'+parent.location)'
               '</script>"></iframe><img src=x onerror="window.__pwned=2"><script>window.__pwned=3</script>'
               '**bold** [link](http://127.0.0.1:9/md)')
    motion = _walk()
    motion = Motion(motion.poses, motion.trans, motion.rest_joints, motion.fps, source=payload)
    with view.MotionView(motion, port=0) as mv:
        chromium.open(mv.url)
        deadline = time.monotonic() + PAGE_TIMEOUT_S
        while not chromium.evaluate("document.body.innerText.includes('frames at')"):
            assert time.monotonic() < deadline, "the page never showed the motion's title"
            time.sleep(0.3)
        time.sleep(1.0)  # time for any injected script or image to run
        text = chromium.evaluate("document.body.innerText")
        pwned = chromium.evaluate("window.__pwned === undefined && document.querySelectorAll('iframe, img[src=x]')"
                                  ".length === 0")
        foreign = [u for u in chromium.requests if not u.startswith((mv.url, "data:", "blob:"))]
    assert pwned, "an element or script from the motion's source made it into the page"
    assert not foreign, f"the page sent requests elsewhere: {foreign}"
    assert "<iframe srcdoc=" in text and "**bold**" in text  # shown as typed


def test_the_view_listens_on_loopback_only(tmp_path):
    with pytest.raises(view.ViewInputError, match="loopback only"):
        view.MotionView(_walk(), host="0.0.0.0", port=0)
