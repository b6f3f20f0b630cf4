"""``avatarposer export-onnx --out model.onnx``: write the streaming network's step graph for engines.

The graph (``learn/onnx_step.py``) takes the previous and the current frame's tracker
poses and the key/value cache, and returns the frame's 22 local rotations and
the next cache; ``docs/onnx.md`` documents its inputs and outputs, and the file
carries the same text in its ``metadata_props``. After writing, the command runs
the file with onnxruntime on a synthetic walk and prints its largest difference
from the torch model, so a broken export never goes unnoticed.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..errors import AvatarPoserError
from ._types import one_of


def configure_parser(parser: argparse.ArgumentParser) -> None:
    from ..learn.onnx_step import OPSET, OPSETS, QUANTIZE

    parser.add_argument("--checkpoint", default="default",
                        help="model checkpoint (.pt) or 'default' (the shipped causal model)")
    parser.add_argument("--out", type=Path, required=True, help="ONNX file to write (.onnx)")
    parser.add_argument("--quantize", choices=QUANTIZE, default="int8",
                        help="int8: int8 weights in the transformer blocks, for onnxruntime on CPUs (default); "
                             "none: float32 throughout, for engines without integer matrix products "
                             "(e.g. Unity Sentis)")
    parser.add_argument("--opset", type=one_of(*OPSETS), choices=OPSETS, default=OPSET,
                        help=f"ONNX opset (default {OPSET}; 15 for engines that stop there, e.g. Unity Sentis 2.1)")


CHECK_FRAMES = 120  # synthetic walk frames of the check: more than the window, so the cache wraps


def check_against_torch(model, path: Path, frames: int = CHECK_FRAMES) -> float:
    """Largest |rotation-matrix entry| difference between the step graph file run by onnxruntime
    and the torch model, over ``frames`` frames of a synthetic walk (``frames - 1`` poses)."""
    import torch

    from ..headset.features import TrackerSignals, tracker_features
    from ..learn.predictor import Predictor
    from ..learn.onnx_step import OnnxStep, read_metadata
    from ..data.synthetic import synthetic_motion

    signals = TrackerSignals.from_motion(synthetic_motion("walk", seconds=frames / 60.0), model.num_inputs)
    rot = torch.as_tensor(signals.rotations, dtype=torch.float32)
    pos = torch.as_tensor(signals.positions, dtype=torch.float32)
    reference = Predictor(model).predict(tracker_features(rot, pos)).double().numpy()
    step = OnnxStep(model, quantize=read_metadata(path)["quantize"], path=path)
    got = np.stack([step((signals.rotations[t - 1], signals.positions[t - 1]), signals.rotations[t],
                         signals.positions[t]) for t in range(1, len(signals.positions))])
    return float(np.abs(got - reference).max())


def run_command(args: argparse.Namespace) -> int:
    from ..learn.checkpoint import load_checkpoint
    from ..learn.onnx_step import export_step_onnx, input_names, output_names, read_metadata

    if args.out.suffix != ".onnx":
        raise AvatarPoserError(f"{args.out}: the output file must end in .onnx")
    model = load_checkpoint(args.checkpoint).model
    path = export_step_onnx(model, args.out, quantize=args.quantize, opset=args.opset)
    meta = read_metadata(path)
    layers = int(meta["num_layers"])
    difference = check_against_torch(model, path)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, quantize={meta['quantize']}, opset {meta['opset']}): "
          f"{meta['num_inputs']} trackers, window {meta['window']}, {layers} layers, "
          f"cache {json.loads(meta['cache_shape'])} per layer")
    print(f"  inputs:  {', '.join(input_names(layers))}")
    print(f"  outputs: {', '.join(output_names(layers))}")
    print(f"  max |difference| from the torch model (rotation-matrix entries, {CHECK_FRAMES - 1} frames of a "
          f"synthetic walk): {difference:.1e}")
    return 0
