"""Live server round trip on loopback: one client at 90 Hz, and 8 clients at 90 Hz (issue 7 targets).

The server is a separate process (``avatarposer live serve``, the shipped model,
one torch thread), so the clients' own work does not share its interpreter; the
clients are :func:`avatarposer.live.replay.replay_frames` tasks on one event loop
in this process, each pacing a 90 Hz synthetic walk in real time. Round trip =
a frame's send to its ``pose`` reply. Run on an otherwise idle machine:

    .venv/bin/python benchmarks/bench_live.py [--seconds 10] [--threads 2] [--workers 1]
"""
from __future__ import annotations

import argparse
import asyncio
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from avatarposer.features import TrackerSignals  # noqa: E402
from avatarposer.live.replay import prepare_frames, replay_frames  # noqa: E402
from avatarposer.synthetic import synthetic_motion  # noqa: E402

RATE = 90.0
TARGETS_MS = {1: 8.0, 8: 20.0}  # p99 round trip, issue 7 item 7


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(port: int, threads: int, workers: int) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "avatarposer.cli", "live", "serve", "--port", str(port), "--threads", str(threads),
           "--workers", str(workers)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited: {proc.stdout.read()}")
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="stream length per client [s]")
    parser.add_argument("--threads", type=int, default=2, help="the server's network threads")
    parser.add_argument("--workers", type=int, default=2, help="server processes sharing the port (default 2: one per core)")
    args = parser.parse_args()
    port = _free_port()
    server = _start_server(port, args.threads, args.workers)
    url = f"ws://127.0.0.1:{port}"
    print(f"live server {url} (shipped model, --threads {args.threads}, --workers {args.workers}); "
          f"{os.cpu_count()} cores; "
          f"clients at {RATE:g} Hz for {args.seconds:g} s")
    try:
        asyncio.run(_clients(url, 1, 2.0))  # warm-up
        for count in (1, 8):
            reports = asyncio.run(_clients(url, count, args.seconds))
            latency = np.concatenate([r.latency_ms for r in reports])
            replied = latency[np.isfinite(latency)]
            frames = sum(r.frames for r in reports)
            dropped = sum(r.dropped for r in reports)
            missing = sum(r.missing for r in reports)
            p50, p99, worst = np.percentile(replied, [50, 99, 100])
            target = TARGETS_MS[count]
            print(f"{count} client{'s' if count > 1 else ''} x {RATE:g} Hz: round trip p50 {p50:.2f} ms, "
                  f"p99 {p99:.2f} ms (target <= {target:g} ms: {'met' if p99 <= target else 'MISSED'}), "
                  f"max {worst:.2f} ms; {dropped} of {frames} frames dropped ({100 * dropped / frames:.1f} %), "
                  f"{missing} without a reply")
    finally:
        server.terminate()
        server.wait(30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
