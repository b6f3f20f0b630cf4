"""Latency and throughput of the faithful AvatarPoser vs the default causal model, on 1 CPU thread.

Run: ``.venv/bin/python benchmarks/bench_inference.py [--quick] [--latency-only]``. Prints
medians, all measured in this run (weights are random, as timing does not depend on them, except
for ``StreamingPoser.step`` of the default model: the shipped checkpoint, whose output smoothing
is part of the step):

* the causal network alone on one new frame at batch 1: torch (``forward`` with a
  ``KVCache``) and the exported ONNX step graph run by onnxruntime on one thread
  (``OnnxStep``, fp32 and int8);
* the arm IK alone on one frame ('fast' and the paper's 'adam');
* ``StreamingPoser.step`` end to end (network, smoothing, root placement, floor contact, fast
  IK) for the faithful model, the shipped full model and the shipped streaming student
  (``load_checkpoint('streaming')``, 1 block; both run the int8 ``OnnxStep``), with the share
  of the student's step spent in each part;
* offline throughput (``Predictor.predict`` on one long sequence), frames/s;
* training step time at each model's preset batch (bfloat16 autocast as in
  ``train.py``), and per supervised frame.
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from avatarposer.headset.features import TrackerSignals, tracker_features
from avatarposer.geometry.ik import refine_arms, two_bone_ik
from avatarposer.learn.predictor import Predictor
from avatarposer.learn.networks import build_model
from avatarposer.learn.checkpoint import load_checkpoint
from avatarposer.data.motion import Motion
from avatarposer.learn.onnx_step import OnnxStep
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS
from avatarposer.runtime.streaming import StreamingPoser
from avatarposer.learn.train import MotionWindows, TrainConfig, pose_loss
from timing import median_seconds

MODELS = ("avatarposer", "default")


def _signals(frames: int) -> TrackerSignals:
    rng = np.random.default_rng(0)
    t = np.arange(frames)[:, None, None] / 60
    poses = 0.3 * np.sin(2 * np.pi * (0.5 + rng.random((1, 22, 3))) * t + 6 * rng.random((1, 22, 3)))
    poses[:, 0] = (math.pi / 2, 0, 0)
    trans = np.concatenate([0.8 * t[:, 0], 0 * t[:, 0], 0.9 + 0 * t[:, 0]], -1)
    return TrackerSignals.from_motion(Motion(poses, trans, NEUTRAL_REST_JOINTS, 60))


def interleaved_medians(functions: dict, repeats: int, rounds: int = 5) -> dict[str, float]:
    """Median seconds per call of each function, measured in ``rounds`` interleaved rounds (so a
    busy spell of the machine hits every function alike): the median of the rounds' medians."""
    per_round = {name: [] for name in functions}
    for _ in range(rounds):
        for name, fn in functions.items():
            per_round[name].append(median_seconds(fn, max(1, repeats // rounds)))
    return {name: float(np.median(times)) for name, times in per_round.items()}


def _frames(signals: TrackerSignals, start: int = 60):
    """Endless (previous, rotations, positions) frames from ``start`` on, wrapping before the end."""
    t = start
    while True:
        yield (signals.rotations[t - 1], signals.positions[t - 1]), signals.rotations[t], signals.positions[t]
        t = t + 1 if t + 1 < len(signals.positions) else start


def _on_frames(call, signals: TrackerSignals):
    """A no-argument function running ``call(previous, rotations, positions)`` on the next frame of
    ``signals``, after 60 warm-up frames (a full window of history)."""
    frames = _frames(signals)
    for _ in range(60):
        call(*next(frames))
    return lambda: call(*next(frames))


def network_latency(signals: TrackerSignals, repeats: int) -> dict[str, float]:
    """Median seconds of the default network alone on one new frame after a full window of history
    (and of the 1-block streaming student's int8 step)."""
    model = build_model("default").eval()
    steps = {"onnxruntime fp32": OnnxStep(model, quantize="none"), "onnxruntime int8": OnnxStep(model, quantize="int8"),
             "student (1 block) int8": OnnxStep(build_model("default", num_layers=1).eval(), quantize="int8")}
    features = tracker_features(torch.as_tensor(signals.rotations), torch.as_tensor(signals.positions)).float()
    cache = model.new_cache()
    with torch.inference_mode():
        model(features[None, :59], cache)
    rows = iter(range(59, len(features)))

    @torch.inference_mode()
    def torch_step():
        t = next(rows, None)
        model(features[None, t:t + 1] if t is not None else features[None, -1:], cache)

    functions = {"torch (KVCache)": torch_step, **{name: _on_frames(step, signals) for name, step in steps.items()}}
    return interleaved_medians(functions, repeats)


def streaming_latency(signals: TrackerSignals, repeats: int) -> dict[str, float]:
    """Median seconds per ``StreamingPoser.step`` (network, smoothing, root, fast IK) after a full window:
    the faithful model, and the shipped default model (with its output smoothing and int8 ONNX step)."""
    posers = {"faithful avatarposer": StreamingPoser(Predictor(build_model("avatarposer")), NEUTRAL_REST_JOINTS),
              "default (shipped, full)": StreamingPoser(load_checkpoint("default"), NEUTRAL_REST_JOINTS),
              "streaming student (shipped)": StreamingPoser(load_checkpoint("streaming"), NEUTRAL_REST_JOINTS)}
    functions = {name: _on_frames(lambda _, rotations, positions, poser=poser: poser.step(rotations, positions), signals)
                 for name, poser in posers.items()}
    return interleaved_medians(functions, repeats)


def step_parts(signals: TrackerSignals, repeats: int) -> dict[str, float]:
    """Median seconds of each part of the student's ``StreamingPoser.step`` on one frame after a full
    window (each part on the same frame, so the parts add up to about the step)."""
    from avatarposer.headset.features import is_rotation
    from avatarposer.learn.predictor import RotationSmoother

    poser = StreamingPoser(load_checkpoint("streaming"), NEUTRAL_REST_JOINTS)
    for t in range(61):
        poser.step(signals.rotations[t], signals.positions[t])
    previous, rotations, positions = (signals.rotations[59], signals.positions[59]), signals.rotations[60], signals.positions[60]
    local = poser._network(previous, (rotations, positions))
    smoother = RotationSmoother(poser.predictor.smoothing)
    trans = positions[poser._head] - poser._head_offset(local)
    contact, hands = poser._contact, positions[None, poser._hands]
    planted, after = contact(local, trans, 1 / 60)  # the stream's next frame: a foot planted, leg IK runs
    parts = {"input checks": lambda: is_rotation(rotations).all(),
             "network (int8 ONNX)": lambda: poser._causal(previous, rotations, positions),
             "output smoothing": lambda: smoother(local[None]),
             "root from the head": lambda: positions[poser._head] - poser._head_offset(local),
             "floor contact (legs IK)": lambda: contact(local, trans, 1 / 60),  # the same frame again: planted
             "arm IK (collar + 2-bone)": lambda: two_bone_ik(planted[None], after[None], poser.rest_joints, hands)}
    return interleaved_medians(parts, repeats)


def ik_latency(signals: TrackerSignals, repeats: int) -> dict[str, float]:
    """Median seconds of one frame's arm IK: the numpy 'fast' core and the torch 'adam' refinement."""
    motion = Predictor(build_model("default")).predict_motion(signals, NEUTRAL_REST_JOINTS, ik="none")
    local, trans = motion.local_rotmats()[:1], motion.trans[:1]
    hands = signals.positions[:1, 1:3]
    fast = median_seconds(lambda: two_bone_ik(local, trans, NEUTRAL_REST_JOINTS, hands), repeats)
    args = (torch.as_tensor(local), torch.as_tensor(trans), torch.as_tensor(NEUTRAL_REST_JOINTS), torch.as_tensor(hands))
    adam = median_seconds(lambda: refine_arms(*args, method="adam"), max(5, repeats // 20))
    return {"fast": fast, "adam": adam}


def throughput(name: str, features: torch.Tensor) -> float:
    """Frames per second of causal offline prediction on one long sequence."""
    predictor = Predictor(build_model(name))
    predictor.predict(features[:100])  # warm-up
    return len(features) / median_seconds(lambda: predictor.predict(features), 3)


def training_step(name: str, data_dir, repeats: int) -> tuple[float, int]:
    """Median seconds per optimisation step at the model's preset batch, and frames supervised per step."""
    config = TrainConfig.for_model(name, iters=1)
    data = MotionWindows(data_dir, "train", 3, config.window)
    model = build_model(name)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    generator = torch.Generator().manual_seed(0)

    def step():
        loss, _ = pose_loss(model, *data.sample(config.batch_size, generator), config.orientation_weight, config.bf16)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    step()  # warm-up
    targets = config.batch_size * (config.window if model.per_frame else 1)
    return median_seconds(step, repeats), targets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (a smoke test)")
    parser.add_argument("--latency-only", action="store_true", help="only the per-frame streaming latencies")
    args = parser.parse_args()
    torch.set_num_threads(1)
    repeats = 20 if args.quick else 200
    signals = _signals(60 + repeats + 1)
    print("torch threads: 1; medians over", repeats, "frames / repeats")

    network = network_latency(signals, repeats)
    ik = ik_latency(signals, repeats)
    stream = streaming_latency(signals, repeats)
    parts = step_parts(signals, repeats)
    print("\ndefault network alone, one new frame at batch 1, 1 thread [ms]")
    base = network["torch (KVCache)"]
    for name, seconds in network.items():
        print(f"  {name:<28} {1e3 * seconds:7.3f}   ({seconds / base:.2f}x of torch)")
    print(f"\narm IK alone, one frame [ms]: fast {1e3 * ik['fast']:.3f}   adam (paper, 5 steps) {1e3 * ik['adam']:.3f}")
    print("\nStreamingPoser.step end to end (network + smoothing + root + fast IK), 1 thread [ms]")
    faithful = stream["faithful avatarposer"]
    for name, seconds in stream.items():
        print(f"  {name:<34} {1e3 * seconds:7.3f}   (faithful / this: {faithful / seconds:5.1f}x)")
    print("  target: <= 0.300 ms per frame (p50); these are medians of interleaved rounds")
    print("\nwhere the streaming student's step goes, one frame, 1 thread [ms]")
    for name, seconds in parts.items():
        print(f"  {name:<34} {1e3 * seconds:7.3f}")
    print(f"  {'sum of the parts':<34} {1e3 * sum(parts.values()):7.3f}")
    if args.latency_only:
        return

    long = _signals(600 if args.quick else 3000)
    features = tracker_features(torch.as_tensor(long.rotations), torch.as_tensor(long.positions)).float()
    fps = {name: throughput(name, features) for name in MODELS}
    print(f"\noffline causal prediction, one {len(features)}-frame sequence [frames/s]")
    for name in MODELS:
        print(f"  {name:<12} {fps[name]:10.0f}")
    print(f"  ratio default / avatarposer: {fps['default'] / fps['avatarposer']:.1f}x")

    with tempfile.TemporaryDirectory() as tmp:
        names = []
        for i in range(4):
            clip = _signals(200)
            motion = Predictor(build_model("default")).predict_motion(clip, NEUTRAL_REST_JOINTS, ik="none")
            names.append(f"m{i}.npz")
            motion.save(Path(tmp) / names[-1])
        (Path(tmp) / "train.txt").write_text("\n".join(names))
        steps = {name: training_step(name, tmp, 3 if args.quick else 5) for name in MODELS}
    print("\ntraining step at the preset batch (faithful 256 x 40 frames -> 256 targets; default 32 x 80 -> 2560)")
    for name in MODELS:
        seconds, targets = steps[name]
        print(f"  {name:<12} {seconds:7.2f} s/step   {1e6 * seconds / targets:8.1f} us per supervised frame")
    per_target = {name: steps[name][0] / steps[name][1] for name in MODELS}
    print(f"  ratio per supervised frame avatarposer / default: {per_target['avatarposer'] / per_target['default']:.1f}x")


if __name__ == "__main__":
    main()
