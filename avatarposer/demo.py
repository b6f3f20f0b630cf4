"""The pieces of ``avatarposer demo`` that need no simulator: its clip, its ground truth, and
the headset log made from a ground truth. The demo itself, which checks the prediction in
MuJoCo, renders it and exports it (``sim_eval``), is ``avatarposer/cli/demo.py``.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .data.motion import DEFAULT_FPS, Motion
from .errors import AvatarPoserError
from .headset.features import TrackerSignals


# A clip of the shipped model's test split (never seen in training), used when ../shared is there.
DEMO_CLIP = "dataset-2_walk-turn-left_active_006.bvh"
SHARED_ARCHIVE = Path("data") / "bandai-namco-research-motiondataset-2.tar.xz"


def find_demo_clip(out_dir: Path) -> Path | None:
    """Extract ``DEMO_CLIP`` from ``../shared`` (beside the checkout or the working folder) into ``out_dir``."""
    import tarfile

    for shared in (Path(__file__).resolve().parents[2] / "shared", Path.cwd().parent / "shared"):
        archive = shared / SHARED_ARCHIVE
        if archive.is_file():
            with tarfile.open(archive, "r:xz") as tar:
                for member in tar:
                    if member.name.endswith("/" + DEMO_CLIP):
                        member.name = DEMO_CLIP
                        tar.extract(member, out_dir, filter="data")
                        return out_dir / DEMO_CLIP
    return None


def is_tracker_log(path: Path) -> bool:
    """True for an ``.npz`` with tracker-log keys; unreadable files go on to the motion reader's typed error."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return "quaternions" in f.files
    except Exception:  # noqa: BLE001 -- zip and format errors: Motion.load names the problem
        return False


def ground_truth(input_path: Path | None, synthetic: str | None, seconds: float, out_dir: Path
                 ) -> tuple[Motion | None, str]:
    """The demo's ground-truth motion at 60 fps and a description of its source.

    ``input_path`` (``--input``): a BVH, a motion ``.npz``, or a tracker log (``.csv``, or ``.npz``
    with tracker-log keys), which has no ground truth: (None, the path). Without it, the clip
    ``synthetic`` (a ``synthetic.KINDS`` name) of ``seconds`` [s], or else ``DEMO_CLIP`` from
    ``../shared`` (extracted into ``out_dir``), or else, with a message, a synthetic walk.
    """
    path, source = input_path, str(input_path)
    if path is None and not synthetic:
        path, source = find_demo_clip(out_dir), DEMO_CLIP
        if path is None:
            synthetic = "walk"
            print("../shared is not here: using a synthetic walk")
    if path is None:
        from .data.synthetic import synthetic_motion

        motion = synthetic_motion(synthetic, seconds=seconds, fps=DEFAULT_FPS, seed=0)
        return motion, f"synthetic {synthetic}, {seconds:g} s"
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        from .data.retarget import retarget_bvh

        return retarget_bvh(path, fps=DEFAULT_FPS), source
    if suffix == ".csv" or (suffix == ".npz" and is_tracker_log(path)):
        return None, source
    if suffix == ".npz":
        return Motion.load(path).resample(DEFAULT_FPS), source
    raise AvatarPoserError(f"{path}: --input must be a .bvh, a motion .npz, or a tracker log .csv/.npz")


def headset_log(motion: Motion, rate: float) -> TrackerSignals:
    """The head and wrist poses of ``motion`` as a headset at ``rate`` [Hz] would log them (with timestamps)."""
    from .headset.resample import motion_at_times

    times = np.arange(0.0, motion.duration - 1.0 / motion.fps + 1e-9, 1.0 / rate)
    signals = TrackerSignals.from_motion(motion_at_times(motion, times))
    return dataclasses.replace(signals, times=times, fps=rate)
