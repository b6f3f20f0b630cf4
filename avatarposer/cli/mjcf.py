"""``avatarposer mjcf``: write the SMPL-22 MuJoCo humanoid of a skeleton (:func:`mjcf.build_humanoid`) as MJCF XML."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mjcf import DEFAULT_MASS_KG, ActuatorGains, body_weight, build_humanoid

from ..atomic import write_text
from ..errors import AvatarPoserError
from ..geometry.skeleton import Skeleton
from ._types import float_in, non_negative_float, positive_float

MAX_BETA = 10.0  # |SMPL shape coefficient|: they are standard deviations of the shape space; +-3 is already rare
MAX_KP = 1e5  # [N m/rad] servo gains: the tracker's stiffest servo has 2250 N m/rad (default mass)
MAX_KD = 1e4  # [N m s/rad]
MASS_RANGE = (2.0, 650.0)  # [kg] a newborn to the heaviest person on record (635 kg)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--skeleton", default="neutral", metavar="SOURCE",
                        help="'neutral' (default), a motion .npz (its rest joints), a .bvh clip (retargeted "
                             "performer), or a user's SMPL/SMPL-H model .npz (its shape; skin hull geoms)")
    parser.add_argument("--betas", type=float_in(-MAX_BETA, MAX_BETA), nargs="+", default=None,
                        help=f"shape coefficients for an SMPL model (each within +-{MAX_BETA:g})")
    parser.add_argument("--joint-type", choices=("ball", "hinge"), default="ball",
                        help="one ball joint per SMPL joint (default) or x-y-z hinge triples")
    parser.add_argument("--actuators", action="store_true",
                        help="add actuators: position servos (hinge) or torque motors (ball)")
    parser.add_argument("--kp", type=positive_float(MAX_KP, "N m/rad"), default=ActuatorGains.kp,
                        help=f"position gain [N m/rad] (hinge servos; default {ActuatorGains.kp:g}, at most "
                             f"{MAX_KP:g})")
    parser.add_argument("--kd", type=non_negative_float(MAX_KD, "N m s/rad"), default=ActuatorGains.kd,
                        help="servo damping [N m s/rad], set on the hinges (hinge servos; default "
                             f"{ActuatorGains.kd:g}, at most {MAX_KD:g})")
    parser.add_argument("--primitives", action="store_true",
                        help="with an SMPL model: capsules instead of skin convex hulls")
    parser.add_argument("--mass", type=float_in(*MASS_RANGE, "kg"), default=None,
                        help=f"body mass [kg], {MASS_RANGE[0]:g}-{MASS_RANGE[1]:g}, split over the bodies by de Leva "
                             f"(1996) (default {DEFAULT_MASS_KG:g} kg for the neutral skeleton, scaled with height "
                             "squared)")
    parser.add_argument("--out", required=True, type=Path, help="output MJCF .xml")


def load_skeleton_source(source: str, betas=None):
    """(skeleton, body_model or None) from 'neutral', a motion/SMPL-model .npz or a .bvh file."""
    if source == "neutral":
        return Skeleton.neutral(), None
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such skeleton source "
                                "(give 'neutral', a motion .npz, a .bvh or an SMPL model .npz)")
    if path.suffix.lower() == ".bvh":
        from ..data.retarget import retarget_bvh

        return retarget_bvh(path).skeleton, None
    if path.suffix.lower() != ".npz":
        raise AvatarPoserError(f"{path}: unknown skeleton source type {path.suffix!r}; expected .npz or .bvh")
    try:
        with np.load(path, allow_pickle=False) as f:
            keys = set(f.files)
    except Exception as exc:
        raise AvatarPoserError(f"{path}: cannot read as .npz ({exc})") from exc
    if "v_template" in keys:
        from ..data.body_model import load_body_model

        model = load_body_model(path)
        return model.skeleton(betas), model
    if "rest_joints" in keys:
        from ..data.motion import Motion

        return Motion.load(path).skeleton, None
    raise AvatarPoserError(f"{path}: neither a motion file (rest_joints) nor an SMPL model (v_template); has "
                           f"{sorted(keys)}")


def run_command(args: argparse.Namespace) -> int:
    skeleton, body_model = load_skeleton_source(args.skeleton, args.betas)
    if args.betas is not None and body_model is None:
        raise AvatarPoserError("--betas needs --skeleton to be an SMPL model .npz")
    use_mesh = body_model is not None and body_model.weights is not None and not args.primitives
    spec = build_humanoid(skeleton, joint_type=args.joint_type, actuators=args.actuators,
                          gains=ActuatorGains(kp=args.kp, kd=args.kd), body_model=body_model if use_mesh else None,
                          betas=args.betas, mass=args.mass)
    model = spec.compile()
    write_text(args.out, spec.to_xml())
    print(f"wrote {args.out}: {model.nbody - 1} bodies, {model.nq} qpos, {model.nu} actuators, "
          f"mass {model.body_subtreemass[1]:.1f} kg ({body_weight(model):.0f} N), height {skeleton.height:.2f} m, "
          f"{'skin hull' if use_mesh else 'capsule'} geoms, timestep {model.opt.timestep * 1e3:.3f} ms")
    return 0
