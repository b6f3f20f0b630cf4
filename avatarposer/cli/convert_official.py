"""``avatarposer convert-official avatarposer.pth OUT.pt``: official AvatarPoser weights as a checkpoint.

:func:`avatarposer.learn.checkpoint.load_official_state_dict` reads the official ``.pth``;
:func:`avatarposer.learn.checkpoint.save_weights` writes a checkpoint that ``--checkpoint`` loads.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..learn.checkpoint import load_official_state_dict, save_weights


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("official", type=Path, help="official AvatarPoser weights (.pth, e.g. avatarposer.pth)")
    parser.add_argument("out", type=Path, help="checkpoint to write (.pt), loadable with --checkpoint")


def run_command(args: argparse.Namespace) -> int:
    model = load_official_state_dict(args.official)
    save_weights(model, args.out, source=f"converted from official AvatarPoser weights {args.official.name}")
    n = sum(p.numel() for p in model.parameters())
    print(f"wrote {args.out}: AvatarPoser, {model.num_inputs} inputs, {n:,} parameters")
    return 0
