"""Turn a training run into the shipped model: weights only, output smoothing, training facts.

    .venv/bin/python scripts/ship_model.py RUN/ckpt.pt --lower 0.5 --upper 0.6 \
        --data-note "Bandai Namco ... content split" [--out avatarposer/assets/default_model.pt]

``--lower``/``--upper`` are the ``RotationSmoother`` weights that ``scripts/tune_smoothing.py``
picks on training clips. The optimizer and RNG states are dropped; the run's config, step count
and training seconds go under ``training``; ``training_rest_joints`` and ``training_head_height``
are copied from the run.
"""
from __future__ import annotations

import argparse
import platform
from pathlib import Path

import torch

from avatarposer.learn.checkpoint import model_from_checkpoint, save_weights
from avatarposer.learn.predictor import smoothing_alpha

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("run_checkpoint", type=Path)
parser.add_argument("--lower", type=float, required=True, help="smoothing weight of the root and legs")
parser.add_argument("--upper", type=float, required=True, help="smoothing weight of the other joints")
parser.add_argument("--data-note", required=True, help="what the model was trained on, for the checkpoint")
parser.add_argument("--machine-note", default=f"{platform.machine()} CPU, 1 torch thread")
parser.add_argument("--out", type=Path, default=Path("avatarposer/assets/default_model.pt"))
args = parser.parse_args()

ckpt = torch.load(args.run_checkpoint, map_location="cpu", weights_only=True)
model = model_from_checkpoint(ckpt, str(args.run_checkpoint))
training = {"steps": int(ckpt["step"]), "seconds": float(ckpt["elapsed_s"]), "data": args.data_note,
            "machine": args.machine_note, "config": ckpt["config"]}
save_weights(model, args.out, smoothing=torch.as_tensor(smoothing_alpha(args.lower, args.upper)), training=training,
             training_rest_joints=ckpt["training_rest_joints"], training_head_height=ckpt["training_head_height"])
print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB): {training['steps']} steps, "
      f"{training['seconds'] / 60:.1f} min, head height {ckpt['training_head_height']:.3f} m")
