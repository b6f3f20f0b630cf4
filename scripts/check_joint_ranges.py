"""Every imported frame of whole mocap sets against the humanoid's joint ranges, the spine split and flat feet.

For each set (a folder, a tar archive or files of BVH clips; DeepMimic ``.txt`` motions when
``avatarposer.data.deepmimic`` exists), every clip is imported as ``data build`` does (60 fps, on the floor)
and measured:

* joint ranges: per frame and joint, how far the local rotation lies beyond
  ``skeleton.JOINT_RANGES_DEG`` (``skeleton.joint_range_excess_deg``); the bar is 5 deg;
* the spine: each of spine1-3's flexion (x Euler angle) against an even third of the chain's total
  (pelvis to spine3) and against its neighbour; the bar is 15 deg; mean spine2/spine3 flexion;
* the feet: per clip and foot, the median over the planted frames of the toe's sole height minus the
  heel's (``floor.planted_heel_toe_difference``); the bar is 0.5 cm.

Usage::

    python scripts/check_joint_ranges.py bandai=../shared/data/bandai-namco-research-motiondataset-2.tar.xz \\
        acrnn=../shared/data/cmu-acrnn-bvh.tar.xz --fps-in salsa/=60 --workers 2 [--limit N] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from avatarposer.data.dataset import fps_override, parse_fps_overrides  # noqa: E402
from avatarposer.data.floor import planted_heel_toe_difference  # noqa: E402
from avatarposer.geometry.skeleton import JOINT_NAMES, joint_range_excess_deg  # noqa: E402

RANGE_BAR_DEG, SPINE_BAR_DEG, FOOT_BAR_CM = 5.0, 15.0, 0.5
SPINE = (3, 6, 9)


def spine_flexion_deg(motion) -> tuple[np.ndarray, np.ndarray]:
    """(T,3) [deg] flexion (x Euler angle, intrinsic XYZ) of spine1-3, and (T,) that of an even split of the
    chain's total rotation (pelvis to spine3: a third of its rotation vector)."""
    local = motion.local_rotmats()
    flex = np.stack([Rotation.from_matrix(local[:, j]).as_euler("XYZ", degrees=True)[:, 0] for j in SPINE], -1)
    total = Rotation.from_matrix(local[:, SPINE[0]] @ local[:, SPINE[1]] @ local[:, SPINE[2]])
    return flex, Rotation.from_rotvec(total.as_rotvec() / 3).as_euler("XYZ", degrees=True)[:, 0]


def measure(motion) -> dict:
    """The figures of one imported clip (see the module docstring)."""
    excess = joint_range_excess_deg(motion.local_rotmats())  # (T,22)
    flex, even = spine_flexion_deg(motion)
    feet = planted_heel_toe_difference(motion) * 100.0
    worst = excess.max(0)
    over = (excess > RANGE_BAR_DEG).sum(0)
    return {"frames": int(motion.num_frames), "frames_over": int((excess > RANGE_BAR_DEG).any(1).sum()),
            "worst_excess_deg": {JOINT_NAMES[j]: round(float(worst[j]), 2) for j in np.flatnonzero(worst > 0)},
            "frames_over_by_joint": {JOINT_NAMES[j]: int(over[j]) for j in np.flatnonzero(over)},
            "spine_even_dev_deg": float(np.abs(flex - even[:, None]).max()),
            "spine_adjacent_deg": float(np.abs(np.diff(flex, axis=1)).max()),
            "spine_flexion_mean_deg": [round(float(v), 2) for v in flex.mean(0)],
            "heel_toe_cm": [None if np.isnan(v) else round(float(v), 3) for v in feet]}


def _load(path: str, fps_in: float | None):
    """A clip as ``data import`` reads it: at 60 fps, on the floor."""
    if path.lower().endswith(".txt"):  # DeepMimic, at its own rate and height
        from avatarposer.data.deepmimic import load_deepmimic
        from avatarposer.data.floor import place_on_floor
        from avatarposer.data.motion import DEFAULT_FPS

        return place_on_floor(load_deepmimic(path)).resample(DEFAULT_FPS)
    from avatarposer.data.dataset import load_motion_file

    return load_motion_file(path, fps_in=fps_in) if fps_in is not None else load_motion_file(path)


def _job(args) -> tuple[str, str, dict | str]:
    set_name, name, path, data, fps_in = args
    try:
        with tempfile.TemporaryDirectory(prefix="check-ranges-") as tmp:
            if data is not None:
                path = os.path.join(tmp, Path(name).name)
                Path(path).write_bytes(data)
            return set_name, name, measure(_load(path, fps_in))
    except Exception as exc:  # reported, not fatal
        return set_name, name, f"{type(exc).__name__}: {str(exc)[:200]}"


