"""``avatarposer view MOTION.npz [--reference GT.npz] [--port 8080] [--host 127.0.0.1]``: a motion in the browser."""
from __future__ import annotations

import argparse
from pathlib import Path

from ._types import port


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.description = ("Show a motion file in the browser (viser): the avatar, its head and wrist frames, the "
                          "floor, an optional ground-truth ghost, a time slider and play/pause. Serves until Ctrl-C.")
    parser.add_argument("motion", type=Path, metavar="MOTION.npz", help="motion file to show (orange)")
    parser.add_argument("--reference", type=Path, metavar="GT.npz", help="ground truth to show with it (a blue ghost)")
    parser.add_argument("--port", type=port(allow_zero=True), default=8080,
                        help="port to serve the page on (default 8080; the next free one if taken; 0: any)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="loopback address to listen on (default 127.0.0.1; the view serves this machine only)")


def run_command(args: argparse.Namespace) -> int:
    from ..data.motion import Motion
    from ..view import view_motion

    motion = Motion.load(args.motion)
    reference = Motion.load(args.reference) if args.reference is not None else None
    view_motion(motion, reference, host=args.host, port=args.port)
    return 0
