"""The WebXR page (avatarposer.live.xr, xr_page/) and ``live serve --tls`` (avatarposer.live.tls).

The page test runs the real page in headless Chromium on Meta's Immersive Web Emulation Runtime
(npm ``iwer``, installed by scripts/test.sh into .test-deps/, never shipped): an emulated Quest 3
whose headset and controllers follow a real clip's head and wrist device poses (Bandai Namco
mocap, ``devices.joint_to_device_poses('webxr', ...)``, the controllers placed so that their GRIP
space carries the wrist device pose). The page streams them to a real server and draws the
replies; the test compares them with ``live replay`` sending the same frames. Without Chromium
or iwer it skips; under CI (CI=true) it fails.
"""
from __future__ import annotations

import asyncio
import datetime
import hashlib
import http.client
import json
import os
import signal
import ssl
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from _chromium import Chromium, find_chromium, skip_or_fail
from PIL import Image
from scipy.spatial.transform import Rotation
from websockets.asyncio.client import connect
from websockets.asyncio.server import serve
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as sync_connect

from avatarposer.headset import devices
from avatarposer.headset.calibration import Calibration
from avatarposer.headset.features import TrackerSignals
from avatarposer.geometry.fk import forward_kinematics_np
from avatarposer.live import tls
from avatarposer.live.replay import ReplayFrames, prepare_frames, replay_frames
from avatarposer.live.server import BackgroundServer, LiveServer
from avatarposer.live.xr import CONTENT_SECURITY_POLICY, xr_http_handler
from avatarposer.learn.checkpoint import load_checkpoint
from avatarposer.data.retarget import retarget_bvh
from avatarposer.geometry.rotations import axis_angle_to_matrix_np

REPO = Path(__file__).resolve().parents[1]
IWER_VERSION = "2.5.0"  # scripts/test.sh pins the same
IWER = REPO / ".test-deps" / "node_modules" / "iwer"
WIDTH, HEIGHT = 480, 320
CLIP, START_S, SECONDS = "walk_normal_001", 0.5, 6.0  # a real walk from its first steps
STREAM_FRAMES = 60  # the drive stops (holds its pose) once the page has sent this many frames, or at the clip's end
MIN_COMPARED = 15  # frames answered without a drop in both runs
DRIVE_RATE = 90.0  # [Hz] the clip's device poses, resampled
WAIT_S = 120.0  # software WebGL on shared cores is slow; each wait ends as soon as the page is there
AVATAR_COLOR = (0xFF, 0x8A, 0x1F)  # xr.js AVATAR_COLOR
COLOR_TOLERANCE = 40
MARKUP = '<img src="/xss-img" onerror="window.__pwned=1"><script>window.__pwned=2</script><b>bold</b>'

# Runs in the page before its own scripts (after IWER's build): an emulated Quest 3 with Touch Plus
# controllers, and a driver that sets the headset and controller poses from window.__drive.poses
# (per sample: head, left target ray, right target ray as [px, py, pz, qx, qy, qz, qw]) at the
# browser's animation-frame times, before IWER builds each XR frame.
DRIVER = """
(() => {
  const device = new IWER.XRDevice(IWER.metaQuest3, { stereoEnabled: false, visibilityMask: null });
  device.installRuntime({ forceInstall: true });
  // IWER marks every pose of its spaces emulatedPosition (XRSpace's private 'emulated' flag); a tracked Quest
  // controller reports false, and the page sends an emulated (untracked) position as lost. Tracked here:
  for (const side of ['left', 'right']) {
    const grip = device.controllers[side].inputSource.gripSpace;
    for (const key of Object.getOwnPropertySymbols(grip)) if (grip[key] && 'emulated' in grip[key]) grip[key].emulated = false;
  }
  const drive = { poses: null, rate: 90, t0: null, index: -1, done: false, device };
  const apply = (k) => {
    const [h, l, r] = drive.poses[k];
    device.position.set(h[0], h[1], h[2]); device.quaternion.set(h[3], h[4], h[5], h[6]);
    device.controllers.left.position.set(l[0], l[1], l[2]); device.controllers.left.quaternion.set(l[3], l[4], l[5], l[6]);
    device.controllers.right.position.set(r[0], r[1], r[2]); device.controllers.right.quaternion.set(r[3], r[4], r[5], r[6]);
  };
  drive.load = (poses, rate) => { drive.poses = poses; drive.rate = rate; apply(0); };
  drive.start = () => { drive.t0 = performance.now(); };
  drive.hold = () => { drive.done = true; };  // keep the pose applied last
  const raf = window.requestAnimationFrame.bind(window);
  window.requestAnimationFrame = (callback) => raf((t) => {
    if (drive.poses && drive.t0 !== null && !drive.done) {
      const k = Math.min(Math.round((performance.now() - drive.t0) / 1000 * drive.rate), drive.poses.length - 1);
      if (k !== drive.index) { drive.index = k; apply(k); }
      drive.done = k === drive.poses.length - 1;
    }
    callback(t);
  });
  window.__drive = drive;
})();
"""


