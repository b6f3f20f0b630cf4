"""``avatarposer data import|export|build``: single motions in and out, and motion data sets.

The work is done by :mod:`avatarposer.data.dataset` (:func:`~avatarposer.data.dataset.load_motion_file`,
:func:`~avatarposer.data.dataset.build_dataset`), :func:`avatarposer.data.retarget.export_bvh` and
:func:`avatarposer.data.deepmimic.save_deepmimic`.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..data.dataset import SPLITS, build_dataset, load_motion_file, parse_fps_overrides
from ..data.motion import DEFAULT_FPS, Motion
from ..errors import AvatarPoserError
from ..geometry.skeleton import FPS_RANGE
from ._types import MAX_PROCESSES, float_in, fraction, positive_int, seed

_FPS_HELP = f"output frame rate [Hz] (default {DEFAULT_FPS:g}; {FPS_RANGE[0]:g}-{FPS_RANGE[1]:g})"


def _fps_rule(text: str) -> tuple[str, float]:
    """``PATTERN=FPS`` (or a bare ``FPS``) of ``data build --fps-in`` (``dataset.parse_fps_overrides``)."""
    try:
        return parse_fps_overrides([text])[0]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def configure_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")

    p = sub.add_parser("import", help="convert one BVH, AMASS or DeepMimic file into a motion .npz")
    p.add_argument("file", type=Path, help=".bvh, AMASS .npz, motion .npz or DeepMimic motion (.txt/.json)")
    p.add_argument("--out", type=Path, required=True, help="motion .npz to write")
    p.add_argument("--fps", type=float_in(*FPS_RANGE, "Hz"), default=DEFAULT_FPS, help=_FPS_HELP)
    p.add_argument("--map", dest="joint_map", help="BVH joint map: built-in name or JSON file (default: detect)")
    p.add_argument("--up", choices=("y", "z"), help="BVH up axis (default: detect)")
    p.add_argument("--unit", choices=("m", "cm", "mm", "inch"), help="BVH length unit (default: detect)")
    p.add_argument("--body-model", type=Path, help="SMPL-H folder DIR/{male,female,neutral}/model.npz (AMASS)")
    p.add_argument("--character", type=Path,
                   help="DeepMimic character file of the motion, e.g. humanoid3d.txt (default: humanoid3d's)")
    p.add_argument("--keep-height", action="store_true", help="keep the file's height instead of putting it on the floor")
    p.add_argument("--fps-in", type=float_in(*FPS_RANGE, "Hz"), metavar="FPS",
                   help="the file's true frame rate [Hz], read instead of its header's (a header that is wrong)")

    p = sub.add_parser("export", help="write a motion .npz as a BVH on the SMPL-22 skeleton or a DeepMimic motion")
    p.add_argument("motion", type=Path, help="motion .npz")
    p.add_argument("--out", type=Path, required=True, help="file to write (.bvh; DeepMimic: .txt or .json)")
    p.add_argument("--format", choices=("bvh", "deepmimic"), default="bvh",
                   help="bvh: SMPL-22 skeleton; deepmimic: the humanoid3d character's JSON (default %(default)s)")
    p.add_argument("--unit", choices=("m", "cm", "mm", "inch"), default="cm", help="BVH length unit (default %(default)s)")

    p = sub.add_parser("build", help="convert folders, archives or lists of clips into a train/test data set")
    p.add_argument("sources", nargs="+", type=Path, help="folders, tar archives, .txt lists or files")
    p.add_argument("--out", type=Path, required=True, help="data set folder")
    p.add_argument("--fps", type=float_in(*FPS_RANGE, "Hz"), default=DEFAULT_FPS, help=_FPS_HELP)
    p.add_argument("--test-fraction", type=fraction(high_open=True), default=0.1,
                   help="random test share, in [0, 1) (default %(default)s)")
    p.add_argument("--seed", type=seed(), default=0, help="seed of the random split (default %(default)s)")
    p.add_argument("--split", choices=SPLITS, default="random",
                   help="random over clips, or hold out whole contents / performers / data sets (default "
                        "%(default)s). With clips from several sources, every data set D also gets test_D.txt "
                        "and train_without_D.txt (the leave-one-data-set-out protocol)")
    p.add_argument("--held-out", nargs="+", metavar="GROUP",
                   help="contents, performers or data sets (a source's name without its archive suffix, e.g. "
                        "cmu-acrnn-bvh) to hold out with --split content/performer/dataset "
                        "(default for Bandai Namco: the turning walks and raised hands)")
    p.add_argument("--keep-height", action="store_true", help="keep the sources' height instead of the floor rule")
    p.add_argument("--fps-in", nargs="+", type=_fps_rule, default=[], metavar="PATTERN=FPS",
                   help="true frame rates of clips whose header is wrong: a clip whose path in its source matches "
                        "the glob PATTERN (a trailing / takes a whole folder, at any depth) is read at FPS [Hz]; "
                        "the first match counts, e.g. --fps-in salsa/=60 for cmu-acrnn-bvh.tar.xz")
    p.add_argument("--workers", type=positive_int(MAX_PROCESSES), default=2,
                   help=f"worker processes, 1-{MAX_PROCESSES} (default %(default)s; 1: in this process)")
    p.add_argument("--test-sources", nargs="+", type=Path, default=[],
                   help="sources forming the test split instead of a random one (e.g. a held-out AMASS subset)")
    p.add_argument("--map", dest="joint_map", help="BVH joint map: built-in name or JSON file (default: detect)")
    p.add_argument("--body-model", type=Path, help="SMPL-H folder for AMASS subjects' own skeletons")
    p.add_argument("--amass-root", type=Path, help="AMASS root for paths in .txt lists")


def run_command(args: argparse.Namespace) -> int:
    if args.action == "import":
        if args.character is not None and args.file.suffix.lower() not in (".txt", ".json"):
            raise AvatarPoserError(f"{args.file}: --character applies to DeepMimic motions (.txt or .json)")
        motion = load_motion_file(args.file, args.fps, args.joint_map, args.body_model, args.up, args.unit,
                                  args.keep_height, character=args.character, fps_in=args.fps_in)
        motion.save(args.out)
        print(f"wrote {args.out}: {motion.num_frames} frames at {motion.fps:g} fps ({motion.duration:.2f} s)")
    elif args.action == "export":
        motion = Motion.load(args.motion)
        if args.format == "deepmimic":
            from ..data.deepmimic import save_deepmimic

            save_deepmimic(motion, args.out)
        else:
            from ..data.retarget import export_bvh

            export_bvh(motion, args.out, unit=args.unit)
        print(f"wrote {args.out}: {motion.num_frames} frames at {motion.fps:g} fps")
    else:
        report = build_dataset(args.sources, args.out, args.fps, args.test_fraction, args.seed, args.workers,
                               args.joint_map, args.body_model, args.amass_root, args.test_sources,
                               split=args.split, held_out=args.held_out, keep_height=args.keep_height,
                               fps_in=args.fps_in)
        m = report.manifest
        c = m["counts"]
        held = m["split"].get("held_out")
        seen = f", {c['test_seen']} test_seen; holding out {', '.join(held)}" if held else ""
        print(f"{args.out}: {c['clips']} clips ({c['train']} train, {c['test']} test{seen}), {m['total_frames']} frames, "
              f"{m['duration_h']:.2f} h at {m['fps']:g} fps; {report.converted} read, {report.cached} cached, "
              f"{c['skipped']} skipped, in {report.seconds:.1f} s")
        for name, reason in list(m["skipped"].items())[:10]:
            print(f"  skipped {name}: {reason}")
    return 0
