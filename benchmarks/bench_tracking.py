"""Trackability of real clips with the default physics tracker: a table per clip and seed, and the tracker's bar.

Run: ``.venv/bin/python benchmarks/bench_tracking.py --quick`` (3 clips of 2-2.5 s, about 3 CPU min
on one core) or without ``--quick`` for the full list (DeepMimic's non-acrobatic clips, Bandai runs,
a plain and a stitched Bandai walk; about 25 CPU s per simulated second each). Clips come from
``../shared/data`` (extracted to a temporary folder, never into the project).

Columns: tracked seconds over the clip's length, whether it fell, the mean global MPJPE [cm] over the
tracked frames, the residual force [body weights] (0: none, the default), ``TrackingResult.success``
(the one success rule, ``sim_eval.tracking.SUCCESS_*``), CPU and wall seconds per simulated second.

The bar (it was ``test_default_planner_tracks_a_real_walk_closely`` in tests/): the default planner
tracks the first 2.5 s of Bandai ``walk_normal_001`` without a fall and within 5 cm mean MPJPE.
``--threads N`` runs the planner's rollouts on N threads (``mujoco.rollout`` ``nthread``).
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")

import dataclasses  # noqa: E402
import tarfile  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

from avatarposer.data.dataset import load_motion_file  # noqa: E402
from avatarposer.data.motion import Motion  # noqa: E402
from sim_eval.tracking import FRAME_HZ, TrackingConfig, stitch_motions, track_motion  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
BANDAI = DATA / "bandai-namco-research-motiondataset-2.tar.xz"
DEEPMIMIC = DATA / "deepmimic-motions.tar.xz"
BAR_CLIP = "bandai walk_normal_001"
BAR_SECONDS = 2.5  # [s] tracked without a fall ...
BAR_MPJPE_CM = 5.0  # ... within this mean MPJPE [cm]


@dataclasses.dataclass(frozen=True)
class Clip:
    """A benchmark clip: ``name``, the archive members it is made of (several: stitched), the seconds tracked."""

    name: str
    archive: Path
    members: tuple[str, ...]
    seconds: float | None = None  # None: the whole clip


QUICK: tuple[Clip, ...] = (
    Clip(BAR_CLIP, BANDAI, ("_walk_normal_001.bvh",), BAR_SECONDS),
    Clip("deepmimic walk (3 cycles)", DEEPMIMIC, ("motions/humanoid3d_walk.txt",) * 3, 2.0),
    Clip("bandai run_active_001", BANDAI, ("_run_active_001.bvh",), 2.0),
)
FULL: tuple[Clip, ...] = QUICK[:1] + (
    Clip("bandai walk_normal_001 (whole)", BANDAI, ("_walk_normal_001.bvh",)),
    Clip("bandai walk_normal_004 + 005 (stitched)", BANDAI, ("_walk_normal_004.bvh", "_walk_normal_005.bvh")),
    Clip("bandai run_normal_001", BANDAI, ("_run_normal_001.bvh",)),
    Clip("bandai run_active_001", BANDAI, ("_run_active_001.bvh",)),
    *(Clip(f"deepmimic {k} (3 cycles)", DEEPMIMIC, (f"motions/humanoid3d_{k}.txt",) * 3)  # loops of ~1 s, stitched
      for k in ("walk", "jog", "run")),
    *(Clip(f"deepmimic {k}", DEEPMIMIC, (f"motions/humanoid3d_{k}.txt",))
      for k in ("punch", "zombie_walk", "stealthy_walk")),
    Clip("deepmimic long_walk1", DEEPMIMIC, ("motions/long/humanoid3d_long_walk1.txt",)),
)


def extract(clips: tuple[Clip, ...], folder: Path) -> dict[str, Path]:
    """Archive member suffix -> extracted file under ``folder``, one pass over each archive."""
    found: dict[str, Path] = {}
    for archive in {c.archive for c in clips}:
        if not archive.is_file():
            raise SystemExit(f"{archive} is missing: the benchmark needs ../shared beside the checkout")
        wanted = {m for c in clips if c.archive == archive for m in c.members}
        with tarfile.open(archive, "r:xz") as tar:
            for member in tar:
                hit = next((w for w in wanted if member.name.endswith(w)), None)
                if hit and hit not in found:
                    member.name = Path(member.name).name
                    tar.extract(member, folder, filter="data")
                    found[hit] = folder / member.name
                    if wanted <= found.keys():
                        break
    return found


def load(clip: Clip, files: dict[str, Path]) -> Motion:
    """The clip at the tracker's rate, on the floor (the importers' rule), stitched and cut as it says."""
    loaded = {m: load_motion_file(files[m], fps=FRAME_HZ) for m in set(clip.members)}
    motions = [loaded[m] for m in clip.members]
    if len(set(clip.members)) == 1 < len(motions):  # a loop played again: end to end, heading and position carried on
        motion = stitch_motions(motions, blend_seconds=0.0, search_seconds=0.0)
    else:  # other clips: the default motion-graph seams
        motion = stitch_motions(motions) if len(motions) > 1 else motions[0]
    if clip.seconds is not None:
        motion = motion.slice(0, min(motion.num_frames, int(round(clip.seconds * motion.fps)) + 1))
    return motion


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 short clips (the bar's walk, a DeepMimic walk, a run)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="planner seeds, a row each (0)")
    parser.add_argument("--threads", type=int, default=0, help="rollout threads (mujoco.rollout nthread; 0: this one)")
    parser.add_argument("--clips", nargs="+", default=None, metavar="NAME",
                        help="only the clips whose names contain one of these")
    args = parser.parse_args()
    clips = QUICK if args.quick else FULL
    if args.clips:
        clips = tuple(c for c in clips if any(k in c.name for k in args.clips))
    rows, bar = [], None
    with tempfile.TemporaryDirectory() as tmp:
        files = extract(clips, Path(tmp))
        motions = {c.name: load(c, files) for c in clips}
    header = (f"| clip | seed | tracked / length [s] | fell | MPJPE [cm] | residual_force_bw | success "
              f"| CPU s / sim s | wall s / sim s |")
    print(f"default tracker, rollouts on {args.threads or 1} thread(s)\n")
    print(header)
    print("|---|---:|---:|---|---:|---:|---|---:|---:|")
    for clip in clips:
        for seed in args.seeds:
            result = track_motion(motions[clip.name], config=TrackingConfig(seed=seed, nthread=args.threads))
            r = result.report()
            rows.append((clip.name, seed, r))
            print(f"| {clip.name} | {seed} | {r['tracked_seconds']:.2f} / {r['duration_seconds']:.2f} "
                  f"| {'yes' if r['fell'] else 'no'} | {r['mpjpe_cm']:.2f} | {r['residual_force_bw']:.2f} "
                  f"| {'yes' if r['success'] else 'no'} | {r['cpu_seconds_per_simulated_second']:.1f} "
                  f"| {r['wall_seconds_per_simulated_second']:.1f} |", flush=True)
            if clip.name == BAR_CLIP and clip.seconds == BAR_SECONDS:
                met = not r["fell"] and r["residual_force_bw"] == 0.0 and r["mpjpe_cm"] < BAR_MPJPE_CM
                bar = met if bar is None else bar and met
    if bar is not None:
        print(f"\nbar: the first {BAR_SECONDS:g} s of {BAR_CLIP} tracked without a fall within {BAR_MPJPE_CM:g} cm "
              f"(every seed): {'met' if bar else 'NOT met'}")


if __name__ == "__main__":
    main()
