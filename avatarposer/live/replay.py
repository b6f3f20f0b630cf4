"""The real-time log client: paces a tracker log through a live server and measures it.

``replay_log(LOG, url=..., rate=90, reference=GT)`` (``avatarposer live replay``):

1. reads the log with ``features.load_tracker_log(..., allow_missing=True)``;
   with ``rate`` it is first resampled to that rate
   (``resample.resample_tracker_signals``), a tracker counting as lost in an
   output frame when a source sample on either side of it is missing, and output
   frames inside a pure time gap of the log are not sent (a device sends nothing then);
2. converts the joint poses to the client convention's device poses
   (``devices.joint_to_device_poses``; ``'world'`` sends them as they are);
3. sends ``hello`` and then every frame at its timestamp on the monotonic clock
   (asyncio), NaN trackers as ``{"lost": true}``, while a receiver task takes
   the replies;
4. reports the round trip (send -> its ``pose`` reply) p50/p99/max, the dropped
   frames and the frames without a reply, and with a ground-truth motion the
   MPJPE at the input timestamps: FK of the returned poses with the ``ready``
   rest joints in force, against ``resample.motion_at_times(reference, t)``
   (the reference's frame 0 at the log's first timestamp).

Without a URL an in-process server (``server.BackgroundServer``) on a free
loopback port is used.
"""
from __future__ import annotations

import asyncio
import collections
import dataclasses
import time as _time
from pathlib import Path

import numpy as np

from ..data.motion import Motion
from ..errors import AvatarPoserError
from ..evaluate.metrics import position_metrics
from ..geometry.fk import forward_kinematics_np
from ..geometry.rotations import axis_angle_to_matrix_np, matrix_to_quaternion_np
from ..geometry.skeleton import NUM_JOINTS
from ..headset import devices
from ..headset.features import TrackerSignals, load_tracker_log
from ..headset.resample import motion_at_times, resample_tracker_signals
from . import protocol

READY_TIMEOUT_SECONDS = 60.0  # for the first ready (model loading on the server)
REPLY_TIMEOUT_SECONDS = 5.0  # after the last frame, for the replies still due
START_DELAY_SECONDS = 0.05  # between ready and the first frame


@dataclasses.dataclass(frozen=True)
class ReplayFrames:
    """What the client sends: N frames in the client's convention.

    Attributes:
        times: (N,) [s] timestamps, strictly increasing (the log's clock).
        positions: (N,3,3) [m] head, left, right in the client's axes (NaN: lost).
        quaternions_xyzw: (N,3,4) rotations xyzw (NaN: lost).
        convention: a ``devices.CONVENTIONS`` entry.
        device: the ``devices.DEFAULT_OFFSETS`` family whose offsets made the device poses.
        rate: nominal rate [Hz] (the hello's).
        start: [s] the log's first timestamp (the reference's frame 0).
    """

    times: np.ndarray
    positions: np.ndarray
    quaternions_xyzw: np.ndarray
    convention: str
    device: str
    rate: float
    start: float

    def __len__(self) -> int:
        return len(self.times)


