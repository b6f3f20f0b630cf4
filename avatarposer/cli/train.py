"""``avatarposer train --data DIR --out RUN (--minutes M | --iters N) [...]``: the flags of :mod:`avatarposer.learn.train`.

The flags become a :class:`~avatarposer.learn.train.TrainConfig` (a new run: the model's preset and
the flags; ``--resume``: :func:`~avatarposer.learn.train.resume_config`) and
:func:`~avatarposer.learn.train.train` runs it. Under ``torchrun -m avatarposer train`` every process
runs this, and rank 0 prints the checkpoint.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from ..errors import AvatarPoserError
from ..learn.networks import MODEL_NAMES
from ..learn.predictor import DEVICES
from ..learn.train import ABLATIONS, CHECKPOINT_FILE, TrainConfig, resume_config, train
from ._types import MAX_COUNT, MAX_MINUTES, MAX_PROCESSES, one_of, positive_float, positive_int, seed

MAX_BATCH_SIZE = 8192  # windows per step and process: 32 x the largest preset (256)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="dataset folder with train.txt (and test.txt) of 60 fps motions")
    parser.add_argument("--train-split", default="train", metavar="NAME",
                        help="train on DIR/NAME.txt (default train; e.g. train_without_DATASET from "
                             "`data build --split dataset`, for a leave-one-data-set-out run)")
    parser.add_argument("--val-split", default="test", metavar="NAME",
                        help="validation clips DIR/NAME.txt, where it exists (default test; e.g. test_DATASET)")
    parser.add_argument("--init", default="", metavar="CKPT",
                        help="start from these weights: 'default' (the shipped model) or a checkpoint of the same "
                             "network (a warm start; the optimiser starts afresh, with --lr and no warm-up)")
    parser.add_argument("--lr", type=positive_float(1.0), default=None,
                        help="peak learning rate (default: the model's preset, 1e-3 for default, 1e-4 for "
                             "avatarposer; a warm start wants about a tenth of it)")
    parser.add_argument("--out", required=True, help="run folder: ckpt.pt, log.csv and TensorBoard events")
    parser.add_argument("--model", choices=MODEL_NAMES, default="default",
                        help="'avatarposer': the faithful ECCV 2022 network; 'default': the causal network (default)")
    parser.add_argument("--inputs", type=one_of(3, 4), choices=(3, 4), default=3,
                        help="trackers: 3 (head, hands) or 4 (+pelvis)")
    budget = parser.add_mutually_exclusive_group(required=True)
    budget.add_argument("--minutes", type=positive_float(MAX_MINUTES, "min"),
                        help=f"wall-clock training budget [min] (at most {MAX_MINUTES:g}, 30 days)")
    budget.add_argument("--iters", type=positive_int(MAX_COUNT), help="number of optimisation steps")
    parser.add_argument("--device", choices=DEVICES, default=None,
                        help="'auto' (default): CUDA, else MPS, else the CPU; under torchrun each process takes "
                             "cuda:LOCAL_RANK (nccl) or the CPU (gloo)")
    parser.add_argument("--batch-size", type=positive_int(MAX_BATCH_SIZE), default=None, metavar="N",
                        help="windows per step and process (default: the model's preset, 32 for default, 256 for "
                             f"avatarposer; at most {MAX_BATCH_SIZE}); with torchrun a step trains on N x the number "
                             "of processes")
    parser.add_argument("--checkpoint-every", type=positive_float(MAX_MINUTES, "min"), default=None, metavar="MINUTES",
                        help="minutes between checkpoints (default 5); one is always written at the end")
    parser.add_argument("--log-every", type=positive_int(MAX_COUNT), default=None, metavar="STEPS",
                        help="steps between log rows (default 10); the processes synchronise at each")
    parser.add_argument("--threads", type=positive_int(MAX_PROCESSES), default=1,
                        help=f"torch CPU threads per process, 1-{MAX_PROCESSES} (default 1)")
    parser.add_argument("--seed", type=seed(), default=0,
                        help="seed of the initial weights and the batches (default 0)")
    aug = parser.add_mutually_exclusive_group()
    aug.add_argument("--augment", dest="augment", action="store_true", default=None,
                     help="training-time augmentation: mirroring, heading, body size and proportions, speed, "
                          "tracker noise and dropout (default for --model default)")
    aug.add_argument("--no-augment", dest="augment", action="store_false", help="train on the clips as they are")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/ckpt.pt with its saved config "
                        "(--device, --threads, --checkpoint-every and --log-every may change)")
    parser.add_argument("--layers", type=positive_int(32), default=None, metavar="N",
                        help="transformer blocks of the default model (default 3); fewer for a streaming student, "
                             "which --init of a deeper network starts from its first N blocks and heads")
    parser.add_argument("--teacher", default="", metavar="CKPT",
                        help="distil from this causal network ('default' or a checkpoint): its poses of the same "
                             "windows are a second target beside the ground truth")
    parser.add_argument("--distill-weight", type=positive_float(100.0), default=None, metavar="W",
                        help="weight of the loss against the teacher's poses (default 1)")
    parser.add_argument("--ablation", choices=ABLATIONS, help="train an ablated model: no-stabilizer (default model: "
                        "global orientation from the tracked head through the chain), no-fk-loss, regress-pelvis (the pelvis "
                        "position regressed instead of placed from the head through the chain)")


def run_command(args: argparse.Namespace) -> int:
    runtime = {"threads": args.threads, **({"device": args.device} if args.device else {}),
               **({"checkpoint_minutes": args.checkpoint_every} if args.checkpoint_every is not None else {}),
               **({"log_every": args.log_every} if args.log_every is not None else {})}
    if args.resume:
        config = resume_config(args.out, minutes=args.minutes or 0.0, iters=args.iters or 0, **runtime)
        if args.batch_size is not None:
            raise AvatarPoserError("--batch-size: a resumed run keeps the batch size saved in its checkpoint")
    else:
        ckpt_path = Path(args.out) / CHECKPOINT_FILE
        if ckpt_path.exists():
            raise AvatarPoserError(f"{ckpt_path} exists: pass --resume to continue that run, or choose another --out")
        config = TrainConfig.for_model(args.model, data=str(args.data), out=str(args.out), inputs=args.inputs,
                                       train_split=args.train_split, val_split=args.val_split, init=args.init,
                                       **({} if args.lr is None else {"lr": args.lr}),
                                       **({"warmup_iters": 0} if args.init else {}),
                                       minutes=args.minutes or 0.0, iters=args.iters or 0, seed=args.seed,
                                       **runtime, **ABLATIONS.get(args.ablation, {}),
                                       **({} if args.batch_size is None else {"batch_size": args.batch_size}),
                                       **({} if args.layers is None else {"layers": args.layers}),
                                       **({"teacher": args.teacher} if args.teacher else {}),
                                       **({} if args.distill_weight is None else {"distill_weight": args.distill_weight}),
                                       **({} if args.augment is None else {"augment": args.augment}))
    path = train(config, resume=args.resume)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"wrote {path}")
    return 0
