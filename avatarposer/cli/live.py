"""``avatarposer live serve`` (the websockets server) and ``avatarposer live replay`` (a real-time log client)."""
from __future__ import annotations

import argparse
import asyncio
import logging
import math
import sys
from pathlib import Path

import numpy as np

from ..errors import AvatarPoserError
from ..geometry.skeleton import FPS_RANGE
from ._types import MAX_PROCESSES, float_in, non_negative_int, port, positive_int


def configure_parser(parser: argparse.ArgumentParser) -> None:
    from ..geometry.ik import STREAMING_IK_METHODS
    from ..live import server, vmc

    sub = parser.add_subparsers(dest="live_command", required=True, metavar="{serve,replay}")
    serve = sub.add_parser("serve", help="serve protocol v1 on a websocket (docs/live.md)",
                           description="Live full-body poses for headsets: protocol v1 JSON messages over a "
                                       "websocket, one stream per connection.")
    serve.add_argument("--host", default=server.DEFAULT_HOST,
                       help=f"address to listen on (default {server.DEFAULT_HOST}; others need --allow-remote)")
    serve.add_argument("--port", type=port(allow_zero=True), default=server.DEFAULT_PORT,
                       help=f"port (default {server.DEFAULT_PORT}; 0: a free one, with --workers 1)")
    serve.add_argument("--calibration", type=Path, metavar="ME.json",
                       help="a calibration from `avatarposer calibrate`; without one each stream calibrates "
                            "itself from its first seconds")
    serve.add_argument("--vmc", metavar="HOST:PORT",
                       help=f"also send every pose in the VMC protocol (OSC/UDP), e.g. 127.0.0.1:{vmc.DEFAULT_PORT}")
    serve.add_argument("--allow-remote", action="store_true",
                       help="allow a non-loopback --host (protocol v1 has no authentication)")
    serve.add_argument("--checkpoint", default="default", help="model checkpoint (default: the shipped model)")
    serve.add_argument("--ik", choices=STREAMING_IK_METHODS, default="fast", help="arm IK onto the controllers")
    serve.add_argument("--threads", type=non_negative_int(MAX_PROCESSES), default=server.DEFAULT_THREADS,
                       help=f"threads running the network for all connections, 0-{MAX_PROCESSES} (default "
                            f"{server.DEFAULT_THREADS}; 0: on the event loop itself)")
    serve.add_argument("--workers", type=positive_int(MAX_PROCESSES), default=1,
                       help=f"server processes sharing the port (SO_REUSEPORT), 1-{MAX_PROCESSES}; each connection "
                            "stays in one; use one per core for many clients (default 1)")
    serve.add_argument("--allow-origin", action="append", default=[], metavar="URL",
                       help="let web pages of this exact origin (scheme://host[:port]) connect; may be repeated. "
                            "By default any request with an Origin header (a web page) is refused with HTTP 403")
    serve.add_argument("--max-clients", type=positive_int(1024), default=server.DEFAULT_MAX_CLIENTS,
                       help=f"connections at once, 1-1024; one more gets an error and is closed "
                            f"(default {server.DEFAULT_MAX_CLIENTS})")
    serve.add_argument("--hello-timeout", type=float_in(0.1, 3600.0, "s"), default=server.DEFAULT_HELLO_TIMEOUT,
                       help="seconds a connection may wait before its hello, 0.1-3600 "
                            f"(default {server.DEFAULT_HELLO_TIMEOUT:g})")
    serve.add_argument("--reuse-port", action="store_true", help=argparse.SUPPRESS)  # set on --workers' children
    serve.add_argument("--view", action="store_true", help="also show the avatar live in the browser (viser)")
    serve.add_argument("--view-port", type=port(allow_zero=True), default=8080,
                       help="port of the browser view (default 8080; the next free one if taken; 0: any)")
    serve.add_argument("--xr", action="store_true",
                       help="also serve the WebXR page at /xr on this port: a headset's browser opens it and "
                            "presses Enter VR (docs/live.md, \"WebXR page\")")
    serve.add_argument("--tls", action="store_true",
                       help="serve wss:// and https:// with a self-signed certificate, made once and kept "
                            "(WebXR on a LAN address needs it; with --allow-remote --host 0.0.0.0)")
    serve.add_argument("--tls-dir", type=Path, metavar="DIR",
                       help="where --tls keeps its key and certificate (default ~/.config/avatarposer/tls)")

    replay = sub.add_parser("replay", help="pace a tracker log through a server in real time and measure it",
                            description="Send a tracker log to a live server at its timestamps; report the round "
                                        "trip (p50/p99/max), dropped frames and, with a reference, the MPJPE.")
    replay.add_argument("log", type=Path, help="tracker log (.csv or .npz; NaN values are sent as lost trackers)")
    replay.add_argument("--rate", type=float_in(*FPS_RANGE, "Hz"),
                        help=f"resample the log to this rate [Hz] first (e.g. 90; {FPS_RANGE[0]:g}-{FPS_RANGE[1]:g})")
    replay.add_argument("--url", help="server, e.g. ws://127.0.0.1:8765 (default: start one in this process "
                                      "on a free port)")
    replay.add_argument("--reference", type=Path, metavar="GT.npz", help="ground-truth motion for MPJPE")
    replay.add_argument("--convention", default="world", help="client convention: world, openxr, webxr, openvr, unity")
    replay.add_argument("--device", default="generic", help="device family of the default offsets (device conventions)")
    replay.add_argument("--checkpoint", default="default", help="model of the in-process server (without --url)")
    replay.add_argument("--calibration", type=Path, metavar="ME.json", help="calibration of the in-process server")
    replay.add_argument("--json", type=Path, metavar="OUT.json", help="also write the report as JSON")


