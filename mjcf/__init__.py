"""SMPL-22 MuJoCo humanoid: build an ``MjSpec``/MJCF/``MjModel`` from a skeleton (see :mod:`mjcf.humanoid`)."""
from .humanoid import (BODY_JOINTS, BODY_NAMES, BODY_TO_WORLD_QUAT, DEFAULT_MASS_KG, FLOOR_GEOM, FOOT_GEOMS,
                       JOINT_BODIES, JOINT_RANGES_DEG, ROOT_JOINT, SITE_JOINTS, SITE_NAMES, STANDING_POSES,
                       TRACKING_CAMERA, ActuatorGains, body_mass_fractions, body_weight, build_humanoid,
                       compile_humanoid, humanoid_xml, joint_ranges_deg, pose_qpos)

__all__ = ["BODY_JOINTS", "BODY_NAMES", "JOINT_BODIES", "SITE_JOINTS", "BODY_TO_WORLD_QUAT", "FLOOR_GEOM", "FOOT_GEOMS", "ROOT_JOINT", "SITE_NAMES",
           "TRACKING_CAMERA", "ActuatorGains", "body_weight", "build_humanoid", "compile_humanoid", "humanoid_xml",
           "DEFAULT_MASS_KG", "JOINT_RANGES_DEG", "STANDING_POSES", "body_mass_fractions", "joint_ranges_deg", "pose_qpos"]
