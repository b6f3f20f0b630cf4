"""``avatarposer render MOTION [--reference GT] [--layout ghost|side] --out video.mp4``: a headless MP4.

:func:`sim_eval.render.render_motion` draws it; its module docstring says what a frame shows.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from sim_eval.render import LAYOUTS, render_motion  # picks a headless GL backend before MuJoCo is imported
from sim_eval.replay import load_motion

from ..geometry.skeleton import FPS_RANGE
from ._types import even_int, float_in, positive_int

MAX_SIDE = 4096  # [pixels] frame width and height: 4K (a 4096 x 4096 frame renders with OSMesa and encodes in H.264)
MAX_SHEET_FRAMES = 36  # a 6 x 6 grid of full-size frames


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``avatarposer render``."""
    parser.add_argument("motion", type=Path, help="motion .npz to render (e.g. a prediction)")
    parser.add_argument("--reference", type=Path, help="ground-truth motion .npz: ghost or side by side, error colours")
    parser.add_argument("--layout", choices=LAYOUTS, default="ghost",
                        help="ghost: translucent reference over the motion; side: reference beside it")
    parser.add_argument("--out", type=Path, required=True, help="output .mp4")
    parser.add_argument("--width", type=even_int(16, MAX_SIDE, "pixels"), default=640,
                        help=f"frame width [pixels], even, 16-{MAX_SIDE} (default 640)")
    parser.add_argument("--height", type=even_int(16, MAX_SIDE, "pixels"), default=480,
                        help=f"frame height [pixels], even, 16-{MAX_SIDE} (default 480)")
    parser.add_argument("--fps", type=float_in(*FPS_RANGE, "Hz"), default=30.0,
                        help=f"video frame rate [Hz] (default 30; {FPS_RANGE[0]:g}-{FPS_RANGE[1]:g})")
    parser.add_argument("--contact-sheet", type=Path, help="also write a PNG grid of frames here")
    parser.add_argument("--sheet-frames", type=positive_int(MAX_SHEET_FRAMES), default=12,
                        help=f"frames in the contact sheet, 1-{MAX_SHEET_FRAMES} (default 12)")


def run_command(args: argparse.Namespace) -> int:
    """Render ``args.motion`` to ``args.out``; prints what was written."""
    motion = load_motion(args.motion)
    reference = load_motion(args.reference) if args.reference else None
    result = render_motion(motion, args.out, reference, layout=args.layout, width=args.width, height=args.height,
                           fps=args.fps, contact_sheet_path=args.contact_sheet, sheet_frames=args.sheet_frames)
    print(f"wrote {result.video} ({result.num_frames} frames, {result.width}x{result.height}, {result.fps:g} fps, "
          f"rendered at {result.render_fps:.1f} frames/s)")
    if result.contact_sheet:
        print(f"wrote {result.contact_sheet}")
    return 0