def _load_calibration(path: Path | None):
    if path is None:
        return None
    from ..headset.calibration import Calibration

    return Calibration.load(path)


def _view_listener(port: int):
    """A ``server.PoseListener`` drawing into ``avatarposer.view.LiveView``, and the view (to close)."""
    from .. import view
    from ..geometry.rotations import quaternion_to_matrix_np

    live = view.LiveView(port=port)

    def listener(client, joints, positions, quaternions, status, frames=1) -> None:
        q = np.where(np.isfinite(quaternions).all(-1, keepdims=True) & (np.abs(quaternions).sum(-1, keepdims=True) > 0),
                     quaternions, [1.0, 0.0, 0.0, 0.0])
        rotations = quaternion_to_matrix_np(q)
        rotations[~np.isfinite(positions).all(-1)] = np.nan  # LiveView hides a tracker with NaN
        live.update(joints, positions, rotations, status=status, frames=frames)

    return listener, live


def _serve(args: argparse.Namespace) -> int:
    import torch

    from ..live.server import LiveServer, check_host
    from ..live.vmc import VmcSender, parse_vmc_address
    from ..learn.checkpoint import load_checkpoint

    check_host(args.host, args.allow_remote)  # before loading anything (argparse checked the numbers)
    from ..live.access import normalise_origin

    for origin in args.allow_origin:
        normalise_origin(origin)  # an OriginError names the bad value
    if args.workers > 1 and args.view:
        raise AvatarPoserError("--view needs a single server process (--workers 1): each worker has its own "
                               "connections")
    if args.workers > 1 and args.port == 0:
        raise AvatarPoserError("--workers needs a fixed --port (the workers share it)")
    import signal

    def _stop(signum, frame):  # SIGTERM ends the server like Ctrl-C: workers and listeners are closed
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)
    cert = _certificate(args)  # before the workers start: they reuse it
    children = _start_workers(args) if args.workers > 1 else []
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("websockets").setLevel(logging.WARNING)
    vmc_address = parse_vmc_address(args.vmc) if args.vmc else None
    torch.set_num_threads(1)  # batch-1 steps: one thread each is fastest, and leaves cores to the other connections
    calibration = _load_calibration(args.calibration)
    predictor = load_checkpoint(args.checkpoint)
    listeners, closers = [], []
    if args.view:
        listener, live = _view_listener(args.view_port)
        listeners.append(listener)
        closers.append(live.close)
        print(f"browser view: {live.url}")
    sender = VmcSender(*vmc_address) if vmc_address else None
    if sender is not None:
        closers.append(sender.close)
    server = LiveServer(predictor, host=args.host, port=args.port, calibration=calibration, vmc=sender,
                        allow_remote=args.allow_remote, ik=args.ik, threads=args.threads, listeners=tuple(listeners),
                        reuse_port=args.reuse_port or args.workers > 1, allowed_origins=args.allow_origin,
                        max_clients=args.max_clients, hello_timeout=args.hello_timeout,
                        http_handler=_xr_handler() if args.xr else None,
                        ssl=cert.ssl_context() if cert is not None else None)

    async def main() -> None:
        await server.start()
        print(f"avatarposer live: protocol v1 on {server.url} ({predictor.name} model, "
              f"{'calibration ' + str(args.calibration) if calibration else 'auto-calibration'}"
              f"{', VMC to %s:%d' % vmc_address if vmc_address else ''}); Ctrl-C stops", flush=True)
        if not args.reuse_port:  # the first process speaks for the workers
            _print_xr(args, server.port, cert)
        try:
            await server.serve_forever()
        finally:
            await server.aclose()

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
    finally:
        for close in closers:
            close()
        for child in children:
            child.terminate()
        for child in children:
            child.wait(30)
    return 0


