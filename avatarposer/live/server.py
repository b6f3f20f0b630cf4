"""The live server: protocol v1 over websockets, one :class:`~avatarposer.runtime.streaming.StreamingPoser` per connection.

A thin I/O shell around :mod:`.protocol` (parsing, replies), ``devices`` (the
client's axes and device offsets), ``calibration`` and ``streaming``:

* It listens on loopback unless told otherwise (:func:`check_host`): the
  protocol has no authentication.
* It accepts only the clients the user means (:mod:`.access`): a request that
  carries an ``Origin`` (a web page) is refused with HTTP 403 unless that origin
  was allowed (``allowed_origins``, the pages the server itself serves), and so is
  a ``Host`` that is not this server's address or ``localhost`` (DNS rebinding).
* Connections are cheap and bounded: at most ``max_clients`` at once, each must say
  ``hello`` within ``hello_timeout`` seconds, and a ``hello`` builds its stream in the
  worker pool on the one shared inference session, so it costs the others nothing.
* VMC has one driver (:meth:`LiveServer._claim_vmc`): the first connection whose
  ``hello`` asks for it (``"vmc": true``), or else the first connection.
* Each connection reads messages as they come into an inbox; a worker answers
  them in order. Consecutive frames waiting in the inbox are answered together:
  the model runs on the newest only and every overtaken frame gets that same pose
  with ``"dropped": true`` -- the newest frame wins, nothing queues, and every
  frame gets exactly one ``pose`` reply.
* Bad messages get an ``error`` reply; the connection and the server go on.
* The network runs in a small thread pool shared by the connections (the
  :class:`~avatarposer.learn.predictor.Predictor` is loaded once and shared read-only),
  so the event loop keeps reading while a pose is computed.
* Without a calibration file the avatar starts as the network's training body
  and is calibrated from the first seconds of the stream once the user stands
  still (a new ``ready`` goes out); ``{"type":"calibrate"}`` recalibrates from
  the recent frames, or else from the next ``CALIBRATE_WAIT_SECONDS`` of the stream.
"""
from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import http
import logging
import threading
from typing import Callable

import numpy as np

from ..data.motion import DEFAULT_FPS
from ..errors import AvatarPoserError
from ..geometry.fk import forward_kinematics_np
from ..geometry.rotations import quaternion_to_matrix_np
from ..headset import devices
from ..headset.features import TrackerSignals
from ..learn.predictor import Predictor
from ..runtime.streaming import StreamingPoser
from . import protocol
from .access import LOOPBACK_NAMES, AccessPolicy, is_loopback  # noqa: F401 (re-exported)
from .protocol import Calibrate, Frame, Hello, ProtocolError, Reset

log = logging.getLogger("avatarposer.live")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_THREADS = 2  # the pool that runs the network for all connections
DEFAULT_MAX_CLIENTS = 16  # connections at once; one more gets an error and is closed
DEFAULT_HELLO_TIMEOUT = 5.0  # [s] a connection that has not said hello by then gets an error and is closed
MAX_INBOX = 4096  # messages read ahead per connection before the server stops reading from it
# Calibration from the stream (calibration.calibrate finds the stillest standing window):
CALIBRATION_BUFFER_SECONDS = 5.0  # recent valid frames kept for calibration
AUTO_CALIBRATION_SECONDS = 10.0  # auto-calibration is tried during the first seconds of a stream
CALIBRATE_WAIT_SECONDS = 5.0  # after {"type":"calibrate"} fails on the recent frames, keep trying this long
CALIBRATION_RETRY_SECONDS = 0.5  # stream time between two tries
CALIBRATION_WINDOW_SECONDS = 1.0  # the still window calibration needs

# A listener sees every computed pose: (client id, the avatar's world joint positions (22,3) [m],
# the world tracker positions (3,3) [m] and quaternions (3,4) wxyz (NaN where unusable), the pose's status,
# the number of frames it answers (overtaken frames share the newest one's pose)).
# It runs where the network runs (the thread pool): keep it cheap and thread-safe.
PoseListener = Callable[[int, np.ndarray, np.ndarray, np.ndarray, str, int], None]


