"""Pick the default model's output smoothing on TRAINING clips (never the test split).

    .venv/bin/python scripts/tune_smoothing.py RUN/ckpt.pt DATA_DIR [--clips 24]

Grid over (lower, upper) filter weights of ``RotationSmoother``; keeps the pair with
the lowest MPJPE among those whose jitter is at most 1.2x the ground truth's, and
prints it with the whole grid.
"""
from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import torch

from avatarposer.headset.features import TrackerSignals
from avatarposer.evaluate.metrics import aggregate, sequence_metrics
from avatarposer.learn.checkpoint import load_checkpoint
from avatarposer.learn.predictor import smoothing_alpha
from avatarposer.data.motion import Motion

parser = argparse.ArgumentParser()
parser.add_argument("checkpoint")
parser.add_argument("data", type=Path)
parser.add_argument("--clips", type=int, default=24)
args = parser.parse_args()
torch.set_num_threads(1)
names = [n.strip() for n in (args.data / "train.txt").read_text().splitlines() if n.strip()]
clips = [Motion.load(args.data / n) for n in names[:: max(1, len(names) // args.clips)][: args.clips]]
predictor = load_checkpoint(args.checkpoint)
results = {}
for lower, upper in itertools.product((1.0, 0.5, 0.35, 0.25, 0.15), (1.0, 0.8, 0.6, 0.45)):
    predictor.smoothing = smoothing_alpha(lower, upper)
    rows = [sequence_metrics(predictor.predict_motion(TrackerSignals.from_motion(m), m.rest_joints), m) for m in clips]
    results[(lower, upper)] = aggregate(rows)
    r = results[(lower, upper)]
    print(f"lower {lower:.2f} upper {upper:.2f}: MPJPE {r['mpjpe']:.2f} MPJVE {r['mpjve']:.2f} "
          f"jitter {r['jitter']:.2f} (GT {r['jitter_gt']:.2f})", flush=True)
ok = {k: r for k, r in results.items() if r["jitter"] <= 1.2 * r["jitter_gt"]} or results
best = min(ok, key=lambda k: ok[k]["mpjpe"])
print(f"best: lower={best[0]} upper={best[1]}")
