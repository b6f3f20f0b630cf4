"""The user's number: tracker input alone, at a headset's rate, for performers of unknown size.

Each clip is written as the README's tracker CSV at ``--rate`` Hz and read back the way
``avatarposer demo --input log.csv`` reads it: calibrated from the log, resampled to 60 Hz,
predicted, the skeleton refitted to the prediction, returned at the log's timestamps. Beside it,
the same clip predicted at 60 Hz with the performer's true skeleton given. The ratio of the two
MPJPEs is what calibration costs.

Two kinds of clips:

* re-proportioned (``DATA``'s ``--split`` list, every n-th of ``--clips``; or ``--bodies FILE...``):
  each on ``BODIES``: the performer's own body, the README's 12 % taller / shorter bodies, and
  bodies 15 % taller / shorter with legs x0.92 / x1.08 and arms x0.92 / x1.08 in the four
  combinations (``synthetic.reproportion_motion``);
* other performers (``--own FILE...``, any file ``data import`` reads: BVH, DeepMimic, motion
  .npz; ``--fps-in PATTERN=FPS`` for wrong headers): each on its own body, grouped by folder.

Prints one line per clip and body, then the table (means over clips; the ratio of the mean MPJPEs
and the largest per-clip ratio; leg and arm length and body scale of the calibrated skeleton
against the true one, mean absolute error).

    .venv/bin/python scripts/measure_tracker_only.py [DATA] [--clips 10] [--split test] [--bodies FILE...]
        [--own FILE...] [--fps-in salsa/=60] [--seconds 20] [--rate 90] [--physics] [--json OUT]
        [--checkpoint CKPT]
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from avatarposer.evaluate.ground_truth import true_body_scale
from avatarposer.data.dataset import fps_override, load_motion_file, parse_fps_overrides
from avatarposer.demo import headset_log
from avatarposer.headset.features import TrackerSignals, load_tracker_log, save_tracker_log
from avatarposer.evaluate.metrics import sequence_metrics
from avatarposer.learn.checkpoint import load_checkpoint
from avatarposer.data.motion import DEFAULT_FPS, Motion
from avatarposer.runtime.pipeline import predict_from_trackers
from avatarposer.headset.resample import motion_at_times
from avatarposer.data.synthetic import reproportion_motion

BODIES = {"training body": (1.0, 1.0, 1.0), "12% taller": (1.12, 1.05, 0.95), "12% shorter": (0.88, 0.95, 1.05)}
BODIES.update({f"{'15% taller' if s > 1 else '15% shorter'}, legs x{legs:g}, arms x{arms:g}": (s, legs, arms)
               for s in (1.15, 0.85) for legs in (1.08, 0.92) for arms in (1.08, 0.92)})
PHYSICS = ("floating_mean_cm", "penetration_mean_cm", "foot_skate_speed_cm_s")
_LEGS = ((1, 4, 7), (2, 5, 8))  # hip, knee, ankle
_ARMS = ((16, 18, 20), (17, 19, 21))  # shoulder, elbow, wrist


def chain_length(rest: np.ndarray, chains) -> float:
    """[m] mean length of two three-joint chains (22,3) rest joints."""
    return float(np.mean([np.linalg.norm(rest[a] - rest[b]) + np.linalg.norm(rest[b] - rest[c]) for a, b, c in chains]))


parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("data", type=Path, nargs="?", help="a built data set (avatarposer data build): its --split clips")
parser.add_argument("--clips", type=int, default=10, help="clips of DATA (every n-th of the list)")
parser.add_argument("--split", default="test", help="which list of DATA: test (default) or test_seen")
parser.add_argument("--bodies", type=Path, nargs="*", default=[], help="more clips to re-proportion (motion files)")
parser.add_argument("--own", type=Path, nargs="*", default=[], help="other performers' clips, on their own bodies")
parser.add_argument("--fps-in", nargs="*", default=[], help="PATTERN=FPS: true frame rates for wrong headers")
parser.add_argument("--seconds", type=float, default=20.0, help="at most this much of each clip [s]")
parser.add_argument("--rate", type=float, default=90.0)
parser.add_argument("--physics", action="store_true", help="also the MuJoCo plausibility metrics")
parser.add_argument("--json", type=Path)
parser.add_argument("--checkpoint", default="default", help="model checkpoint (default: the shipped model)")
args = parser.parse_args()
torch.set_num_threads(1)
if args.physics:
    import sim_eval.render  # noqa: F401  (headless GL before mujoco)
    from sim_eval.metrics import plausibility_metrics
rules = parse_fps_overrides(args.fps_in)


def load(path: Path) -> Motion:
    motion = load_motion_file(path, DEFAULT_FPS, fps_in=fps_override(path.as_posix(), rules))
    return motion.slice(0, min(motion.num_frames, int(round(args.seconds * motion.fps))))


jobs = []  # (clip name, group, motion, bodies)
if args.data is not None:
    names = [n.strip() for n in (args.data / f"{args.split}.txt").read_text().splitlines() if n.strip()]
    for name in names[:: max(1, len(names) // args.clips)][: args.clips]:
        jobs.append((Path(name).stem, None, Motion.load(args.data / name), BODIES))
jobs += [(p.stem, None, load(p), BODIES) for p in args.bodies]
jobs += [(p.stem, p.parent.name, load(p), {"own body": (1.0, 1.0, 1.0)}) for p in args.own]

predictor = load_checkpoint(args.checkpoint)
results: dict[str, dict[str, list[float]]] = {}
with tempfile.TemporaryDirectory() as tmp:
    for name, group, clip, bodies in jobs:
        for body, (scale, legs, arms) in bodies.items():
            gt = clip if (scale, legs, arms) == (1.0, 1.0, 1.0) else reproportion_motion(clip, scale, legs, arms)
            log = Path(tmp) / "trackers.csv"
            save_tracker_log(headset_log(gt, args.rate), log)
            result = predict_from_trackers(predictor, load_tracker_log(log))
            gt_at_log = motion_at_times(gt, result.times)
            tracker_only = sequence_metrics(result.motion, gt_at_log)
            true = predictor.predict_motion(TrackerSignals.from_motion(gt), gt.rest_joints,
                                            body_scale=true_body_scale(predictor, gt.rest_joints))
            reference = sequence_metrics(true, gt)
            rest, true_rest = result.calibration.rest_joints, gt.rest_joints
            values = {"mpjpe_tracker_csv": tracker_only["mpjpe"], "mpjpe_true_skeleton": reference["mpjpe"],
                      "clip_ratio": tracker_only["mpjpe"] / reference["mpjpe"],
                      "lower_pe_tracker_csv": tracker_only["lower_pe"], "lower_pe_true_skeleton": reference["lower_pe"],
                      "leg_error_pct": 100 * abs(chain_length(rest, _LEGS) / chain_length(true_rest, _LEGS) - 1),
                      "arm_error_pct": 100 * abs(chain_length(rest, _ARMS) / chain_length(true_rest, _ARMS) - 1),
                      "body_scale_error_pct": 100 * abs(result.calibration.body_scale
                                                        / true_body_scale(predictor, true_rest) - 1)}
            if args.physics:
                p, g, r = plausibility_metrics(result.motion), plausibility_metrics(gt_at_log), plausibility_metrics(true)
                values.update({k: p[k] for k in PHYSICS})
                values.update({f"{k}_true_skeleton": r[k] for k in PHYSICS})
                values.update({f"{k}_gt": g[k] for k in PHYSICS})
            row = body if group is None else f"{group} ({body})"
            for k, v in values.items():
                results.setdefault(row, {}).setdefault(k, []).append(float(v))
            print(f"{row:>36} {name:<44} " + " ".join(f"{k}={v:.3f}" for k, v in values.items()), flush=True)

print(f"\ntracker CSV at {args.rate:g} Hz, at most {args.seconds:g} s of each clip (means over clips)\n")
keys = [k for k in next(iter(results.values())) if k != "clip_ratio"]
print("| body | clips | " + " | ".join(keys) + " | ratio | max clip ratio |\n|---|---|" + "---|" * (len(keys) + 2))
summary = {}
for row, values in results.items():
    mean = {k: float(np.mean(v)) for k, v in values.items()}
    mean["ratio"] = mean["mpjpe_tracker_csv"] / mean["mpjpe_true_skeleton"]
    mean["max_clip_ratio"] = float(np.max(values["clip_ratio"]))
    mean["clips"] = len(values["clip_ratio"])
    summary[row] = mean
    print(f"| {row} | {mean['clips']} | " + " | ".join(f"{mean[k]:.2f}" for k in keys)
          + f" | {mean['ratio']:.3f} | {mean['max_clip_ratio']:.3f} |")
if args.json:
    args.json.write_text(json.dumps(summary, indent=2))
