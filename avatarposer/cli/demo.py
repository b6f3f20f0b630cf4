"""``avatarposer demo``: headset + two controllers in, full-body avatar out, checked in MuJoCo.

The main job end to end, on a fresh machine with no data, as a headset user sees it:

1. ground truth: a real held-out mocap clip from ``../shared`` when it is there,
   else a synthetic clip (or ``--input`` a BVH, a motion ``.npz``, or a tracker
   log ``.csv``/``.npz`` from a headset, which has no ground truth);
2. tracker log: the head and wrist poses a headset and controllers report, at the
   headset's rate (``--rate``, default 90 Hz), written to ``OUT/trackers.csv``;
3. that log alone is read back -- no skeleton, no size: the user is calibrated from
   its first seconds (floor, height, body scale; or ``--calibration me.json``), the
   log is resampled to the model's 60 Hz, the shipped model predicts the full body
   causally with fast IK, and the prediction comes back at the log's timestamps
   -> ``OUT/prediction.npz`` (and ``prediction.bvh``, ``calibration.json``); with
   ``--clean`` its stance feet are first pinned to the floor under the trackers
   (:func:`sim_eval.clean.clean_motion`);
4. accuracy against the ground truth (MPJPE, MPJVE, jitter, hand error, ...), beside
   what the performer's true skeleton at 60 Hz gives (``--no-reference`` skips it);
5. physical plausibility of prediction and ground truth in MuJoCo (foot skating,
   penetration, floating, self-contacts, residual root force);
6. a headless video with the ground-truth ghost and tracker markers
   (``OUT/demo.mp4``), a contact sheet (``OUT/demo.png``), and targets for a
   tracking controller (``OUT/targets.npz``, ``OUT/humanoid.xml``);
7. ``OUT/summary.json`` with every number printed.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..atomic import write_json
from ..data.synthetic import KINDS as SYNTHETIC_KINDS
from ..demo import DEMO_CLIP, ground_truth, headset_log
from ..geometry.ik import IK_METHODS
from ..geometry.skeleton import FPS_RANGE
from ..headset.features import TrackerSignals, load_tracker_log, save_tracker_log
from ..learn.predictor import DEVICES
from ._types import float_in

MAX_SECONDS = 600.0  # [s] synthetic clip length: ten minutes is 36,000 frames at 60 Hz


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", type=Path, help="a BVH file, a motion .npz, or a tracker log (.csv, or .npz with "
                        "positions/quaternions); default: a synthetic clip")
    parser.add_argument("--synthetic", choices=SYNTHETIC_KINDS, help="use a synthetic clip of this kind (the default "
                        f"when ../shared is missing: walk); otherwise the real test clip {DEMO_CLIP} from ../shared")
    parser.add_argument("--seconds", type=float_in(1.0, MAX_SECONDS, "s"), default=8.0,
                        help=f"synthetic clip length [s] (default 8; 1-{MAX_SECONDS:g})")
    parser.add_argument("--checkpoint", default="default", help="model checkpoint, or 'default' for the shipped one")
    parser.add_argument("--ik", choices=IK_METHODS, default="fast", help="arm IK (default fast)")
    parser.add_argument("--device", choices=DEVICES, default="auto",
                        help="where the network runs: auto (default: CUDA, else MPS, else the CPU), cpu, cuda, mps")
    parser.add_argument("--rate", type=float_in(*FPS_RANGE, "Hz"), default=90.0, help="rate [Hz] of the headset log "
                        f"made from a ground truth (default 90, as Quest and SteamVR headsets; {FPS_RANGE[0]:g}-"
                        f"{FPS_RANGE[1]:g})")
    parser.add_argument("--calibration", type=Path, help="the user's calibration (avatarposer calibrate); default: "
                        "measured from the log's first seconds")
    parser.add_argument("--no-reference", action="store_true", help="skip the true-skeleton 60 Hz reference row")
    parser.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    parser.add_argument("--no-video", action="store_true", help="skip the MP4 and contact sheet")
    parser.add_argument("--clean", action="store_true", help="clean up the prediction (sim_eval.clean: stance feet "
                        "pinned by whole-body IK under the trackers) before saving and scoring it")


def run_command(args: argparse.Namespace) -> int:
    import torch

    from ..evaluate.ground_truth import true_body_scale
    from ..headset.calibration import Calibration
    from ..evaluate.metrics import markdown_rows, markdown_table, sequence_metrics
    from ..learn.checkpoint import load_checkpoint
    from ..runtime.pipeline import floor_relative, predict_from_trackers
    from ..headset.resample import motion_at_times

    torch.set_num_threads(1)
    from sim_eval import render  # picks the headless GL backend before anything imports mujoco

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    summary: dict = {}

    gt, source = ground_truth(args.input, args.synthetic, args.seconds, out)
    if gt is None:
        signals = load_tracker_log(args.input)
    else:
        signals = headset_log(gt, args.rate)
        save_tracker_log(signals, out / "trackers.csv")
        signals = load_tracker_log(out / "trackers.csv")  # what a user has: the log alone
    print(f"input: {source}: {len(signals.positions)} tracker frames at {signals.fps:g} Hz"
          + (f" -> {out / 'trackers.csv'}" if gt is not None else ""))

    predictor = load_checkpoint(args.checkpoint, device=args.device)
    calibration = Calibration.load(args.calibration) if args.calibration else None
    start = time.perf_counter()
    result = predict_from_trackers(predictor, signals, calibration, ik=args.ik)
    ms = 1000 * (time.perf_counter() - start) / result.motion_60hz.num_frames
    cal = result.calibration
    cal.save(out / "calibration.json")
    pred = result.motion
    clean_ms = None
    if args.clean:
        from sim_eval.clean import clean_motion

        start = time.perf_counter()
        pred = clean_motion(pred, floor_relative(signals, cal.floor_z))
        clean_ms = 1000 * (time.perf_counter() - start) / pred.num_frames
    pred.save(out / "prediction.npz")
    from ..data.retarget import export_bvh

    export_bvh(pred, out / "prediction.bvh")
    summary["input"] = {"source": source, "frames": len(signals.positions), "rate_hz": signals.fps,
                        "gap_frames_60hz": int(result.gap.sum())}
    summary["calibration"] = {"source": "given" if args.calibration else "measured from the log",
                              "floor_z": cal.floor_z, "head_height": cal.head_height, "height": cal.height,
                              "arm_span": cal.arm_span, "body_scale": cal.body_scale}
    summary["model"] = {"checkpoint": args.checkpoint, "name": predictor.name, "ik": args.ik, "ms_per_frame": ms,
                        "clean_ms_per_frame": clean_ms}
    print(f"calibration ({summary['calibration']['source']}): floor z {cal.floor_z:+.3f} m, head joint "
          f"{cal.head_height:.3f} m above it, height ~{cal.height:.2f} m, body scale {cal.body_scale:.3f}"
          + (f", arm span {cal.arm_span:.2f} m" if cal.arm_span else "") + f" -> {out / 'calibration.json'}")
    print(f"prediction: {predictor.name} + {args.ik} IK at 60 Hz, {ms:.2f} ms/frame, back at the log's "
          f"{signals.fps:g} Hz timestamps -> {out / 'prediction.npz'}, prediction.bvh")
    if clean_ms is not None:
        print(f"clean-up: stance feet pinned under the trackers, {clean_ms:.2f} ms/frame")

    gt_at_log = None
    if gt is not None:
        gt_at_log = motion_at_times(gt, result.times)
        rows = {"tracker log alone (calibrated)": sequence_metrics(pred, gt_at_log)}
        if not args.no_reference:
            true_skeleton = predictor.predict_motion(TrackerSignals.from_motion(gt), gt.rest_joints, ik=args.ik,
                                                     body_scale=true_body_scale(predictor, gt.rest_joints))
            rows["true skeleton, 60 Hz (reference)"] = sequence_metrics(true_skeleton, gt)
        summary["accuracy"] = rows
        print("\naccuracy against the ground truth:\n" + markdown_table(rows))

    from sim_eval.metrics import plausibility_metrics

    rows = {"prediction": plausibility_metrics(pred)}
    if gt_at_log is not None:
        rows["ground truth"] = plausibility_metrics(gt_at_log)
    summary["plausibility"] = rows
    keys = list(rows["prediction"])
    print("\nphysical plausibility (MuJoCo):")
    print(markdown_rows(["metric", *rows], [[k, *(f"{r[k]:.4g}" for r in rows.values())] for k in keys]), end="")

    from sim_eval.export import export_motion

    export_motion(pred, out / "targets.npz", "npz")
    export_motion(pred, out / "humanoid.xml", "mjcf")
    print(f"\ntracking targets -> {out / 'targets.npz'}, humanoid -> {out / 'humanoid.xml'}")

    if not args.no_video:
        result = render.render_motion(pred, out / "demo.mp4", reference=gt_at_log, contact_sheet_path=out / "demo.png")
        summary["video"] = {"path": str(result.video), "frames": result.num_frames, "render_fps": result.render_fps}
        print(f"video -> {result.video} ({result.num_frames} frames, rendered at {result.render_fps:.0f} frames/s), "
              f"contact sheet -> {result.contact_sheet}")
    write_json(out / "summary.json", summary)
    print(f"summary -> {out / 'summary.json'}")
    return 0