class RemoteHostError(AvatarPoserError):
    """A non-loopback listening address without ``allow_remote``."""


def check_host(host: str, allow_remote: bool) -> None:
    """Raise :class:`RemoteHostError` for a non-loopback ``host`` unless ``allow_remote``."""
    if not allow_remote and not is_loopback(host):
        raise RemoteHostError(
            f"--host {host!r} is not a loopback address: other machines could connect, and protocol v1 has no "
            f"authentication. Pass --allow-remote to listen there anyway, or use --host {DEFAULT_HOST}.")


def calibration_summary(cal) -> dict:
    """JSON-safe summary of a ``calibration.Calibration`` for the ``ready`` message."""
    out = {}
    for key in ("source", "floor_z", "floor_source", "head_height", "head_source", "height", "arm_span", "body_scale"):
        value = getattr(cal, key, None)
        if isinstance(value, (float, int, np.floating, np.integer)) and not isinstance(value, bool):
            value = round(float(value), 6) if np.isfinite(value) else None
        out[key] = value
    return out


@dataclasses.dataclass
class _Avatar:
    """The calibrated body a connection drives."""

    rest_joints: np.ndarray
    body_scale: float = 1.0
    floor_z: float = 0.0
    offsets: object = None  # devices.DeviceOffsets from a calibration file, else the hello's family default
    calibration: object = None  # the calibration.Calibration in use, or None for the template body

    @classmethod
    def of(cls, cal, template: np.ndarray) -> "_Avatar":
        if cal is None:
            return cls(np.array(template, dtype=np.float64))
        return cls(np.array(cal.rest_joints, dtype=np.float64), float(cal.body_scale), float(cal.floor_z),
                   getattr(cal, "offsets", None), cal)