# -------------------------------------------------------------------------------------- no browser ---
@pytest.fixture(scope="module")
def predictor():
    return load_checkpoint("default")


def _request(port: int, path: str, headers: dict | None = None) -> tuple[int, dict, bytes]:
    """A raw GET (``path`` sent exactly as given, no normalisation)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.putrequest("GET", path, skip_host=True, skip_accept_encoding=True)
    for key, value in {"Host": f"127.0.0.1:{port}", **(headers or {})}.items():
        conn.putheader(key, value)
    conn.endheaders()
    response = conn.getresponse()
    body = response.read()
    conn.close()
    return response.status, {k.lower(): v for k, v in response.getheaders()}, body


def test_the_page_and_its_assets_are_served_with_their_types_and_policy(predictor):
    with BackgroundServer(LiveServer(predictor, port=0, http_handler=xr_http_handler())) as running:
        port = running.server.port
        status, headers, body = _request(port, "/xr")
        assert status == 200 and headers["content-type"] == "text/html; charset=utf-8"
        assert headers["content-security-policy"] == CONTENT_SECURITY_POLICY
        assert "script-src 'self'" in CONTENT_SECURITY_POLICY and "connect-src 'self'" in CONTENT_SECURITY_POLICY
        assert headers["x-content-type-options"] == "nosniff"
        assert b'<script type="module" src="/xr/xr.js">' in body and b"Enter VR" in body
        assert _request(port, "/xr/?x=1")[2] == body  # the query is ignored
        for path, mime in [("/xr/xr.js", "text/javascript"), ("/xr/avatar.js", "text/javascript"),
                           ("/xr/xr.css", "text/css"), ("/xr/three/three.module.min.js", "text/javascript"),
                           ("/xr/three/three.core.min.js", "text/javascript"), ("/xr/three/LICENSE", "text/plain")]:
            status, headers, body = _request(port, path)
            assert status == 200 and headers["content-type"].startswith(mime), path
            assert int(headers["content-length"]) == len(body) > 0
        assert b"Copyright" in _request(port, "/xr/three/LICENSE")[2]
        status, headers, _ = _request(port, "/")
        assert status == 302 and headers["location"] == "/xr"
        # Nothing outside the page's own files, however the path is spelled.
        for path in ["/xr/../avatarposer/live/xr.py", "/xr/../../pyproject.toml", "/xr/%2e%2e/xr.py",
                     "/xr/three/../../xr.py", "/xr/..%2fxr.py", "/xr//xr.js", "/xr/xr.js/", "/xr/.hidden",
                     "/xr/three", "/xr/README.md/..", "/xr.py", "/xr/%00", "/etc/passwd"]:
            assert _request(port, path)[0] == 404, path


def test_the_page_is_refused_from_a_foreign_origin_and_allowed_from_its_own(predictor):
    with BackgroundServer(LiveServer(predictor, port=0, http_handler=xr_http_handler())) as running:
        port = running.server.port
        for origin in ["http://evil.example", "null", f"http://evil.example:{port}", f"https://127.0.0.1:{port}"]:
            assert _request(port, "/xr", {"Origin": origin})[0] == 403, origin
            with pytest.raises(InvalidStatus, match="403"):
                sync_connect(f"ws://127.0.0.1:{port}/", origin=origin, open_timeout=30).close()
        assert _request(port, "/xr", {"Host": f"evil.example:{port}"})[0] == 403  # DNS rebinding
        assert _request(port, "/xr/xr.js", {"Origin": f"http://127.0.0.1:{port}"})[0] == 200  # a module fetch
        for origin in [f"http://127.0.0.1:{port}", f"http://localhost:{port}"]:
            with sync_connect(f"ws://127.0.0.1:{port}/", origin=origin, open_timeout=30) as ws:
                ws.send(json.dumps({"type": "hello", "convention": "webxr", "rate": 72}))
                assert json.loads(ws.recv(timeout=30))["type"] == "ready"
        assert running.server.refused == 9  # 4 origins x (page, socket) + the host


def test_tls_certificate_is_made_once_kept_private_and_reused(tmp_path):
    folder = tmp_path / "tls"
    cert = tls.ensure_certificate(folder)
    assert cert.created and cert.cert_path == folder / "cert.pem" and cert.key_path == folder / "key.pem"
    assert (os.stat(cert.key_path).st_mode & 0o777) == 0o600 and (os.stat(folder).st_mode & 0o777) == 0o700
    assert {"localhost", "127.0.0.1", "::1"} <= set(cert.hosts) and set(tls.lan_addresses()) <= set(cert.hosts)
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding

    pem = cert.cert_path.read_bytes()
    der = x509.load_pem_x509_certificate(pem).public_bytes(Encoding.DER)
    assert cert.fingerprint == ":".join(f"{b:02X}" for b in hashlib.sha256(der).digest())
    assert datetime.timedelta(days=360) < cert.not_after - datetime.datetime.now(datetime.timezone.utc)

    again = tls.ensure_certificate(folder)
    assert not again.created and again.fingerprint == cert.fingerprint and cert.cert_path.read_bytes() == pem
    wider = tls.ensure_certificate(folder, ["headset-host.lan", "10.1.2.3"])  # a new host: a new certificate
    assert wider.created and wider.fingerprint != cert.fingerprint
    assert {"headset-host.lan", "10.1.2.3", "localhost"} <= set(wider.hosts)
    later = datetime.datetime.now(datetime.timezone.utc) + datetime.timedelta(days=tls.VALIDITY_DAYS - 10)
    assert tls.ensure_certificate(folder, now=later).created  # close to expiry: renewed
    (folder / "key.pem").write_text("not a key")
    assert tls.ensure_certificate(folder).created  # a broken pair is replaced
    with pytest.raises(tls.TLSSetupError, match="neither an IP address nor a DNS name"):
        tls.ensure_certificate(folder, ["bad host/name"])
    (tmp_path / "file").write_text("")
    with pytest.raises(tls.TLSSetupError, match="cannot use"):
        tls.ensure_certificate(tmp_path / "file" / "tls")


@pytest.mark.slow
def test_serve_xr_tls_prints_the_url_and_fingerprint_and_serves_https(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "avatarposer.cli", "live", "serve", "--xr", "--tls", "--tls-dir",
                             str(tmp_path / "tls"), "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("WebXR page:"):
                break
        text = "".join(lines)
        assert proc.poll() is None, proc.stderr.read()
        assert "protocol v1 on wss://127.0.0.1:" in text
        url = lines[-1].split()[2]
        assert url.startswith("https://127.0.0.1:") and url.endswith("/xr")
        cert = tls.ensure_certificate(tmp_path / "tls")
        assert not cert.created and f"SHA-256 fingerprint {cert.fingerprint}" in text
        context = ssl.create_default_context(cafile=str(cert.cert_path))  # verifies the name 127.0.0.1 too
        with urllib.request.urlopen(url, context=context, timeout=30) as page:
            assert page.status == 200 and b"Enter VR" in page.read()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    bad = subprocess.run([sys.executable, "-m", "avatarposer.cli", "live", "serve", "--tls-dir", str(tmp_path)],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert bad.returncode == 2 and "--tls-dir needs --tls" in bad.stderr


# ------------------------------------------------------------------------------------- the browser ---
def _iwer_source() -> str:
    build = IWER / "build" / "iwer.min.js"
    try:
        version = json.loads((IWER / "package.json").read_text())["version"]
    except (OSError, ValueError, KeyError):
        version = None
    if version != IWER_VERSION or not build.is_file():
        skip_or_fail(f"npm iwer@{IWER_VERSION} is not installed in {IWER.parent} (found {version}): "
                     "scripts/test.sh installs it (npm install --prefix .test-deps iwer@" + IWER_VERSION + ")")
    return build.read_text()


def _matrix(pose7: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(pose7[3:]).as_matrix()
    m[:3, 3] = pose7[:3]
    return m


def _pose7(m: np.ndarray) -> list[float]:
    return [*m[:3, 3].tolist(), *Rotation.from_matrix(m[:3, :3]).as_quat().tolist()]


def _drive_poses(frames: ReplayFrames, grip_offsets: dict[str, np.ndarray]) -> list:
    """Per frame [head, left target ray, right target ray] (7 numbers each) so that IWER's grip spaces
    (target ray @ gripOffsetMatrix) carry the frames' grip poses."""
    out = []
    for p, q in zip(frames.positions, frames.quaternions_xyzw):
        head = [*p[0].tolist(), *q[0].tolist()]
        rays = [_pose7(_matrix(np.r_[p[k], q[k]]) @ np.linalg.inv(grip_offsets[side]))
                for k, side in ((1, "left"), (2, "right"))]
        out.append([head, *rays])
    return out