@dataclasses.dataclass
class ReplayReport:
    """Result of a replay.

    Attributes:
        url: the server.
        frames: frames sent.
        replies: ``pose`` replies received (at most one counted per frame).
        dropped: replies marked ``dropped`` (the frame was overtaken by a newer one).
        missing: frames without a ``pose`` reply (an ``error`` instead, or none in time).
        duplicates: extra ``pose`` replies for an already answered frame (a protocol violation).
        latency_ms: (frames,) round trip per frame [ms], NaN without a reply.
        statuses: status -> count over the replies.
        errors: the ``error`` messages received.
        readies: ``ready`` messages received (2 or more after a calibration).
        rate: sending rate [Hz]; duration [s] of the sending.
        mpjpe_cm: MPJPE [cm] against the reference at the replied frames, None without one.
        metrics: every ``metrics.position_metrics`` value (empty without a reference).
    """

    url: str
    frames: int
    replies: int
    dropped: int
    missing: int
    duplicates: int
    latency_ms: np.ndarray
    statuses: dict[str, int]
    errors: list[str]
    readies: int
    rate: float
    duration: float
    mpjpe_cm: float | None = None
    metrics: dict[str, float] = dataclasses.field(default_factory=dict)

    def latency(self, q: float) -> float:
        """Round-trip percentile ``q`` in [0, 100] [ms] over the replied frames (NaN if none)."""
        finite = self.latency_ms[np.isfinite(self.latency_ms)]
        return float(np.percentile(finite, q)) if finite.size else float("nan")

    @property
    def p50_ms(self) -> float:
        """Median round trip [ms]."""
        return self.latency(50)

    @property
    def p99_ms(self) -> float:
        """99th-percentile round trip [ms]."""
        return self.latency(99)

    @property
    def max_ms(self) -> float:
        """Longest round trip [ms]."""
        return self.latency(100)

    def summary(self) -> str:
        """A few human-readable lines."""
        statuses = ", ".join(f"{k} {v}" for k, v in sorted(self.statuses.items()))
        lines = [f"{self.frames} frames at {self.rate:g} Hz over {self.duration:.2f} s to {self.url}: "
                 f"{self.replies} poses ({statuses}), {self.dropped} dropped, {self.missing} without a reply",
                 f"round trip: p50 {self.p50_ms:.2f} ms, p99 {self.p99_ms:.2f} ms, max {self.max_ms:.2f} ms"]
        if self.readies > 1:
            lines.append(f"{self.readies} ready messages (the avatar was calibrated from the stream)")
        if self.duplicates:
            lines.append(f"{self.duplicates} frames got more than one pose reply")
        if self.errors:
            lines.append(f"{len(self.errors)} errors, first: {self.errors[0]}")
        if self.mpjpe_cm is not None:
            lines.append(f"MPJPE against the reference: {self.mpjpe_cm:.2f} cm")
        return "\n".join(lines)


# ---------------------------------------------------------------- pure part ---

def _lost_after_resampling(source_times: np.ndarray, missing: np.ndarray, out_times: np.ndarray) -> np.ndarray:
    """(N,K) bool: tracker k at output time t is lost when a source sample bracketing t is missing."""
    right = np.clip(np.searchsorted(source_times, out_times, side="left"), 0, len(source_times) - 1)
    left = np.clip(np.searchsorted(source_times, out_times, side="right") - 1, 0, len(source_times) - 1)
    return missing[left] | missing[right]


def prepare_frames(signals: TrackerSignals, *, rate: float | None = None, convention: str = "world",
                   device: str = "generic") -> ReplayFrames:
    """Tracker signals (world joint poses, NaN where ``missing``) -> the frames a client sends.

    Args:
        signals: head, left wrist, right wrist (``load_tracker_log(..., allow_missing=True)``).
        rate: resample to this rate [Hz] first, or None to send the log's own frames.
        convention: the client's convention (``devices.CONVENTIONS``).
        device: the device family whose default offsets turn joint poses into device poses.
    """
    if tuple(signals.joints) != devices.TRACKER_JOINTS:
        raise AvatarPoserError(f"replay needs the head and wrist trackers (joints 15, 20, 21), got "
                               f"{tuple(signals.joints)}")
    if convention not in devices.CONVENTIONS:
        raise AvatarPoserError(f"unknown convention {convention!r}; choose one of {', '.join(devices.CONVENTIONS)}")
    source_times = signals.frame_times()
    missing = (signals.missing if signals.missing is not None
               else np.zeros(signals.positions.shape[:2], bool))
    missing = missing | ~(np.isfinite(signals.positions).all(-1) & np.isfinite(signals.rotations).all((-1, -2)))
    if rate is not None:
        resampled = resample_tracker_signals(signals, fps=rate)
        times = resampled.times
        lost = _lost_after_resampling(source_times, missing, times)
        keep = ~(resampled.gap & ~lost.any(-1))  # a pure time gap: the device sent nothing
        rotations, positions = resampled.signals.rotations[keep], resampled.signals.positions[keep]
        times, lost = times[keep], lost[keep]
        nominal = float(rate)
    else:
        times, lost = source_times, missing
        rotations, positions = signals.rotations, signals.positions
        nominal = float(signals.fps)
    rotations = np.where(lost[..., None, None], np.eye(3), rotations)
    quat_wxyz = matrix_to_quaternion_np(rotations)
    positions = np.where(lost[..., None], np.nan, positions)
    quat_wxyz = np.where(lost[..., None], np.nan, quat_wxyz)
    offsets = None if convention == "world" else devices.DEFAULT_OFFSETS[device]  # "world" sends the joint poses
    out_p, out_q = devices.joint_to_device_poses(convention, positions, quat_wxyz, offsets)
    return ReplayFrames(np.asarray(times, np.float64), np.asarray(out_p, np.float64), np.asarray(out_q, np.float64),
                        convention, device, nominal, float(source_times[0]))


