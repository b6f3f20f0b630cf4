"""Peak memory (RSS) and wall time of ``sim-eval``, ``render`` and ``track`` on long motions, each in a child process.

The commands replay a motion in chunks (``sim_eval.replay.CHUNK_FRAMES`` frames of MuJoCo state at a time),
so their memory stays flat in the clip's length. Target (issue 23): a 1e6-frame motion (4.6 h at 60 fps,
``skeleton.MAX_FRAMES``) in under 2 GB; before the chunking, ``sim-eval`` and ``render`` reached about 7 GB
and then a ``MemoryError``.

    .venv/bin/python benchmarks/bench_long_motion.py [--frames 1000000] [--eval-frames 100000]
                                                     [--render-frames 10000] [--track-seconds 120] [--no-dynamics]

The motion is a synthetic 20 s walk tiled on a treadmill (its forward drift taken out, so it stays near the
origin). Rows: ``sim-eval`` of the first ``--eval-frames`` and of all frames (with inverse dynamics unless
``--no-dynamics``); ``render`` (64x48) of the first ``--render-frames`` frames at 30 video frames/s and of the
whole motion at 1 video frame/s (16,667 video frames from every chunk of a 1e6-frame motion: rendering 1e6
frames at 30 fps would take hours); ``track`` of the whole motion with a tiny planner, stopped after
``--track-seconds`` (it sets up its targets, then tracks until the humanoid falls). Peak RSS is the child's ``ru_maxrss`` (``os.wait4``), the motion itself included
(0.55 GB at 1e6 frames as float64, plus ``Motion.load``'s float32 copy while it converts).
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa"), "OMP_NUM_THREADS": "1",
       "PYTHONPATH": str(REPO)}


def treadmill_walk(frames: int):
    """A ``frames``-frame synthetic walk at 60 fps: a 20 s walk tiled, its horizontal drift removed per tile."""
    import numpy as np

    from avatarposer.data.motion import Motion
    from avatarposer.data.synthetic import synthetic_motion

    walk = synthetic_motion("walk", seconds=20.0)
    n = walk.num_frames
    trans = walk.trans.copy()
    trans[:, :2] -= np.outer(np.arange(n) / (n - 1), trans[-1, :2] - trans[0, :2])
    reps = -(-frames // n)
    return Motion(np.tile(walk.poses, (reps, 1, 1))[:frames], np.tile(trans, (reps, 1))[:frames],
                  walk.rest_joints, walk.fps, f"treadmill walk, {frames} frames")


def write_motions(folder: Path, frames: int, prefixes: list[int]) -> None:
    """Write ``long.npz`` (``frames`` frames) and ``first_N.npz`` for each N in ``prefixes`` to ``folder``."""
    motion = treadmill_walk(frames)
    motion.save(folder / "long.npz")
    for n in prefixes:
        motion.slice(0, n).save(folder / f"first_{n}.npz")


def run_child(args: list[str], timeout: float | None = None) -> tuple[float, float, str]:
    """Run ``python -m avatarposer.cli ARGS``; (peak RSS [GB], wall time [s], outcome).

    This process imports nothing big: a child's ``ru_maxrss`` starts from its parent's peak (Linux counts
    the memory it shares between fork and exec).
    """
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "avatarposer.cli", *args], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    outcome = None
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if timeout is not None and time.perf_counter() - start > timeout:
            proc.send_signal(signal.SIGKILL)
            outcome = f"stopped after {timeout:g} s"
            pid, status, usage = os.wait4(proc.pid, 0)
            break
        time.sleep(0.2)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    if outcome is None:
        err = proc.stderr.read().strip().splitlines()
        outcome = "ok" if proc.returncode == 0 else f"exit {proc.returncode}: {err[-1] if err else ''}"[:120]
    proc.stderr.close()
    return usage.ru_maxrss / 1024 ** 2, wall, outcome  # ru_maxrss is in KiB on Linux


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000, help="frames of the long motion (1e6)")
    parser.add_argument("--eval-frames", type=int, nargs="*", default=[100_000],
                        help="also sim-eval the first this many frames, one row each (1e5)")
    parser.add_argument("--render-frames", type=int, nargs="*", default=[10_000],
                        help="also render the first this many frames at 30 frames/s, one row each (1e4)")
    parser.add_argument("--track-seconds", type=float, default=120.0, help="stop track after this long [s] (120)")
    parser.add_argument("--no-dynamics", action="store_true", help="sim-eval without inverse dynamics (faster)")
    parser.add_argument("--write", type=Path, help=argparse.SUPPRESS)  # in a child: write the motions here
    args = parser.parse_args()
    prefixes = sorted(f for f in {*args.eval_frames, *args.render_frames} if f < args.frames)
    if args.write is not None:
        sys.path.insert(0, str(REPO))
        write_motions(args.write, args.frames, prefixes)
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        subprocess.run([sys.executable, __file__, "--write", str(tmp), "--frames", str(args.frames),
                        "--eval-frames", *map(str, args.eval_frames), "--render-frames", *map(str, args.render_frames)],
                       env=ENV, check=True)
        paths = {args.frames: tmp / "long.npz", **{f: tmp / f"first_{f}.npz" for f in prefixes}}
        print(f"motion: {args.frames} frames at 60 fps, {paths[args.frames].stat().st_size / 1e6:.0f} MB npz",
              flush=True)
        dynamics = ["--no-dynamics"] if args.no_dynamics else []
        jobs = [("sim-eval", f, ["sim-eval", str(paths[f]), "--json", str(tmp / f"m{f}.json"), *dynamics], None)
                for f in sorted({*[f for f in args.eval_frames if f in paths], args.frames})]
        jobs += [(f"render --fps {fps}", f, ["render", str(paths[f]), "--out", str(tmp / f"r{f}.mp4"), "--width",
                                            "64", "--height", "48", "--fps", str(fps)], None)
                 for f, fps in [*[(f, 30) for f in args.render_frames if f in paths], (args.frames, 1)]]
        jobs.append(("track", args.frames, ["track", str(paths[args.frames]), "--json", str(tmp / "t.json"),
                                            "--samples", "2", "--horizon", "0.05"], args.track_seconds))
        for name, frames, command, timeout in jobs:
            rss, wall, outcome = run_child(command, timeout)
            rows.append((name, frames, rss, wall, outcome))
            print(f"  {name:<16} {frames:>9} frames  peak RSS {rss:5.2f} GB  {wall:7.1f} s  {outcome}", flush=True)
    worst = max(r[2] for r in rows)
    print(f"largest peak RSS {worst:.2f} GB; target < 2 GB for {args.frames} frames: "
          f"{'met' if worst < 2.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