class LiveServer:
    """The websockets server (asyncio): ``await start()``, then ``serve_forever()`` or ``aclose()``.

    Args:
        predictor: the loaded model (3 inputs), shared read-only by all connections.
        host, port: where to listen; port 0 picks a free one (see :attr:`port`).
        calibration: a ``calibration.Calibration`` for every connection, or None
            to calibrate each stream from its first seconds.
        vmc: a :class:`~avatarposer.live.vmc.VmcSender` that also gets every pose, or None.
        allow_remote: allow a non-loopback ``host``.
        ik: ``'fast'`` or ``'none'`` (``StreamingPoser``).
        threads: size of the pool that runs the network.
        listeners: callables given every computed pose (e.g. the browser view).
        reuse_port: bind with SO_REUSEPORT, so several server processes share the port and the
            kernel spreads connections over them (``avatarposer live serve --workers N``).
        allowed_origins: web-page origins (``scheme://host[:port]``) that may connect; pages
            served by this server itself (``http_handler``) are always allowed.
        max_clients: connections at once; one more gets an ``error`` and is closed.
        hello_timeout: [s] a connection silent about ``hello`` this long gets an ``error`` and is closed.
        http_handler: ``handler(path) -> websockets.http11.Response | None`` answering plain HTTP
            GETs (the WebXR page); None: only websockets.
        ssl: an ``ssl.SSLContext`` to serve ``wss://`` (and ``https://`` pages).
    """

    def __init__(self, predictor: Predictor, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 calibration=None, vmc=None, allow_remote: bool = False, ik: str = "fast",
                 threads: int = DEFAULT_THREADS, listeners: tuple[PoseListener, ...] = (), reuse_port: bool = False,
                 allowed_origins=(), max_clients: int = DEFAULT_MAX_CLIENTS,
                 hello_timeout: float = DEFAULT_HELLO_TIMEOUT, http_handler=None, ssl=None):
        check_host(host, allow_remote)
        if not (isinstance(max_clients, int) and max_clients >= 1):
            raise AvatarPoserError(f"max_clients must be a positive integer, got {max_clients!r}")
        if not (isinstance(hello_timeout, (int, float)) and 0 < hello_timeout < float("inf")):
            raise AvatarPoserError(f"hello_timeout must be a positive finite number of seconds, got {hello_timeout!r}")
        if predictor.num_inputs != len(protocol.TRACKERS):
            raise AvatarPoserError(f"the live server drives {len(protocol.TRACKERS)}-input models (head and wrists); "
                                   f"this checkpoint takes {predictor.num_inputs} inputs")
        self.predictor = predictor
        self.host, self.requested_port = host, int(port)
        self.calibration = calibration
        self.vmc = vmc
        self.ik = ik
        self.listeners = tuple(listeners)
        self.template_rest = np.array(predictor.training_rest_joints, dtype=np.float64)
        self._threads = int(threads)
        self._reuse_port = bool(reuse_port)
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._server = None
        self._next_id = 0
        self.connections = 0  # open now
        self.max_clients, self.hello_timeout = int(max_clients), float(hello_timeout)
        self.http_handler, self.ssl = http_handler, ssl
        self.policy = AccessPolicy.for_server(host, allowed_origins)  # own pages added once the port is known
        self.refused = 0  # requests refused by the Origin/Host rule
        self._vmc_driver: tuple[int, bool] | None = None  # (connection id, asked for it in hello)

    # ---------------------------------------------------------- lifecycle ---
    async def start(self) -> None:
        """Bind and start accepting connections."""
        from websockets.asyncio.server import serve

        if self._server is not None:
            raise RuntimeError("LiveServer already started")
        if self._threads > 0:
            self._executor = concurrent.futures.ThreadPoolExecutor(self._threads, thread_name_prefix="avatarposer-live")
        # One stream built before the first client: the network's ONNX export and inference session
        # (seconds) are made now and shared by every connection's stream.
        await self.run(lambda: StreamingPoser(self.predictor, self.template_rest, self.ik))
        self._server = await serve(self._handle, self.host, self.requested_port, max_size=protocol.MAX_ACCEPTED_BYTES,
                                   compression=None, reuse_port=self._reuse_port or None,
                                   process_request=self._process_request, ssl=self.ssl)
        if self.http_handler is not None:  # the pages this server serves may open its socket
            self.policy = dataclasses.replace(self.policy, own_port=self.port,
                                              own_scheme="https" if self.ssl is not None else "http")

    def _process_request(self, connection, request):
        """Before the handshake: refuse other origins and hosts (403), answer plain HTTP GETs."""
        from websockets.datastructures import MultipleValuesError

        headers = request.headers
        try:
            why = self.policy.refusal(headers.get("Host"), headers.get("Origin"))
        except MultipleValuesError as exc:  # two Host or Origin headers: no browser sends that
            why = f"repeated header {str(exc)[:40]}"
        if why is not None:
            self.refused += 1
            log.warning("refused a connection from %s to %s: %s", connection.remote_address, request.path[:80], why)
            return connection.respond(http.HTTPStatus.FORBIDDEN, f"403 Forbidden: {why}\n")
        if self.http_handler is not None and "websocket" not in headers.get("Upgrade", "").lower():
            response = self.http_handler(request.path)
            if response is None:
                return connection.respond(http.HTTPStatus.NOT_FOUND, "404 Not Found\n")
            return response
        return None

    @property
    def port(self) -> int:
        """The port listened on (the chosen one when started with port 0)."""
        if self._server is None:
            raise RuntimeError("LiveServer is not started")
        return self._server.sockets[0].getsockname()[1]

    @property
    def url(self) -> str:
        """``ws://host:port`` (``wss://`` with TLS) of the listening socket (IPv6 hosts in brackets)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{'wss' if self.ssl is not None else 'ws'}://{host}:{self.port}"

    async def serve_forever(self) -> None:
        """Serve until cancelled."""
        await self._server.serve_forever()

    async def aclose(self) -> None:
        """Close the listening socket and every connection; idempotent."""
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    # --------------------------------------------------------- connections ---
    async def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        self._next_id += 1
        if self.connections >= self.max_clients:
            log.warning("refused client %d from %s: %d clients connected (--max-clients)", self._next_id,
                        ws.remote_address, self.connections)
            try:
                await ws.send(protocol.encode(protocol.error_message(
                    f"the server is full: {self.max_clients} clients connected (--max-clients); try again later")))
                await ws.close(1013, "server full")
            except ConnectionClosed:
                pass
            return
        self.connections += 1
        conn = _Connection(self, ws, self._next_id)
        log.info("client %d connected from %s", conn.id, ws.remote_address)
        worker = asyncio.create_task(conn.work())
        watchdog = asyncio.create_task(conn.require_hello(self.hello_timeout))
        try:
            async for raw in ws:
                conn.receive(raw)
                if len(conn.inbox) >= MAX_INBOX:  # a client sending without reading: stop reading (TCP backpressure)
                    conn.room.clear()
                    await conn.room.wait()
        except ConnectionClosed:
            pass
        finally:
            worker.cancel()
            watchdog.cancel()
            conn.cancel_timers()
            self.release_vmc(conn.id)
            self.connections -= 1
            log.info("client %d disconnected", conn.id)

    # ------------------------------------------------------------------ VMC ---
    def claim_vmc(self, client_id: int, asked: bool | None) -> str | None:
        """Make ``client_id`` the VMC driver if it may be; None on success (or when it does not
        drive), else the refusal. ``asked``: the hello's ``vmc`` (True, False or None = not said).

        The first connection that asks drives; a connection that did not say drives while
        nobody else does, and gives way to one that asks. A second asker is refused.
        """
        if self.vmc is None:
            return "this server sends no VMC (start it with --vmc HOST:PORT)" if asked else None
        if asked is False:
            self.release_vmc(client_id)
            return None
        driver = self._vmc_driver
        if driver is None or driver[0] == client_id or (asked and not driver[1]):
            self._vmc_driver = (client_id, bool(asked))
            return None
        if asked:
            return f"VMC is already driven by client {driver[0]}; one avatar has one driver"
        return None

    def release_vmc(self, client_id: int) -> None:
        """``client_id`` no longer drives VMC (it left, or said hello again without it)."""
        if self._vmc_driver is not None and self._vmc_driver[0] == client_id:
            self._vmc_driver = None

    def drives_vmc(self, client_id: int) -> bool:
        """Whether ``client_id`` is the VMC driver."""
        return self.vmc is not None and self._vmc_driver is not None and self._vmc_driver[0] == client_id

    async def run(self, fn, *args):
        """``fn(*args)`` in the network's thread pool, or on the event loop itself with ``threads=0``."""
        if self._executor is None:
            return fn(*args)
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)