def _frame_text(frames: ReplayFrames, i: int) -> str:
    return protocol.encode(protocol.frame_message(i, frames.times[i], frames.positions[i], frames.quaternions_xyzw[i]))


def reference_metrics(poses: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray, times: np.ndarray,
                      reference: Motion, start: float) -> dict[str, float]:
    """Position metrics of returned poses against a reference at their timestamps.

    Args:
        poses: (M,22,3) axis-angle [rad]; trans (M,3) [m]; rest_joints (M,22,3) [m] the
            avatar in force for each reply; times (M,) [s] the frames' timestamps, M >= 4.
        reference: the ground-truth motion; its frame 0 is at ``start`` [s].

    Returns:
        ``metrics.position_metrics`` (``mpjpe`` [cm], ...) at the nominal rate of ``times``.
    """
    pred, _ = forward_kinematics_np(axis_angle_to_matrix_np(poses), trans, rest_joints)
    gt = motion_at_times(reference, times, start=start)
    return position_metrics(pred, gt.forward_kinematics()[0], gt.fps)


# ------------------------------------------------------------------ I/O part ---

async def replay_frames(url: str, frames: ReplayFrames, *, reference: Motion | None = None,
                        reply_timeout: float = REPLY_TIMEOUT_SECONDS) -> ReplayReport:
    """Send ``frames`` to the server at ``url`` in real time and measure (see the module docstring)."""
    from websockets.asyncio.client import connect

    n = len(frames)
    sent_at = np.full(n, np.nan)
    received_at = np.full(n, np.nan)
    replies: dict[int, tuple[dict, int]] = {}  # seq -> (pose message, index of the ready in force)
    readies: list[dict] = []
    errors: list[str] = []
    duplicates = 0
    first_ready = asyncio.Event()
    all_replied = asyncio.Event()
    texts = [_frame_text(frames, i) for i in range(n)]  # encoded ahead: the pacing loop only sends

    async def receive(ws) -> None:
        nonlocal duplicates
        async for raw in ws:
            now = _time.perf_counter()
            msg = protocol.parse_server_message(raw)
            if msg["type"] == "ready":
                readies.append(msg)
                first_ready.set()
            elif msg["type"] == "error":
                errors.append(msg["message"])
                if not first_ready.is_set():
                    raise RuntimeError(f"{url}: the server refused the hello: {msg['message']}")
            elif msg["seq"] in replies or not 0 <= msg["seq"] < n:
                duplicates += 1
            else:
                replies[msg["seq"]] = (msg, len(readies) - 1)
                received_at[msg["seq"]] = now
                if len(replies) == n:
                    all_replied.set()

    async with connect(url, max_size=protocol.MAX_ACCEPTED_BYTES, compression=None, open_timeout=30) as ws:
        receiver = asyncio.create_task(receive(ws))
        await ws.send(protocol.encode(protocol.hello_message(frames.convention, frames.rate,
                                                             None if frames.convention == "world" else frames.device)))
        await _wait(first_ready, READY_TIMEOUT_SECONDS, receiver, f"{url}: no ready within {READY_TIMEOUT_SECONDS:g} s")
        start = _time.perf_counter() + START_DELAY_SECONDS
        offsets = frames.times - frames.times[0]
        for i in range(n):
            delay = start + offsets[i] - _time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            if receiver.done():
                break
            sent_at[i] = _time.perf_counter()
            await ws.send(texts[i])
        duration = _time.perf_counter() - start
        if n:
            try:
                await _wait(all_replied, reply_timeout, receiver, None)
            except asyncio.TimeoutError:
                pass
        receiver.cancel()
    if receiver.done() and not receiver.cancelled() and receiver.exception() is not None:
        raise receiver.exception()

    report = ReplayReport(url=url, frames=n, replies=len(replies),
                          dropped=sum(bool(m.get("dropped")) for m, _ in replies.values()),
                          missing=n - len(replies), duplicates=duplicates,
                          latency_ms=(received_at - sent_at) * 1e3,
                          statuses=dict(collections.Counter(m["status"] for m, _ in replies.values())),
                          errors=errors, readies=len(readies), rate=frames.rate, duration=duration)
    if reference is not None and len(replies) >= 4:
        seqs = sorted(replies)
        poses = np.array([replies[s][0]["poses"] for s in seqs]).reshape(-1, NUM_JOINTS, 3)
        trans = np.array([replies[s][0]["trans"] for s in seqs])
        rest = np.array([readies[replies[s][1]]["rest_joints"] for s in seqs])
        report.metrics = reference_metrics(poses, trans, rest, frames.times[seqs], reference, frames.start)
        report.mpjpe_cm = float(report.metrics["mpjpe"])
    return report


