"""``avatarposer render MOTION [--reference GT] [--layout ghost|side] --out video.mp4``: a headless MP4.

:func:`sim_eval.render.render_motion` draws it; its module docstring says what a frame shows.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from sim_eval.render import LAYOUTS, render_motion  # picks a headless GL backend before MuJoCo is imported
from sim_eval.replay import load_motion


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``avatarposer render``."""
    parser.add_argument("motion", type=Path, help="motion .npz to render (e.g. a prediction)")
    parser.add_argument("--reference", type=Path, help="ground-truth motion .npz: ghost or side by side, error colours")
    parser.add_argument("--layout", choices=LAYOUTS, default="ghost",
                        help="ghost: translucent reference over the motion; side: reference beside it")
    parser.add_argument("--out", type=Path, required=True, help="output .mp4")
    parser.add_argument("--width", type=int, default=640, help="frame width [pixels] (default 640)")
    parser.add_argument("--height", type=int, default=480, help="frame height [pixels] (default 480)")
    parser.add_argument("--fps", type=float, default=30.0, help="video frame rate (default 30)")
    parser.add_argument("--contact-sheet", type=Path, help="also write a PNG grid of frames here")
    parser.add_argument("--sheet-frames", type=int, default=12, help="frames in the contact sheet (default 12)")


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
