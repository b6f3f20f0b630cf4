"""Throughput of the physical-plausibility metrics on one core (frames per second, median of repeats).

Run: ``.venv/bin/python benchmarks/bench_sim_metrics.py``. Target: >= 20k frames/s for the
kinematic metrics (replay with mj_kinematics + body-body mj_collision, ground, skating, jitter).
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from avatarposer.data.motion import Motion  # noqa: E402
from avatarposer.data.synthetic import synthetic_motion  # noqa: E402
from sim_eval.metrics import evaluate_plausibility, humanoid_for  # noqa: E402
from sim_eval.replay import motion_to_qpos, replay_kinematics  # noqa: E402
from timing import median_seconds  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    walk = synthetic_motion("walk", seconds=20.0)
    reps = -(-args.frames // walk.num_frames)
    motion = Motion(np.tile(walk.poses, (reps, 1, 1))[:args.frames], np.tile(walk.trans, (reps, 1))[:args.frames],
                    walk.rest_joints, walk.fps, "synthetic walk")
    model = humanoid_for(motion)
    qpos = motion_to_qpos(motion)
    n = motion.num_frames
    results = {
        "replay (mj_kinematics)": median_seconds(lambda: replay_kinematics(model, qpos), args.repeats),
        "replay + self-collision": median_seconds(lambda: replay_kinematics(model, qpos, self_contacts=True), args.repeats),
        "kinematic metrics (all)": median_seconds(lambda: evaluate_plausibility(motion, model, dynamics=False), args.repeats),
    }
    short = motion.slice(0, min(n, 2000))
    dyn = median_seconds(lambda: evaluate_plausibility(short, model, dynamics=True), max(1, args.repeats // 2))
    print(f"{n} frames, median of {args.repeats} runs, 1 thread")
    for name, sec in results.items():
        print(f"  {name:<28} {n / sec:>10,.0f} frames/s")
    print(f"  {'with inverse dynamics':<28} {short.num_frames / dyn:>10,.0f} frames/s ({short.num_frames} frames)")
    target = n / results["kinematic metrics (all)"]
    print(f"kinematic metrics target 20,000 frames/s: {'met' if target >= 20_000 else 'NOT met'}")


if __name__ == "__main__":
    main()
