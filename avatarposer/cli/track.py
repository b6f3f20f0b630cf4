"""``avatarposer track MOTION [MOTION ...] --json REPORT.json [--out SIM.npz] [--video V.mp4]``: physics tracking.

Simulates the MuJoCo humanoid following the motion with the MPPI tracking
controller of :mod:`sim_eval.tracking` (no residual force unless
``--residual-force``) and writes the JSON report (``duration_seconds``,
``tracked_seconds``, ``fell``, ``mpjpe_cm``, ``residual_force_bw``,
``cpu_seconds``, ...), the simulated motion and a video of it over the target.
Several motions are stitched into one (:func:`sim_eval.tracking.stitch_motions`).
See docs/tracking.md.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import AvatarPoserError
from ._types import (MAX_PROCESSES, ROLLOUT_THREADS, fraction, non_negative_float, non_negative_int, positive_float,
                     positive_int, seed)

MAX_SECONDS = 3600.0  # [s] tracked motion: an hour
MAX_BLEND = 10.0  # [s] cross-fade between stitched clips
MAX_STITCH_SEARCH = 2.0  # [s] each end of a seam; the search compares every pair of frames in the two spans
MAX_SAMPLES = 512  # MPPI rollouts per replan (16 x the default)
MAX_HORIZON = 2.0  # [s] MPPI horizon (4 x the default); rollout memory grows with samples x horizon
MAX_GAIN_SCALE = 10.0  # servo stiffness factor; the plant's 1/480 s step was chosen for the default gains


def configure_parser(parser: argparse.ArgumentParser) -> None:
    from sim_eval.mpc import MPPIConfig
    from sim_eval.tracking import FRAME_HZ

    parser.description = __doc__.split("\n\n")[1].replace("\n", " ")
    parser.add_argument("motions", type=Path, nargs="+", metavar="MOTION", help="motion .npz file(s); several are "
                        "stitched in sequence")
    parser.add_argument("--json", type=Path, required=True, metavar="REPORT.json", help="write the report here")
    parser.add_argument("--out", type=Path, metavar="SIM.npz", help="write the simulated motion here")
    parser.add_argument("--video", type=Path, metavar="V.mp4", help="render the simulation over the target here")
    parser.add_argument("--residual-force", action="store_true",
                        help="help the pelvis with a residual-force spring (reported in body weights)")
    parser.add_argument("--blend", type=non_negative_float(MAX_BLEND, "s"), default=0.5,
                        help=f"cross-fade between stitched motions [s] (0.5; at most {MAX_BLEND:g}; 0: none)")
    parser.add_argument("--stitch-search", type=non_negative_float(MAX_STITCH_SEARCH, "s"), default=1.0,
                        help="search this long [s] at each end of a seam for the best-matching cut (1.0; at most "
                             f"{MAX_STITCH_SEARCH:g}; 0: cut at the ends)")
    parser.add_argument("--seconds", type=positive_float(MAX_SECONDS, "s"),
                        help=f"track only the first SECONDS of the (stitched) motion (at most {MAX_SECONDS:g})")
    parser.add_argument("--seed", type=seed(), default=0, help="planner noise seed (0)")
    planner = MPPIConfig()
    parser.add_argument("--samples", type=positive_int(MAX_SAMPLES, low=2), default=planner.num_samples,
                        help=f"MPPI rollouts per replan ({planner.num_samples}; 2-{MAX_SAMPLES})")
    parser.add_argument("--horizon", type=positive_float(MAX_HORIZON, "s"), default=planner.horizon,
                        help=f"MPPI horizon [s] ({planner.horizon:g}; at most {MAX_HORIZON:g})")
    parser.add_argument("--replan-hz", type=positive_float(FRAME_HZ, "Hz"), default=planner.replan_hz,
                        help=f"MPPI replanning rate [Hz] ({planner.replan_hz:g}; at most {FRAME_HZ:g}, dividing it "
                             "into whole frames: 60, 30, 20, 15, ...)")
    parser.add_argument("--decay", type=fraction(low_open=True), default=planner.decay,
                        help=f"warm-start decay per replan, in (0, 1] ({planner.decay:g})")
    parser.add_argument("--threads", type=non_negative_int(MAX_PROCESSES), default=ROLLOUT_THREADS,
                        help=f"rollout threads, 0-{MAX_PROCESSES} (default {ROLLOUT_THREADS}, one per core; 0: the "
                             "calling thread; the result does not depend on it)")
    parser.add_argument("--torque-feedforward", action="store_true",
                        help="add the reference's support torques (inverse dynamics, the ground carrying the "
                        "body through the stance feet) to the servo targets")
    parser.add_argument("--gain-scale", type=positive_float(MAX_GAIN_SCALE), default=1.0,
                        help=f"multiplies every servo stiffness (1; at most {MAX_GAIN_SCALE:g})")


def run_command(args: argparse.Namespace) -> int:
    for path, suffix in ((args.json, ".json"), (args.out, ".npz"), (args.video, ".mp4")):
        if path is not None and path.suffix.lower() != suffix:
            raise AvatarPoserError(f"{path}: must end in {suffix}")
    if args.video is not None:
        from sim_eval import render  # picks a headless GL backend before MuJoCo is imported

    from avatarposer.atomic import write_json
    from sim_eval.mpc import MPPIConfig
    from sim_eval.replay import load_motion
    from sim_eval.tracking import TrackingConfig, stitch_motions, track_motion

    motions = [load_motion(p) for p in args.motions]
    motion = stitch_motions(motions, args.blend, args.stitch_search) if len(motions) > 1 else motions[0]
    if args.seconds is not None:
        motion = motion.slice(0, int(round(args.seconds * motion.fps)) + 1)
    planner = MPPIConfig(num_samples=args.samples, horizon=args.horizon, replan_hz=args.replan_hz, decay=args.decay)
    config = TrackingConfig(mppi=planner, seed=args.seed, nthread=args.threads,
                            torque_feedforward=args.torque_feedforward, gain_scale=args.gain_scale)
    result = track_motion(motion, residual_force=args.residual_force, config=config)
    report = {"motions": [str(p) for p in args.motions], **result.report()}
    write_json(args.json, report)
    print(result.summary())
    print(f"wrote {args.json}")
    simulated = result.simulated_motion()
    if args.out is not None:
        simulated.save(args.out)
        print(f"wrote {args.out}")
    if args.video is not None:
        # The tracked span only, plus 32 frames or 1 s over which the resampling splines settle to the whole motion's
        span = min(motion.num_frames, int(simulated.duration * motion.fps) + max(32, int(motion.fps)) + 2)
        target = motion.slice(0, span).resample(simulated.fps).slice(0, simulated.num_frames)
        video = render.render_motion(simulated, args.video, reference=target)
        print(f"wrote {video.video}")
    return 0