def _is_clip(name: str, data_or_path, suffixes: tuple[str, ...]) -> bool:
    """A motion clip: a BVH, or (with the DeepMimic reader) a ``.txt`` that is a JSON object, not a character file."""
    lower = name.lower()
    if not lower.endswith(suffixes):
        return False
    if not lower.endswith(".txt"):
        return True
    head = data_or_path[:64] if isinstance(data_or_path, bytes) else Path(data_or_path).read_bytes()[:64]
    return head.lstrip().startswith(b"{") and "character" not in lower


def _clips(set_name: str, source: Path, rules, limit: int | None, suffixes: tuple[str, ...], every: int = 1):
    count = seen = 0
    if source.is_file() and ".tar" in source.name:
        with tarfile.open(source, "r|*") as tar:
            for member in tar:
                if not (member.isfile() and member.name.lower().endswith(suffixes)):
                    continue
                data = tar.extractfile(member).read()
                seen += 1
                if _is_clip(member.name, data, suffixes) and (seen - 1) % every == 0:
                    yield set_name, member.name, None, data, fps_override(member.name, rules)
                    count += 1
                    if limit and count >= limit:
                        return
    else:
        files = sorted(source.rglob("*")) if source.is_dir() else [source]
        for p in files:
            if not (p.is_file() and _is_clip(p.name, str(p), suffixes)):
                continue
            seen += 1
            if (seen - 1) % every == 0:
                rel = p.relative_to(source).as_posix() if source.is_dir() else p.name
                yield set_name, rel, str(p), None, fps_override(rel, rules)
                count += 1
                if limit and count >= limit:
                    return


def summarise(results: dict) -> dict:
    """Per set: clips, frames, frames beyond the range bar, the worst joints, the spine and feet figures."""
    ok = {k: v for k, v in results.items() if isinstance(v, dict)}
    frames = sum(v["frames"] for v in ok.values())
    over = sum(v["frames_over"] for v in ok.values())
    worst: dict[str, float] = {}
    by_joint: dict[str, int] = {}
    for v in ok.values():
        for j, e in v["worst_excess_deg"].items():
            worst[j] = max(worst.get(j, 0.0), e)
        for j, e in v.get("frames_over_by_joint", {}).items():
            by_joint[j] = by_joint.get(j, 0) + e
    feet = np.array([x for v in ok.values() for x in v["heel_toe_cm"] if x is not None])
    flex = np.array([v["spine_flexion_mean_deg"] for v in ok.values()]) if ok else np.zeros((0, 3))
    return {"clips": len(ok), "failed": len(results) - len(ok), "frames": frames, "frames_over_5deg": over,
            "frames_over_pct": round(100.0 * over / max(frames, 1), 3),
            "clips_over_5deg": sum(v["frames_over"] > 0 for v in ok.values()),
            "worst_excess_deg": dict(sorted(worst.items(), key=lambda kv: -kv[1])[:8]),
            "frames_over_pct_by_joint": {j: round(100.0 * n / max(frames, 1), 2)
                                         for j, n in sorted(by_joint.items(), key=lambda kv: -kv[1])[:8]},
            "spine_even_dev_deg_max": round(max((v["spine_even_dev_deg"] for v in ok.values()), default=0.0), 2),
            "spine_adjacent_deg_max": round(max((v["spine_adjacent_deg"] for v in ok.values()), default=0.0), 2),
            "spine_flexion_mean_deg": [round(float(x), 2) for x in flex.mean(0)] if len(flex) else [],
            "heel_toe_cm_median_abs": round(float(np.median(np.abs(feet))), 3) if feet.size else None,
            "heel_toe_cm_max_abs": round(float(np.abs(feet).max()), 3) if feet.size else None,
            "feet_over_0.5cm": int((np.abs(feet) > FOOT_BAR_CM).sum()), "feet": int(feet.size)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sets", nargs="+", help="NAME=PATH: a folder, tar archive or file of clips")
    parser.add_argument("--fps-in", nargs="+", default=[], metavar="PATTERN=FPS",
                        help="source frame rates for clips whose header is wrong (as data build --fps-in)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--limit", type=int, default=None, help="clips per set (default: all)")
    parser.add_argument("--every", type=int, default=1, help="every N-th clip of each set (default: all)")
    parser.add_argument("--json", type=Path, help="write every clip's figures here")
    args = parser.parse_args(argv)
    rules = parse_fps_overrides(args.fps_in)
    try:
        import avatarposer.data.deepmimic  # noqa: F401
        suffixes = (".bvh", ".txt")
    except ImportError:
        suffixes = (".bvh",)
    results: dict[str, dict] = {}
    start = time.time()
    if not all("=" in s for s in args.sets):
        parser.error("sets are NAME=PATH")
    jobs = (job for item in args.sets for job in _clips(item.split("=", 1)[0], Path(item.split("=", 1)[1]), rules,
                                                        args.limit, suffixes, args.every))
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        for set_name, name, result in pool.imap_unordered(_job, jobs):
            results.setdefault(set_name, {})[name] = result
    summary = {name: summarise(clips) for name, clips in results.items()}
    print(json.dumps(summary, indent=1))
    print(f"{sum(len(c) for c in results.values())} clips in {time.time() - start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "clips": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
