"""``avatarposer export MOTION --format npz|h5|phc|mjcf --out PATH [--track [--residual-force]]``.

Writes the targets for humanoid tracking controllers (:func:`sim_eval.export.export_motion`;
the formats are in :mod:`sim_eval.export`'s docstring) and, with ``--track``, prints how
well the MPPI controller of :mod:`sim_eval.tracking` follows the motion.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from sim_eval.export import FORMATS, PHC_GENDERS, SUFFIX_FORMATS, export_motion
from sim_eval.replay import check_motion

from ..data.motion import Motion
from ..errors import AvatarPoserError


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``avatarposer export``."""
    parser.add_argument("motion", type=Path, help="motion .npz")
    parser.add_argument("--format", choices=FORMATS, help="npz / h5: dm_control reference trajectory; "
                        "phc: PHC motion pickle; mjcf: the subject's humanoid (default: from the --out suffix)")
    parser.add_argument("--out", type=Path, help="output file (required unless only --track)")
    parser.add_argument("--clip-name", help="clip key in h5/phc files (default: the motion file's stem)")
    parser.add_argument("--body-model", type=Path, help="phc: SMPL/SMPL-H model .npz to fit the betas to the "
                        "motion's skeleton (default: zero betas; the skeleton is written either way)")
    parser.add_argument("--gender", choices=tuple(PHC_GENDERS), default="neutral",
                        help="phc: the gender of --body-model, written as PHC's gender")
    parser.add_argument("--track", action="store_true",
                        help="also simulate the MPPI tracking controller (sim_eval.tracking; see avatarposer track) "
                        "on the motion and print how well it tracks")
    parser.add_argument("--residual-force", action="store_true",
                        help="with --track: add the residual root wrench (see sim_eval.tracking)")


def run_command(args: argparse.Namespace) -> int:
    """Export ``args.motion`` and/or print its tracking result."""
    if args.out is None and not args.track:
        raise AvatarPoserError("give --out PATH (and --format), or --track")
    motion = Motion.load(args.motion)
    fmt = args.format or (SUFFIX_FORMATS.get(args.out.suffix.lower()) if args.out is not None else None)
    if fmt != "mjcf":  # every other target (and tracking) needs a replayable motion: name the file in the error
        check_motion(motion, str(args.motion))
    if args.out is not None:
        clip_name = args.clip_name or args.motion.stem
        path = export_motion(motion, args.out, args.format, clip_name, args.body_model, args.gender)
        print(f"wrote {path}")
    if args.track:
        from sim_eval.tracking import track_motion

        print(track_motion(motion, residual_force=args.residual_force).summary())
    return 0