def _certificate(args: argparse.Namespace):
    """``--tls``: the kept self-signed certificate (``live.tls``), else None."""
    if args.tls_dir is not None and not args.tls:
        raise AvatarPoserError("--tls-dir needs --tls")
    if not args.tls:
        return None
    from ..live.access import WILDCARD_HOSTS
    from ..live.tls import ensure_certificate

    extra = () if args.host in WILDCARD_HOSTS else (args.host,)
    return ensure_certificate(args.tls_dir, extra)


def _xr_handler():
    from ..live.xr import xr_http_handler

    return xr_http_handler()


def _print_xr(args: argparse.Namespace, port: int, cert) -> None:
    """The page's URLs and the certificate's fingerprint (``--xr``, ``--tls``)."""
    from ..live.access import WILDCARD_HOSTS, is_loopback
    from ..live.tls import lan_addresses
    from ..live.xr import page_urls

    if cert is not None:
        print(f"TLS certificate {cert.cert_path} ({'new' if cert.created else 'kept'}), valid for "
              f"{', '.join(cert.hosts)}; SHA-256 fingerprint {cert.fingerprint}", flush=True)
    if not args.xr:
        return
    hosts = ["localhost", *lan_addresses()] if args.host in WILDCARD_HOSTS else [args.host]
    for url in page_urls("https" if cert is not None else "http", hosts, port):
        print(f"WebXR page: {url}  (put on the headset, open this URL, press Enter VR)", flush=True)
    if cert is None and not is_loopback(args.host):
        print("warning: WebXR needs a secure context: over plain http only localhost works (a USB headset with "
              f"`adb reverse tcp:{port} tcp:{port}`); add --tls for a headset on the LAN", flush=True)


def _start_workers(args: argparse.Namespace) -> list:
    """``--workers N``: N - 1 more ``live serve`` processes on the same port (this one is the Nth)."""
    import subprocess

    argv = [a for a in sys.argv[1:] if a != "--reuse-port"]
    if "--workers" in argv:
        i = argv.index("--workers")
        del argv[i:i + 2]
    argv = [a for a in argv if not a.startswith("--workers=")]
    command = [sys.executable, "-m", "avatarposer.cli", *argv, "--workers", "1", "--reuse-port"]
    return [subprocess.Popen(command) for _ in range(args.workers - 1)]


def _replay(args: argparse.Namespace) -> int:
    from ..atomic import write_json
    from ..live.replay import replay_log

    predictor = calibration = None
    if args.url is None:
        import torch

        from ..learn.checkpoint import load_checkpoint

        torch.set_num_threads(1)
        predictor = load_checkpoint(args.checkpoint)
        calibration = _load_calibration(args.calibration)
    try:
        report = replay_log(args.log, url=args.url, rate=args.rate, reference=args.reference,
                            convention=args.convention, device=args.device, predictor=predictor,
                            calibration=calibration)
    except OSError as exc:  # refused, unreachable, timed out: one line, no traceback
        print(f"avatarposer live replay: error: cannot stream to {args.url or 'the in-process server'}: {exc}",
              file=sys.stderr)
        return 2
    print(report.summary())
    if args.json:
        def finite(v):
            return None if v is None or not math.isfinite(v) else round(float(v), 4)

        out = {k: v for k, v in vars(report).items() if k not in ("latency_ms", "metrics", "mpjpe_cm")}
        out.update(p50_ms=finite(report.p50_ms), p99_ms=finite(report.p99_ms), max_ms=finite(report.max_ms),
                   mpjpe_cm=finite(report.mpjpe_cm), metrics={k: finite(v) for k, v in report.metrics.items()},
                   latency_ms=[finite(v) for v in report.latency_ms])
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0 if report.missing == 0 else 1


def run_command(args: argparse.Namespace) -> int:
    if args.live_command == "serve":
        return _serve(args)
    return _replay(args)

