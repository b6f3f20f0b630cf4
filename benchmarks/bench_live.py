"""Live server round trip on loopback: one client at 90 Hz, 8 clients at 90 Hz, and one 90 Hz client
while 40 others connect, say hello and disconnect (targets of issues 7 and 18).

The server is a separate process (``avatarposer live serve``, the shipped model,
one torch thread), so the clients' own work does not share its interpreter; the
clients are :func:`avatarposer.live.replay.replay_frames` tasks on one event loop
in this process, each pacing a 90 Hz synthetic walk in real time. Round trip =
a frame's send to its ``pose`` reply. Run on an otherwise idle machine:

    .venv/bin/python benchmarks/bench_live.py [--seconds 10] [--threads 2] [--workers 1] [--checkpoint streaming]
"""
from __future__ import annotations

import argparse
import asyncio
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from avatarposer.headset.features import TrackerSignals  # noqa: E402
from avatarposer.live.replay import prepare_frames, replay_frames  # noqa: E402
from avatarposer.data.synthetic import synthetic_motion  # noqa: E402

RATE = 90.0
TARGETS_MS = {1: 8.0, 8: 20.0}  # p99 round trip, issue 7 item 7
CHURN_CLIENTS, CHURN_TARGET_MS = 40, 20.0  # issue 18 item 4: hellos must cost the steady client nothing


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(port: int, threads: int, workers: int, checkpoint: str = "default") -> subprocess.Popen:
    cmd = [sys.executable, "-m", "avatarposer.cli", "live", "serve", "--port", str(port), "--threads", str(threads),
           "--workers", str(workers), "--max-clients", str(CHURN_CLIENTS + 8), "--checkpoint", checkpoint]
    # The server logs every connection: into a file, never an undrained pipe (a full pipe blocks its event loop).
    log = tempfile.NamedTemporaryFile("w+", prefix="bench-live-server-", suffix=".log", delete=False)
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited: {Path(log.name).read_text()[-2000:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return proc
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not start within 120 s")


async def _clients(url: str, count: int, seconds: float):
    frames = [prepare_frames(TrackerSignals.from_motion(synthetic_motion("walk", seconds=seconds, seed=k)), rate=RATE)
              for k in range(count)]
    return await asyncio.gather(*(replay_frames(url, f) for f in frames))


def _churn_process(url: str, stop, count) -> None:
    """(a child process) CHURN_CLIENTS connections at a time connect, say hello, get ``ready`` and
    disconnect, in rounds, until ``stop`` is set; ``count`` gets the number of hellos answered."""
    import json

    from websockets.asyncio.client import connect

    from avatarposer.live import protocol

    async def one_hello():
        async with connect(url) as ws:
            await ws.send(json.dumps(protocol.hello_message("openxr", RATE)))
            reply = json.loads(await ws.recv())
            if reply["type"] != "ready":
                raise RuntimeError(f"hello answered with {reply}")
            with count.get_lock():
                count.value += 1

    async def churn():
        while not stop.is_set():
            await asyncio.gather(*(one_hello() for _ in range(CHURN_CLIENTS)))

    asyncio.run(churn())


def _churn(url: str, seconds: float) -> tuple:
    """One steady 90 Hz client (this process) while another process churns hellos (:func:`_churn_process`)."""
    import multiprocessing

    frames = prepare_frames(TrackerSignals.from_motion(synthetic_motion("walk", seconds=seconds, seed=99)), rate=RATE)
    context = multiprocessing.get_context("spawn")
    stop, count = context.Event(), context.Value("i", 0)
    churner = context.Process(target=_churn_process, args=(url, stop, count), daemon=True)
    churner.start()
    try:
        while count.value < CHURN_CLIENTS:  # churning before the steady stream starts
            if not churner.is_alive():
                raise RuntimeError("the churning process died")
            time.sleep(0.05)
        report = asyncio.run(replay_frames(url, frames))
    finally:
        stop.set()
        churner.join(60)
    return report, count.value


def _line(label: str, latency: np.ndarray, target: float, frames: int, dropped: int, missing: int) -> str:
    replied = latency[np.isfinite(latency)]
    p50, p99, worst = np.percentile(replied, [50, 99, 100])
    return (f"{label}: round trip p50 {p50:.2f} ms, p99 {p99:.2f} ms (target <= {target:g} ms: "
            f"{'met' if p99 <= target else 'MISSED'}), max {worst:.2f} ms; {dropped} of {frames} frames dropped "
            f"({100 * dropped / frames:.1f} %), {missing} without a reply")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="stream length per client [s]")
    parser.add_argument("--threads", type=int, default=2, help="the server's network threads")
    parser.add_argument("--workers", type=int, default=2, help="server processes sharing the port (default 2: one per core)")
    parser.add_argument("--checkpoint", default="default", help="the server's model: default, streaming (the student) or a file")
    args = parser.parse_args()
    port = _free_port()
    server = _start_server(port, args.threads, args.workers, args.checkpoint)
    url = f"ws://127.0.0.1:{port}"
    print(f"live server {url} ({args.checkpoint} model, --threads {args.threads}, --workers {args.workers}); "
          f"{os.cpu_count()} cores; "
          f"clients at {RATE:g} Hz for {args.seconds:g} s")
    try:
        asyncio.run(_clients(url, 1, 2.0))  # warm-up
        for count in (1, 8):
            reports = asyncio.run(_clients(url, count, args.seconds))
            print(_line(f"{count} client{'s' if count > 1 else ''} x {RATE:g} Hz",
                        np.concatenate([r.latency_ms for r in reports]), TARGETS_MS[count],
                        sum(r.frames for r in reports), sum(r.dropped for r in reports),
                        sum(r.missing for r in reports)))
        report, hellos = _churn(url, args.seconds)
        print(_line(f"1 client x {RATE:g} Hz while {CHURN_CLIENTS} at a time connect, hello, leave ({hellos} hellos)",
                    np.asarray(report.latency_ms), CHURN_TARGET_MS, report.frames, report.dropped, report.missing))
    finally:
        server.terminate()
        server.wait(30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