async def _wait(event: asyncio.Event, timeout: float, receiver: asyncio.Task, message: str | None) -> None:
    """Wait for ``event``; the receiver failing first re-raises its error."""
    waiter = asyncio.create_task(event.wait())
    done, _ = await asyncio.wait({waiter, receiver}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
    waiter.cancel()
    if receiver in done and not event.is_set():
        receiver.result()  # raises the receiver's error
        raise ConnectionError("the server closed the connection")
    if not event.is_set():
        if message is None:
            raise asyncio.TimeoutError
        raise TimeoutError(message)


def replay_log(log: str | Path | TrackerSignals, *, url: str | None = None, rate: float | None = None,
               reference: str | Path | Motion | None = None, convention: str = "world", device: str = "generic",
               predictor=None, calibration=None) -> ReplayReport:
    """Replay a tracker log through a live server in real time (blocking; see the module docstring).

    Args:
        log: a tracker log path (.csv/.npz) or signals (NaN where ``missing``).
        url: ``ws://host:port`` of a running server, or None for an in-process
            server on a free loopback port using ``predictor`` (default: the shipped
            model) and ``calibration``.
        rate: resample the log to this rate [Hz] first; None sends its own frames.
        reference: a ground-truth motion (path or Motion) for MPJPE.
        convention, device: how the client sends (``devices.CONVENTIONS``, ``DEFAULT_OFFSETS``).
    """
    signals = load_tracker_log(log, allow_missing=True) if isinstance(log, (str, Path)) else log
    if isinstance(reference, (str, Path)):
        reference = Motion.load(reference)
    frames = prepare_frames(signals, rate=rate, convention=convention, device=device)
    if url is not None:
        return asyncio.run(replay_frames(url, frames, reference=reference))
    from ..learn.checkpoint import load_checkpoint
    from .server import BackgroundServer, LiveServer

    server = LiveServer(predictor if predictor is not None else load_checkpoint("default"), port=0,
                        calibration=calibration)
    with BackgroundServer(server) as running:
        return asyncio.run(replay_frames(running.url, frames, reference=reference))