@dataclasses.dataclass(frozen=True)
class _BadMessage:
    text: str
    seq: int | None


class _Connection:
    """One client: its inbox, stream, avatar and calibration buffer."""

    def __init__(self, server: LiveServer, ws, client_id: int):
        self.server, self.ws, self.id = server, ws, client_id
        self.inbox: collections.deque = collections.deque()
        self.wake = asyncio.Event()
        self.room = asyncio.Event()  # set when the inbox has room again
        self.hello: Hello | None = None
        self.avatar = _Avatar.of(server.calibration, server.template_rest)
        self.poser: StreamingPoser | None = None
        self.buffer: collections.deque = collections.deque()  # (time, positions (3,3), quaternions wxyz (3,4)), world
        self.auto = server.calibration is None  # auto-calibration pending
        self.request: list | None = None  # a pending {"type":"calibrate"}: [deadline (stream time) or None, error]
        self.first_time: float | None = None  # stream time of the first frame since hello
        self.last_try: float | None = None  # stream time of the last calibration try
        self.said_hello = asyncio.Event()
        self._calibration_timer: asyncio.Task | None = None  # answers a pending calibrate if no frames come

    async def require_hello(self, timeout: float) -> None:
        """Close the connection with an ``error`` unless it says hello within ``timeout`` seconds."""
        from websockets.exceptions import ConnectionClosed

        try:
            await asyncio.wait_for(self.said_hello.wait(), timeout)
        except asyncio.TimeoutError:
            log.info("client %d: no hello within %g s, closing", self.id, timeout)
            try:
                await self.send(protocol.error_message(f"no hello within {timeout:g} s: send "
                                                       '{"type":"hello","convention":...,"rate":...} first'))
                await self.ws.close(1008, "no hello")
            except ConnectionClosed:
                pass

    def cancel_timers(self) -> None:
        """Stop the connection's timers (it is gone)."""
        if self._calibration_timer is not None:
            self._calibration_timer.cancel()

    # ---------------------------------------------------------------- input ---
    def receive(self, raw) -> None:
        """Parse one message into the inbox (never raises)."""
        try:
            item = protocol.parse_message(raw)
        except ProtocolError as exc:
            item = _BadMessage(str(exc), exc.seq)
        if isinstance(item, Hello):
            self.said_hello.set()  # it arrived in time, however long building its stream takes
        self.inbox.append(item)
        self.wake.set()

    async def send(self, message: dict) -> None:
        await self.ws.send(protocol.encode(message))

    async def work(self) -> None:
        """Answer the inbox in order; consecutive frames: newest wins. Ends when the client is gone."""
        from websockets.exceptions import ConnectionClosed

        try:
            await self._work()
        except ConnectionClosed:
            pass

    async def _work(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.inbox:
                item = self.inbox.popleft()
                if isinstance(item, Frame):
                    batch = [item]
                    while self.inbox and isinstance(self.inbox[0], Frame):
                        batch.append(self.inbox.popleft())
                    job, seq = self._frames(batch), batch[-1].seq
                else:
                    job, seq = self._control(item), None
                if len(self.inbox) < MAX_INBOX // 2:
                    self.room.set()  # the reader may go on
                await self._guarded(job, seq)
            self.room.set()

    async def _guarded(self, job, seq) -> None:
        """Run ``job``; an unexpected failure becomes an error reply, not a dead connection."""
        from websockets.exceptions import ConnectionClosed

        try:
            await job
        except (ConnectionClosed, asyncio.CancelledError):
            raise
        except Exception as exc:  # a bug must not take the connection down: report it to the client
            log.exception("client %d: internal error", self.id)
            await self.send(protocol.error_message(f"internal error: {type(exc).__name__}: {exc}", seq))

    # ------------------------------------------------------------- control ---
    async def _control(self, item) -> None:
        if isinstance(item, _BadMessage):
            await self.send(protocol.error_message(item.text, item.seq))
        elif isinstance(item, Hello):
            refusal = self.server.claim_vmc(self.id, item.vmc)
            if refusal is not None:
                await self.send(protocol.error_message(f"hello refused: {refusal}"))
                return
            file_offsets = getattr(self.server.calibration, "offsets", None)  # a calibration file's win
            offsets = file_offsets if file_offsets is not None else devices.DEFAULT_OFFSETS[item.device]
            # Built in the pool: the inference session is shared, but building a stream is not free.
            poser = await self.server.run(lambda: StreamingPoser(self.server.predictor, self.avatar.rest_joints,
                                                                 self.server.ik, body_scale=self.avatar.body_scale))
            self.hello, self.avatar.offsets, self.poser = item, offsets, poser
            self.buffer = collections.deque(maxlen=max(int(CALIBRATION_BUFFER_SECONDS * item.rate) + 1, 2))
            self.first_time = self.last_try = self.request = None
            await self._ready()
        elif self.hello is None:
            await self.send(protocol.error_message(f"{_kind(item)} before hello: send "
                                                   '{"type":"hello","convention":...,"rate":...} first'))
        elif isinstance(item, Reset):
            self.poser.reset()
            self.buffer.clear()
            await self._ready()
        elif isinstance(item, Calibrate):
            error = await self._calibrate()
            if error is None:
                self.request = None
                await self._ready()
            else:  # not from the recent frames: from the next seconds, then give up
                self.request = [None, error]
                self.cancel_timers()
                self._calibration_timer = asyncio.create_task(self._calibration_deadline(self.request))

    async def _calibration_deadline(self, request: list) -> None:
        """Answer a pending calibrate with an error after ``CALIBRATE_WAIT_SECONDS`` of wall-clock time
        (the stream-time deadline needs frames; this one does not)."""
        await asyncio.sleep(CALIBRATE_WAIT_SECONDS + CALIBRATION_RETRY_SECONDS)
        if self.request is request:
            self.request = None
            await self.send(protocol.error_message(
                f"calibration failed: {request[1]} (no calibration within {CALIBRATE_WAIT_SECONDS:g} s)"))

    async def _ready(self) -> None:
        cal = self.avatar.calibration
        await self.send(protocol.ready_message(self.avatar.rest_joints, fps=DEFAULT_FPS,
                                               convention=self.hello.convention,
                                               calibration=None if cal is None else calibration_summary(cal)))

    async def _calibrate(self, require_still: bool = True) -> str | None:
        """Calibrate from the buffered frames; None on success, else why not. ``require_still=False``:
        estimate the standing head from the upright frames when the user never stood still."""
        from ..headset.calibration import CalibrationError, calibrate

        frames = list(self.buffer)
        span = frames[-1][0] - frames[0][0] if len(frames) > 1 else 0.0
        if span < CALIBRATION_WINDOW_SECONDS:
            return (f"need at least {CALIBRATION_WINDOW_SECONDS:g} s of tracked frames, have {span:.2f} s; "
                    "stand still, arms down or in a T-pose, and try again")
        times = np.array([f[0] for f in frames])
        positions = np.stack([f[1] for f in frames])
        rotations = quaternion_to_matrix_np(np.stack([f[2] for f in frames]))
        keep = np.concatenate([[True], times[1:] > np.maximum.accumulate(times)[:-1]])  # strictly increasing
        signals = TrackerSignals(rotations[keep], positions[keep], devices.TRACKER_JOINTS, float(self.hello.rate),
                                 times=times[keep])
        offsets = self.avatar.offsets
        device = self.hello.convention != "world"
        try:
            cal = await self.server.run(lambda: calibrate(
                signals, self.server.template_rest, window_seconds=CALIBRATION_WINDOW_SECONDS,
                offsets=offsets if device else None, source=f"live stream (client {self.id})",
                template_head_height=self.server.predictor.training_head_height, require_still=require_still))
        except CalibrationError as exc:
            return str(exc)
        self.avatar = _Avatar.of(cal, self.server.template_rest)
        self.avatar.offsets = offsets
        self.poser.set_skeleton(self.avatar.rest_joints, self.avatar.body_scale)
        self.poser.reset()  # the network's inputs change scale and floor: start its context afresh
        self.auto = False
        return None

    # -------------------------------------------------------------- frames ---
    async def _frames(self, batch: list[Frame]) -> None:
        if self.hello is None:
            for f in batch:
                await self.send(protocol.error_message(
                    f'frame {f.seq} before hello: send {{"type":"hello","convention":...,"rate":...}} first', f.seq))
            return
        newest = batch[-1]
        fields, status, message = await self.server.run(self._compute, newest, len(batch))
        for text in protocol.encode_poses([(f.seq, f.time) for f in batch], status, fields, message=message):
            await self.ws.send(text)
        if self.auto or self.request is not None:
            await self._retry_calibration(newest.time)

    def _compute(self, frame: Frame, answered: int = 1) -> tuple[dict, str, str]:
        """(runs in the pool) One frame through devices -> stream -> reply fields; ``answered``: the
        frames this pose answers (for the listeners)."""
        hello, avatar = self.hello, self.avatar
        positions, quaternions = devices.device_to_joint_poses(hello.convention, frame.positions,
                                                               frame.quaternions_xyzw, avatar.offsets)
        floor = np.array([0.0, 0.0, avatar.floor_z])
        pose = self.poser.push(positions - floor, quaternions, time=frame.time, lost=frame.lost)
        trans = pose.trans + floor  # back into the client's space
        fk = None  # FK once for whoever needs it
        if hello.convention != "world" or self.server.vmc is not None or self.server.listeners:
            fk = forward_kinematics_np(pose.local_rotmats, trans, avatar.rest_joints)
        fields = protocol.pose_fields(pose.local_rotmats, trans, avatar.rest_joints, hello.convention,
                                      global_rotmats=None if fk is None else fk[1])
        if not frame.lost.any() and np.isfinite(positions).all() and np.isfinite(quaternions).all():
            norms = np.linalg.norm(quaternions, axis=-1, keepdims=True)
            if (np.abs(norms - 1) < 0.01).all():
                self.buffer.append((frame.time, positions, quaternions / norms))
        if self.server.drives_vmc(self.id):
            self.server.vmc.send(pose.local_rotmats, trans, avatar.rest_joints, frame.time, fk=fk)
        for listener in self.server.listeners:
            try:
                listener(self.id, fk[0], positions, quaternions, pose.status, answered)
            except Exception:  # a broken viewer must not break the stream
                log.exception("pose listener failed")
        return fields, pose.status, pose.message

    async def _retry_calibration(self, time: float) -> None:
        """Auto-calibration (first seconds of a stream) and a pending calibrate request, retried as frames come."""
        if self.first_time is None:
            self.first_time = time
        if self.request is not None and self.request[0] is None:
            self.request[0] = time + CALIBRATE_WAIT_SECONDS
        due = self.request is not None and time >= self.request[0]
        if not due and self.last_try is not None and time - self.last_try < CALIBRATION_RETRY_SECONDS:
            return
        self.last_try = time
        error = await self._calibrate()
        if error is None:
            self.request = None
            await self._ready()
            return
        if due:
            self.request = None
            await self.send(protocol.error_message(
                f"calibration failed: {error} (tried the recent frames and the next {CALIBRATE_WAIT_SECONDS:g} s)"))
        if self.auto and time - self.first_time > AUTO_CALIBRATION_SECONDS:
            self.auto = False  # no still standing pose: measure the upright head of the moving user instead
            moving = await self._calibrate(require_still=False)
            if moving is None:
                await self._ready()
                return
            await self.send(protocol.error_message(
                f"auto-calibration found no standing pose in the first {AUTO_CALIBRATION_SECONDS:g} s "
                f"({moving}); the avatar keeps the template body. Stand still and send {{\"type\":\"calibrate\"}}"))


def _kind(item) -> str:
    return type(item).__name__.lower()


class BackgroundServer:
    """A :class:`LiveServer` running on its own event loop in a daemon thread (tests, the replay client).

    ``with BackgroundServer(LiveServer(predictor, port=0)) as server: server.url``.
    """

    def __init__(self, server: LiveServer, start_timeout: float = 60.0):
        self.server = server
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, name="avatarposer-live-server", daemon=True)
        self._thread.start()
        if not self._started.wait(start_timeout):
            raise RuntimeError(f"the live server did not start within {start_timeout:g} s")
        if self._error is not None:
            raise self._error

    def _main(self) -> None:
        async def main():
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            try:
                await self.server.start()
            except BaseException as exc:
                self._error = exc
                self._started.set()
                return
            self._started.set()
            await self._stop.wait()
            await self.server.aclose()

        asyncio.run(main())

    @property
    def url(self) -> str:
        """The running server's ``ws://host:port``."""
        return self.server.url

    def close(self) -> None:
        """Stop the server and join its thread; idempotent."""
        if self._thread.is_alive() and self._loop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)

    def __enter__(self) -> "BackgroundServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