def _wait(browser: Chromium, expression: str, what: str, timeout: float = WAIT_S):
    deadline = time.monotonic() + timeout
    while True:
        value = browser.evaluate(expression)
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not after {timeout:.0f} s; page console: {browser.console[-8:]}")
        time.sleep(0.2)


async def _replay_recorded(url: str, frames: ReplayFrames) -> tuple[object, list[dict]]:
    """``live replay`` of ``frames`` through a relay that records what the server sends back."""
    replies: list[dict] = []

    async def relay(client):
        async with connect(url, max_size=None, compression=None) as upstream:
            async def down():
                async for message in upstream:
                    replies.append(json.loads(message))
                    await client.send(message)

            task = asyncio.create_task(down())
            async for message in client:
                await upstream.send(message)
            await asyncio.sleep(0.5)
            task.cancel()

    async with serve(relay, "127.0.0.1", 0, compression=None, max_size=None) as relay_server:
        port = relay_server.sockets[0].getsockname()[1]
        report = await replay_frames(f"ws://127.0.0.1:{port}", frames)
    return report, replies


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles [deg] between rotation matrices (...,3,3)."""
    rel = np.swapaxes(a, -1, -2) @ b
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def _project(points: np.ndarray, eye: np.ndarray, fovy: float = np.pi / 2) -> np.ndarray:
    """(N,3) WebXR points -> (N,2) pixels of IWER's mono view from the pose ``eye`` (7 numbers)."""
    m = _matrix(np.asarray(eye))
    local = (points - m[:3, 3]) @ m[:3, :3]  # into the view's axes (+x right, +y up, -z forward)
    f = HEIGHT / 2 / np.tan(fovy / 2)
    return np.stack([WIDTH / 2 + f * local[:, 0] / -local[:, 2], HEIGHT / 2 - f * local[:, 1] / -local[:, 2]], -1)


