"""``avatarposer eval``: accuracy (and optionally physical plausibility) of models and baselines.

The flags choose the predictors (checkpoints, :mod:`avatarposer.evaluate.baselines`) and the motions;
:mod:`avatarposer.evaluate.runner` scores them. This module composes the layers: ``--physics``
passes :func:`sim_eval.metrics.plausibility_metrics` (with ``--track`` also
:func:`sim_eval.tracking.trackability`: each scored prediction, and its ground truth, tracked by
the physics tracker) and ``--clean`` :func:`sim_eval.clean.clean_motion` to the evaluation,
which never imports ``sim_eval`` itself.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path


from ..atomic import write_json, write_text
from ..data.motion import DEFAULT_FPS
from ..errors import AvatarPoserError
from ..evaluate import runner as evaluate
from ..evaluate.metrics import aggregate, markdown_table
from ..evaluate.runner import (BASELINES, CleanedPredictor, MotionPredictor, Plausibility, compare, content_report,
                               evenly_spaced, fit_baselines, ground_truth_rows, ik_comparison, load_motions,
                               motion_files, report, tracking_report)
from ..geometry.ik import IK_METHODS
from ..learn.predictor import DEVICES
from ._types import (MAX_COUNT, MAX_MINUTES, MAX_PROCESSES, ROLLOUT_THREADS, non_negative_int, one_of, positive_float,
                     positive_int, seed)
from .track import MAX_HORIZON, MAX_SAMPLES


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.description = evaluate.__doc__.split("\n\n")[0]
    parser.add_argument("--checkpoint", nargs="+", default=[], metavar="CKPT",
                        help="model checkpoint(s), or 'default' for the shipped model; one row each, named by the file "
                             "(by the run folder for train.py's RUN/ckpt.pt)")
    parser.add_argument("--baselines", nargs="+", default=[], choices=BASELINES, help="also evaluate these baselines")
    parser.add_argument("--train-data", nargs="+", default=[], metavar="DIR|FILE",
                        help="training motions for --baselines (a dataset folder's train.txt, a folder or files)")
    gru_budget = parser.add_mutually_exclusive_group()
    gru_budget.add_argument("--gru-minutes", type=positive_float(MAX_MINUTES, "min"), default=10.0,
                            help="GRU baseline training time [min] (default 10)")
    gru_budget.add_argument("--gru-steps", type=positive_int(MAX_COUNT), default=None,
                            help="train the GRU baseline for this many optimisation steps instead (reproducible)")
    parser.add_argument("--load-gru", type=Path, default=None, help="use this saved GRU baseline instead of training one")
    parser.add_argument("--save-gru", type=Path, default=None, help="save the GRU baseline here (.pt)")
    parser.add_argument("--leave-one-out", nargs="+", default=[], metavar="DATASET=CKPT",
                        help="the leave-one-data-set-out table: each CKPT (trained on DIR/train_without_DATASET.txt) "
                             "on DIR/test_DATASET.txt, one row per data set (DIR from `data build --split dataset`)")
    parser.add_argument("--data", nargs="+", required=True, metavar="DIR|FILE",
                        help="test motions: a dataset folder (its test.txt, see --split), a folder of motion .npz, "
                             "or files")
    parser.add_argument("--split", default="test", metavar="NAME",
                        help="which list of a dataset folder to evaluate: test (default), test_seen (unseen takes of "
                             "the training contents, from --split content/performer builds) or train")
    parser.add_argument("--inputs", type=one_of(3, 4), choices=(3, 4), default=None,
                        help="trackers: 3 (head, wrists) or 4 (+pelvis); default: what the checkpoint was trained with")
    parser.add_argument("--ik", choices=IK_METHODS, default="fast", help="arm IK refinement (default fast)")
    parser.add_argument("--device", choices=DEVICES, default="auto",
                        help="where the networks run: auto (default: CUDA, else MPS, else the CPU), cpu, cuda, mps")
    parser.add_argument("--compare-ik", action="store_true",
                        help="also tabulate hand error, MPJPE and time per frame for ik none/fast/adam")
    parser.add_argument("--max-sequences", type=positive_int(MAX_COUNT), default=None,
                        help="evaluate at most this many (evenly spaced)")
    parser.add_argument("--json", type=Path, default=None, help="write all results here (JSON)")
    parser.add_argument("--table", type=Path, default=None, help="write the Markdown table here")
    parser.add_argument("--save-predictions", type=Path, default=None, metavar="DIR",
                        help="save each predicted Motion as DIR/<name>.npz (DIR/<method>/<name>.npz for several methods)")
    parser.add_argument("--physics", action="store_true", help="add MuJoCo plausibility metrics (sim_eval)")
    parser.add_argument("--clean", action="store_true",
                        help="also evaluate each checkpoint's predictions cleaned up (sim_eval.clean: stance feet "
                             "pinned by whole-body IK under the trackers), a row '<name> +clean' each")
    parser.add_argument("--track", action="store_true",
                        help="with --physics: also track each scored prediction, and its ground truth, with the "
                             "physics tracker (sim_eval.tracking, no residual force): success rate, time to a fall, "
                             "tracked MPJPE, per clip and overall (about 25 CPU s per second of motion each)")
    parser.add_argument("--track-samples", type=positive_int(MAX_SAMPLES, low=2), default=None,
                        help="MPPI rollouts per replan of --track (default: the tracker's, 32)")
    parser.add_argument("--track-horizon", type=positive_float(MAX_HORIZON, "s"), default=None,
                        help="MPPI horizon [s] of --track (default: the tracker's, 0.5)")
    parser.add_argument("--track-threads", type=non_negative_int(MAX_PROCESSES), default=ROLLOUT_THREADS,
                        help=f"rollout threads of --track, 0-{MAX_PROCESSES} (default {ROLLOUT_THREADS}, one per core; "
                             "0: the calling thread)")
    parser.add_argument("--track-seed", type=seed(), default=0, help="planner noise seed of --track (0)")


def _plausibility_function(args: argparse.Namespace | None = None) -> Plausibility:
    try:
        from sim_eval.metrics import plausibility_metrics
    except ImportError as exc:
        raise AvatarPoserError(f"--physics needs the sim_eval package and MuJoCo ({exc})") from exc
    if args is None or not getattr(args, "track", False):
        return plausibility_metrics
    from sim_eval.mpc import MPPIConfig
    from sim_eval.tracking import TrackingConfig, trackability

    planner = MPPIConfig()
    planner = dataclasses.replace(planner, num_samples=args.track_samples or planner.num_samples,
                                  horizon=args.track_horizon or planner.horizon)
    config = TrackingConfig(mppi=planner, seed=args.track_seed, nthread=args.track_threads)

    def plausibility_and_trackability(motion):
        return {**plausibility_metrics(motion), **trackability(motion, config)}

    return plausibility_and_trackability


def _clean_function():
    try:
        from sim_eval.clean import clean_motion
    except ImportError as exc:
        raise AvatarPoserError(f"--clean needs the sim_eval package, MuJoCo and mink ({exc})") from exc
    return clean_motion


def _predictors(args: argparse.Namespace) -> tuple[dict[str, MotionPredictor], int]:
    predictors: dict[str, MotionPredictor] = {}
    inputs = set()
    for ckpt in args.checkpoint:
        from ..learn.checkpoint import load_checkpoint

        predictor = load_checkpoint(ckpt, device=args.device)
        path = Path(ckpt)
        name = predictor.name if ckpt == "default" else path.parent.name if path.stem == "ckpt" else path.stem
        name = name if name not in predictors else ckpt
        predictors[name] = predictor
        if args.clean:
            predictors[f"{name} +clean"] = CleanedPredictor(predictor, _clean_function())
        inputs.add(predictor.num_inputs)
    if len(inputs) > 1:
        raise AvatarPoserError(f"the checkpoints take different tracker counts {sorted(inputs)}; evaluate them "
                               "separately")
    num_inputs = inputs.pop() if inputs else (args.inputs or 3)
    if args.inputs is not None and args.inputs != num_inputs:
        raise AvatarPoserError(f"--inputs {args.inputs} does not match the checkpoint, which takes {num_inputs} "
                               "trackers")
    if args.baselines:
        to_fit = set(args.baselines) - ({"gru"} if args.load_gru else set())
        if to_fit and not args.train_data:
            raise AvatarPoserError("--baselines needs --train-data (the motions to fit them on)")
        train = [m for _, m in load_motions(motion_files(args.train_data, split="train"))] if to_fit else []
        predictors.update(fit_baselines(args.baselines, train, args.gru_minutes, args.load_gru, args.save_gru,
                                        args.gru_steps))
    if not predictors:
        raise AvatarPoserError("nothing to evaluate: give --checkpoint and/or --baselines")
    return predictors, num_inputs


def _leave_one_out(args: argparse.Namespace) -> int:
    """``--leave-one-out``: each data set scored by the checkpoint that never saw it."""
    from ..learn.checkpoint import load_checkpoint

    if len(args.data) != 1 or not Path(args.data[0]).is_dir():
        raise AvatarPoserError("--leave-one-out needs --data DIR, one folder from `data build --split dataset`")
    rows, out = {}, {}
    for item in args.leave_one_out:
        dataset, sep, ckpt = item.partition("=")
        if not sep or not dataset or not ckpt:
            raise AvatarPoserError(f"--leave-one-out {item[:80]!r}: expected DATASET=CKPT, e.g. "
                                   "cmu-acrnn-bvh=runs/a/ckpt.pt")
        motions = evenly_spaced(load_motions(motion_files(args.data, f"test_{dataset}")), args.max_sequences)
        predictor = load_checkpoint(ckpt, device=args.device)
        plausibility = _plausibility_function() if args.physics else None
        results = compare({dataset: predictor}, motions, predictor.num_inputs, args.ik, plausibility)
        summary, _ = report(results, None, args.physics)
        rows[f"{dataset} (left out, {len(motions)} clips)"] = summary[dataset]
        out[dataset] = {"checkpoint": ckpt, "summary": summary[dataset],
                        "sequences": [dict(name=r.name, **r.metrics) for r in results[dataset]]}
    text = "Leave one data set out (trained on the others):\n\n" + markdown_table(rows, ("ms_per_frame",))
    if args.json is not None:
        write_json(args.json, {"leave_one_out": out, "table": text})
    if args.table is not None:
        write_text(args.table, text)
    print(text, end="")
    return 0


def run_command(args: argparse.Namespace) -> int:
    if args.track and not args.physics:
        raise AvatarPoserError("--track needs --physics (the tracker is part of sim_eval)")
    if args.track and args.leave_one_out:
        raise AvatarPoserError("--track is not available with --leave-one-out")
    if args.leave_one_out:
        return _leave_one_out(args)
    motions = evenly_spaced(load_motions(motion_files(args.data, args.split)), args.max_sequences)
    predictors, num_inputs = _predictors(args)
    plausibility = _plausibility_function(args) if args.physics else None
    results = compare(predictors, motions, num_inputs, args.ik, plausibility)
    gt_rows = ground_truth_rows(motions, plausibility)
    rows, table = report(results, aggregate(gt_rows), args.physics, args.track)
    by_content, content_text = content_report(results, args.physics, args.track)
    out = {"config": {"data": list(map(str, args.data)), "split": args.split, "checkpoints": args.checkpoint,
                      "baselines": args.baselines, "inputs": num_inputs, "ik": args.ik, "fps": DEFAULT_FPS,
                      "sequences": len(motions)},
           "summary": rows,
           "per_content": by_content,
           "sequences": {name: [dict(name=r.name, **r.metrics) for r in res] for name, res in results.items()}}
    if args.physics:
        out["ground_truth_sequences"] = [dict(name=name, **row) for (name, _), row in zip(motions, gt_rows)]
    text = table + content_text
    if args.track:
        out["tracking"], track_text = tracking_report(results, gt_rows)
        text += track_text
    if args.compare_ik:
        ik_rows = {f"{name} {k}": v for name, p in predictors.items()
                   for k, v in ik_comparison(p, motions, num_inputs, done={args.ik: results[name]}).items()}
        out["ik_comparison"] = ik_rows
        ik_table = markdown_table(ik_rows, ("ms_per_frame",))
        text += "\nArm IK refinement:\n\n" + ik_table
    out["table"] = text
    if args.save_predictions is not None:
        for name, res in results.items():
            folder = args.save_predictions if len(results) == 1 else args.save_predictions / _file_safe(name)
            for r in res:
                dataclasses.replace(r.prediction, source=f"{name} prediction of {r.name} (ik={args.ik})").save(folder / f"{r.name}.npz")
    if args.json is not None:
        write_json(args.json, out)
    if args.table is not None:
        write_text(args.table, text)
    print(text, end="")
    return 0


def _file_safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
