"""Rendering speed of :mod:`sim_eval.render`: median frames/s over repeats.

Renders a synthetic walk with a noisy copy as the prediction and the walk as
the reference (ghost layout: two humanoids, error colours, tracker markers),
and reports the median over ``--repeats`` of (a) frames/s of rendering alone
(``MotionRenderer.frame``) and (b) frames/s of the whole ``render_motion``
call (rendering, H.264 encoding, file write).

    .venv/bin/python benchmarks/bench_render.py [--width 640 --height 480 --frames 90 --repeats 3]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_eval.render import MotionRenderer, render_motion  # noqa: E402  (sets MUJOCO_GL before mujoco loads)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from avatarposer.data.synthetic import synthetic_motion  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--frames", type=int, default=90, help="video frames per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--layout", default="ghost", choices=("ghost", "side"))
    args = parser.parse_args()

    fps = 30.0
    gt = synthetic_motion("walk", seconds=args.frames / fps, fps=fps)
    noise = np.random.default_rng(0).normal(0.0, 0.05, gt.poses.shape)
    pred = dataclasses.replace(gt, poses=gt.poses + noise, source="noisy walk")

    render_only, end_to_end = [], []
    with MotionRenderer(pred, gt, layout=args.layout, width=args.width, height=args.height, fps=fps) as renderer:
        renderer.frame(0)  # warm-up: shader compilation, texture upload
        for _ in range(args.repeats):
            start = time.perf_counter()
            for k in range(renderer.num_frames):
                renderer.frame(k)
            render_only.append(renderer.num_frames / (time.perf_counter() - start))
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            start = time.perf_counter()
            result = render_motion(pred, Path(tmp) / "bench.mp4", gt, layout=args.layout, width=args.width,
                                   height=args.height, fps=fps)
            end_to_end.append(result.num_frames / (time.perf_counter() - start))
    print(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')} mujoco {mujoco.__version__}, {args.width}x{args.height}, "
          f"{args.layout} layout, {args.frames} frames x {args.repeats} repeats, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"render only  : median {statistics.median(render_only):6.1f} frames/s "
          f"(runs: {', '.join(f'{v:.1f}' for v in render_only)})")
    print(f"render + mp4 : median {statistics.median(end_to_end):6.1f} frames/s "
          f"(runs: {', '.join(f'{v:.1f}' for v in end_to_end)})")


if __name__ == "__main__":
    main()