def _avatar_mask(image: np.ndarray) -> np.ndarray:
    return (np.abs(image.astype(int) - np.array(AVATAR_COLOR)) <= COLOR_TOLERANCE).all(-1)


@pytest.mark.slow
@pytest.mark.shared
def test_webxr_page_streams_an_emulated_quest_and_draws_the_avatar(bandai_bvh_dir, predictor, tmp_path):
    """The real page on an emulated Quest 3 walks a real clip; the server's replies equal live replay's."""
    iwer = _iwer_source()
    browser_path = find_chromium()
    started = time.monotonic()
    motion = retarget_bvh(next(bandai_bvh_dir.glob(f"*_{CLIP}.bvh")))
    signals = TrackerSignals.from_motion(motion)
    first, count = int(START_S * motion.fps), int(SECONDS * motion.fps)
    window = TrackerSignals(signals.rotations[first:first + count], signals.positions[first:first + count],
                            signals.joints, signals.fps)
    clip = prepare_frames(window, rate=DRIVE_RATE, convention="webxr", device="generic")  # device poses, grips
    # The template body under a calibration whose source holds markup: it must be shown as text.
    calibration = Calibration(floor_z=0.0, head_height=1.6, height=1.75, arm_span=None, body_scale=1.0,
                              rest_joints=np.array(predictor.training_rest_joints), source=MARKUP)
    server = LiveServer(predictor, port=0, calibration=calibration, http_handler=xr_http_handler())
    browser = Chromium(browser_path, tmp_path / "profile", WIDTH, HEIGHT)
    try:
        with BackgroundServer(server) as running:
            port = running.server.port
            page = f"http://127.0.0.1:{port}/xr?record=1"
            browser.open(page, scripts=(iwer, DRIVER))
            _wait(browser, "avatarposerXR.connection === 'open' && avatarposerXR.readies >= 1 && avatarposerXR.xr.vr",
                  "the page connects and finds immersive-vr")
            offsets = browser.evaluate("JSON.stringify(Object.fromEntries(['left', 'right'].map((s) => "
                                       "[s, Array.from(IWER.metaQuest3.controllerConfig.layout[s].gripOffsetMatrix)])))")
            grip = {side: np.array(m).reshape(4, 4).T for side, m in json.loads(offsets).items()}
            browser.evaluate(f"__drive.load({json.dumps(_drive_poses(clip, grip))}, {DRIVE_RATE})")

            # The calibration panel shows the markup as text, and nothing of it ran or loaded.
            shown = browser.evaluate("document.getElementById('calibration').textContent")
            assert MARKUP in shown and "1.750 m" in shown
            browser.click("#enter-vr")
            _wait(browser, "avatarposerXR.session !== null && avatarposerXR.readies >= 2",
                  "Enter VR starts an immersive session and a new stream")
            sent0 = browser.evaluate("avatarposerXR.framesSent")
            browser.evaluate("__drive.start()")
            _wait(browser, f"__drive.done || avatarposerXR.framesSent >= {sent0 + STREAM_FRAMES}",
                  f"the page sends {STREAM_FRAMES} frames")
            browser.evaluate("__drive.hold()")
            time.sleep(1.0)  # the last replies, and a few frames of the held last pose
            # One snapshot of the page: what it sent and received, where it drew the avatar, and the page's
            # own avatar maths (avatar.js, imported as the page does) on the last reply, by both formulas.
            browser.evaluate("import('/xr/avatar.js').then((a) => { window.__avatarMath = a; return true; })",
                             await_promise=True)
            record = json.loads(browser.evaluate(
                "(() => { const s = avatarposerXR, r = s.record, m = r.received.at(-1), a = window.__avatarMath, "
                "rest = r.readies[m.ready].rest_joints; return JSON.stringify({...r, mirror: s.mirror, joints: s.joints, "
                "fromBones: a.jointsFromBones(m.bone_rotations, m.root_position, rest), "
                "fromPoses: a.jointsFromPoses(m.poses, m.trans, rest)}); })()"))
            mirror_shot = browser.screenshot()

            # The controller's A button switches to the own-body view: the mirror image goes away.
            browser.evaluate("__drive.device.controllers.right.updateButtonValue('a-button', 1)")
            _wait(browser, "avatarposerXR.view === 'self'", "the A button switches the view")
            browser.evaluate("__drive.device.controllers.right.updateButtonValue('a-button', 0)")
            time.sleep(0.5)
            self_shot = browser.screenshot()
            # (c) the status reaches ok, in the page's state and on screen. The server flags every gap over
            # 100 ms as degraded: this needs the browser to draw 10 XR frames a second, here in software GL.
            ok = ("avatarposerXR.status === 'ok' && document.getElementById('status').textContent === 'ok' ? 'ok' "
                  ": document.getElementById('status').textContent + ': ' + avatarposerXR.message")
            deadline = time.monotonic() + 60.0
            while (dom_status := browser.evaluate(ok)) != "ok" and time.monotonic() < deadline:
                time.sleep(0.1)
            intervals = np.diff([f["time"] for f in json.loads(browser.evaluate(
                "JSON.stringify(avatarposerXR.record.sent.slice(-30))"))])
            pwned = browser.evaluate("window.__pwned === undefined && !document.querySelector('#calibration img, "
                                     "#calibration script, #calibration b')")
            requests = list(browser.requests)

            # ---- (a) the server's replies to the page equal those to live replay on the same frames
            hello = record["hellos"][-1]
            stream = len(record["hellos"]) - 1
            ready_index = len(record["readies"]) - 1
            sent = [f for f in record["sent"] if f["stream"] == stream]
            assert hello["convention"] == "webxr" and len(sent) >= MIN_COMPARED, (hello, len(sent))
            times = np.array([f["time"] for f in sent])
            assert np.all(np.diff(times) > 0), "frame times from the XR frame time increase"
            positions = np.full((len(sent), 3, 3), np.nan)
            quats = np.full((len(sent), 3, 4), np.nan)
            for i, f in enumerate(sent):
                for k, name in enumerate(devices.TRACKERS):
                    if not f[name].get("lost"):
                        positions[i, k] = [f[name]["position"][c] for c in "xyz"]
                        quats[i, k] = [f[name]["rotation"][c] for c in "xyzw"]
            assert np.isfinite(positions).all(), "every tracker is tracked in the emulation"
            # What the page sent is the clip's device poses: the viewer pose and the GRIP poses (float32 in IWER).
            head_err = np.min(np.linalg.norm(positions[:, None, 0] - clip.positions[None, :, 0], axis=-1), 1)
            grip_err = np.min(np.linalg.norm(positions[:, None, 1:] - clip.positions[None, :, 1:], axis=-1).max(-1), 1)
            assert head_err.max() < 1e-5 and grip_err.max() < 1e-5, (head_err.max(), grip_err.max())
            frames = ReplayFrames(times, positions, quats, "webxr", "generic", float(hello["rate"]), float(times[0]))
            index = {f["seq"]: i for i, f in enumerate(sent)}  # the page's seq -> replay's (0, 1, ...)
            report, replayed = asyncio.run(_replay_recorded(running.url, frames))
            assert report.missing == 0 and report.errors == [], report.summary()

        page_poses = {index[m["seq"]]: m for m in record["received"] if m["ready"] == ready_index and m["seq"] in index}
        replay_poses = {m["seq"]: m for m in replayed if m["type"] == "pose"}
        # every frame got its reply (the last one or two may still have been on their way to the page)
        assert len(replay_poses) == len(sent) and len(sent) - 2 <= len(page_poses) <= len(sent)
        assert sorted(page_poses) == list(range(len(page_poses)))
        # An overtaken frame (dropped: a newer one had arrived) never reached that stream's filters (smoothing,
        # floor contact), which then differ from the other run's: the runs are compared up to the first drop.
        drops = [i for i in page_poses if page_poses[i]["dropped"] or replay_poses[i]["dropped"]]
        both = [i for i in sorted(page_poses) if i < min(drops, default=len(sent))]
        assert len(both) >= MIN_COMPARED, f"only {len(both)} of {len(sent)} frames were answered in both runs"
        rest = np.array(record["readies"][ready_index]["rest_joints"])
        ours = [page_poses[i] for i in both]
        theirs = [replay_poses[i] for i in both]

        def fk(messages):
            poses = axis_angle_to_matrix_np(np.array([m["poses"] for m in messages]).reshape(-1, 22, 3))
            return poses, forward_kinematics_np(poses, np.array([m["trans"] for m in messages]), rest)[0]

        (rot_a, joints_a), (rot_b, joints_b) = fk(ours), fk(theirs)
        assert np.abs(joints_a - joints_b).max() < 1e-3  # 1 mm
        assert _angles_deg(rot_a, rot_b).max() < 0.1  # 0.1 deg
        for key in ("root_position", "trans"):
            assert np.abs(np.array([m[key] for m in ours]) - [m[key] for m in theirs]).max() < 1e-3
        bones = [Rotation.from_quat(np.array([m["bone_rotations"] for m in ms]).reshape(-1, 4)) for ms in (ours, theirs)]
        assert np.degrees((bones[0].inv() * bones[1]).magnitude()).max() < 0.1
        assert [m["status"] for m in ours] == [m["status"] for m in theirs]

        # The page draws what the server said: its joints are FK of the last reply, by either formula.
        last = record["received"][-1]
        _, last_joints = fk([last])
        expected = devices.position_to_convention("webxr", last_joints[0])
        np.testing.assert_allclose(record["joints"], expected, atol=1e-6)
        np.testing.assert_allclose(record["fromBones"], expected, atol=1e-6)
        np.testing.assert_allclose(record["fromPoses"], expected, atol=1e-6)


        # ---- (b) the mirror avatar is drawn where the mirror image of the returned joints projects
        n, c = np.array(record["mirror"]["normal"]), np.array(record["mirror"]["point"])
        assert abs(np.linalg.norm(n) - 1) < 1e-9 and abs(n[1]) < 1e-9
        mirrored = expected - 2 * np.outer((expected - c) @ n, n)
        eye = _pose7(_matrix(np.r_[positions[-1, 0], quats[-1, 0]]))
        px = _project(mirrored, eye)
        assert ((px >= 0) & (px < [WIDTH, HEIGHT])).all(-1).mean() > 0.8, f"the mirror avatar is off screen: {px}"
        (x0, y0), (x1, y1) = np.floor(px.min(0) - 30).astype(int), np.ceil(px.max(0) + 30).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, WIDTH - 1), min(y1, HEIGHT - 1)
        Image.fromarray(mirror_shot).save(tmp_path / "mirror.png")
        Image.fromarray(self_shot).save(tmp_path / "self.png")
        before, after = _avatar_mask(mirror_shot), _avatar_mask(self_shot)
        inside = before[y0:y1 + 1, x0:x1 + 1].sum()
        if inside < 300 or inside < 0.9 * before.sum() or after[y0:y1 + 1, x0:x1 + 1].sum() > 0.05 * inside:
            pytest.fail(f"avatar pixels: {inside} in the mirror box {(x0, y0, x1, y1)} of {before.sum()} on screen, "
                        f"{after[y0:y1 + 1, x0:x1 + 1].sum()} there in the own-body view (screenshots in {tmp_path})")

        # ---- nothing from the server became markup, and nothing was loaded from elsewhere
        assert pwned, "markup from the calibration's source made it into the page"
        origin = f"http://127.0.0.1:{port}/"
        foreign = [u for u in requests if not u.startswith((origin, "data:", "blob:", f"ws://127.0.0.1:{port}"))]
        assert not foreign and not any("xss" in u for u in requests), foreign

        # ---- (c) the status reached ok (above), in the page's state and on screen
        assert dom_status == "ok", (f"the page shows status {dom_status!r}; its last XR frames came every "
                                    f"{1e3 * np.median(intervals):.0f} ms (the server calls a gap over 100 ms degraded)")
    finally:
        browser.close()
    print(f"WebXR page test: {len(sent)} frames, {len(both)} compared, {time.monotonic() - started:.1f} s")
