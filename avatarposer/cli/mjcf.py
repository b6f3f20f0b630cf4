"""``avatarposer mjcf``: write the SMPL-22 MuJoCo humanoid of a skeleton (:func:`mjcf.build_humanoid`) as MJCF XML."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mjcf import DEFAULT_MASS_KG, ActuatorGains, body_weight, build_humanoid

from ..atomic import write_text
from ..skeleton import Skeleton


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--skeleton", default="neutral", metavar="SOURCE",
                        help="'neutral' (default), a motion .npz (its rest joints), a .bvh clip (retargeted "
                             "performer), or a user's SMPL/SMPL-H model .npz (its shape; skin hull geoms)")
    parser.add_argument("--betas", type=float, nargs="+", default=None, help="shape coefficients for an SMPL model")
    parser.add_argument("--joint-type", choices=("ball", "hinge"), default="ball",
                        help="one ball joint per SMPL joint (default) or x-y-z hinge triples")
    parser.add_argument("--actuators", action="store_true",
                        help="add actuators: position servos (hinge) or torque motors (ball)")
    parser.add_argument("--kp", type=float, default=ActuatorGains.kp, help="position gain [N m/rad] (hinge servos)")
    parser.add_argument("--kd", type=float, default=ActuatorGains.kd,
                        help="servo damping [N m s/rad], set on the hinges (hinge servos)")
    parser.add_argument("--primitives", action="store_true",
                        help="with an SMPL model: capsules instead of skin convex hulls")
    parser.add_argument("--mass", type=float, default=None,
                        help=f"body mass [kg], split over the bodies by de Leva (1996) (default "
                             f"{DEFAULT_MASS_KG:g} kg for the neutral skeleton, scaled with height squared)")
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
        from ..retarget import retarget_bvh

        return retarget_bvh(path).skeleton, None
    if path.suffix.lower() != ".npz":
        raise ValueError(f"{path}: unknown skeleton source type {path.suffix!r}; expected .npz or .bvh")
    try:
        with np.load(path, allow_pickle=False) as f:
            keys = set(f.files)
    except Exception as exc:
        raise ValueError(f"{path}: cannot read as .npz ({exc})") from exc
    if "v_template" in keys:
        from ..body_model import load_body_model

        model = load_body_model(path)
        return model.skeleton(betas), model
    if "rest_joints" in keys:
        from ..motion import Motion

        return Motion.load(path).skeleton, None
    raise ValueError(f"{path}: neither a motion file (rest_joints) nor an SMPL model (v_template); has {sorted(keys)}")


def run_command(args: argparse.Namespace) -> int:
    skeleton, body_model = load_skeleton_source(args.skeleton, args.betas)
    if args.betas is not None and body_model is None:
        raise ValueError("--betas needs --skeleton to be an SMPL model .npz")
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
