"""``avatarposer calibrate LOG --out me.json``: measure a user's floor, height, body scale and arm span.

Reads a tracker log (``features.load_tracker_log``: world poses of the head and
wrist joints), finds the stillest upright window (and a T- or A-pose, and a
controller lying on the floor, when the capture has them), scales the template
skeleton to the user, prints what was measured with the residuals, and writes
the calibration JSON atomically. A capture that never stands still exits with
status 2 and a one-line error giving the residuals (``--allow-moving`` estimates
it from the upright head instead).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..geometry.skeleton import MAX_POSITION
from ..headset.calibration import (HEAD_HEIGHT_RANGE, HEAD_JOINT_FRACTION, MAX_HEAD_SPEED, MAX_HEAD_TILT_DEG,
                                   MAX_WRIST_SPEED, TPOSE_MAX_ELEVATION_DEG, Calibration, calibrate, rest_head_height)
from ._types import float_in, positive_float

_FLOOR_HOW = {"controller": "a controller lying on the floor", "given": "--floor", "height": "from --height",
              "default": "not measured: z = 0 (stage space); use --floor or put a controller on the floor"}
# Limits printed beside the residuals that have one.
_LIMITS = {"head_speed_m_s": MAX_HEAD_SPEED, "wrist_speed_m_s": MAX_WRIST_SPEED, "head_tilt_deg": MAX_HEAD_TILT_DEG}
# [m] statures whose head joint (HEAD_JOINT_FRACTION of it) is a standing head height that calibrate accepts
HEIGHT_RANGE = (HEAD_HEIGHT_RANGE[0] / HEAD_JOINT_FRACTION, HEAD_HEIGHT_RANGE[1] / HEAD_JOINT_FRACTION)
MAX_SECONDS = 86400.0  # [s] of a log searched: a day
MAX_WINDOW = 60.0  # [s] still window: nobody stands still longer for a calibration


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, help="tracker log (.csv or .npz): the user stands still and upright for "
                                               "a second, optionally in a T- or A-pose, optionally with a controller "
                                               "lying on the floor")
    parser.add_argument("--out", type=Path, required=True, help="calibration file to write (.json)")
    parser.add_argument("--template", default="default",
                        help="skeleton to scale: 'default' (the shipped model's training body) or a motion .npz "
                             "whose rest joints are the model's training body")
    parser.add_argument("--height", type=float_in(*HEIGHT_RANGE, "m"), default=None,
                        help=f"the user's height (stature) [m], {HEIGHT_RANGE[0]:.2f}-{HEIGHT_RANGE[1]:.2f}; the head "
                             f"joint is taken at {HEAD_JOINT_FRACTION:g} of it instead of measuring it")
    parser.add_argument("--floor", type=float_in(-MAX_POSITION, MAX_POSITION, "m"), default=None,
                        help="world z of the floor [m] (default: a controller lying on the floor, else from "
                             "--height, else 0)")
    parser.add_argument("--seconds", type=positive_float(MAX_SECONDS, "s"), default=None,
                        help="search only the log's first SECONDS (default: all of it)")
    parser.add_argument("--window", type=positive_float(MAX_WINDOW, "s"), default=1.0,
                        help=f"length of the still window [s] (default 1, at most {MAX_WINDOW:g})")
    parser.add_argument("--allow-moving", action="store_true",
                        help="a log that never stands still is estimated from its upright head instead of refused "
                             "(about 1-2 %% less accurate)")


def template_rest_joints(template: str) -> tuple[np.ndarray, float | None, str]:
    """(22,3) rest joints [m], the template's standing head height [m] (None when unknown) and a name
    for ``--template``: 'default' (the shipped model's training body) or a motion .npz."""
    if template == "default":
        from ..learn.checkpoint import load_checkpoint

        predictor = load_checkpoint("default")
        return predictor.training_rest_joints, predictor.training_head_height, "the default model's training body"
    from ..data.motion import Motion

    return Motion.load(template).rest_joints, None, str(template)


def _report(calib: Calibration, template_name: str, template_rest: np.ndarray) -> str:
    r = calib.residuals
    if calib.arm_span is None:
        arm = "not measured (no still T- or A-pose)"
    else:
        pose = "T" if abs(r["arm_elevation_deg"]) <= TPOSE_MAX_ELEVATION_DEG else "A"
        arm = (f"{calib.arm_span:.3f} m, wrist to wrist ({pose}-pose at {r['arm_window_start_s']:.2f} s, "
               f"arms {r['arm_elevation_deg']:+.0f} deg from level)")
    head_how = {"standing": f"standing still from {r['window_start_s']:.2f} s",
                "moving": "estimated from the upright head of a capture that never stands still",
                "height": f"{HEAD_JOINT_FRACTION:g} x --height"}[calib.head_source]
    lines = [
        f"calibrated from {calib.source}:",
        f"  floor z       {calib.floor_z:+.3f} m  ({_FLOOR_HOW[calib.floor_source]})",
        f"  head height   {calib.head_height:.3f} m  (head joint above the floor, standing; {head_how})",
        f"  height        {calib.height:.3f} m  (stature estimate, head height / {HEAD_JOINT_FRACTION:g})",
        f"  arm span      {arm}",
        f"  body scale    {calib.body_scale:.4f}  (x {template_name}, rest head height "
        f"{rest_head_height(template_rest):.3f} m)",
        "residuals:",
    ]
    for key, value in r.items():
        limit = f"  (max {_LIMITS[key]:g})" if key in _LIMITS else ""
        lines.append(f"  {key:<28} {value:+.4f}{limit}")
    return "\n".join(lines)


def run_command(args: argparse.Namespace) -> int:
    from ..headset.features import load_tracker_log

    signals = load_tracker_log(args.log)
    rest, head_height, name = template_rest_joints(args.template)
    calib = calibrate(signals, rest, floor_z=args.floor, height=args.height, window_seconds=args.window,
                      search_seconds=args.seconds, require_still=not args.allow_moving, source=str(args.log),
                      template_head_height=head_height)
    print(_report(calib, name, rest))
    calib.save(args.out)
    print(f"wrote {args.out}")
    return 0
