"""Geometry of the SMPL-22 body: rotations, interpolation, the skeleton, forward kinematics, heading and IK.

numpy (and torch for the batched network-side versions) only; every other subpackage stands on this one.

* ``rotations``: one name per conversion (axis-angle, matrix, quaternion wxyz, 6D), torch and ``*_np``.
* ``splines``: time lookup, slerp, linear and spline interpolation, runs of true frames.
* ``skeleton``: joint names, order, parents, the neutral rest joints, the body frame (y up, +z forward),
  joint ranges, the foot's shape and named joint sets.
* ``fk``: forward kinematics (local rotations -> world joints).
* ``heading``: the yaw of a body frame and rotations about z.
* ``ik``: analytic two-bone IK of the arms and legs.
"""
from .fk import forward_kinematics, forward_kinematics_np
from .heading import heading_angle_np, heading_cos_sin, yaw_matrix, yaw_matrix_np
from .ik import refine_arms, two_bone_ik
from .skeleton import (BODY_TO_WORLD, JOINT_NAMES, NEUTRAL_REST_JOINTS, NUM_JOINTS, PARENTS, Skeleton, SkeletonError,
                       joint_index)

__all__ = ["BODY_TO_WORLD", "JOINT_NAMES", "NEUTRAL_REST_JOINTS", "NUM_JOINTS", "PARENTS", "Skeleton", "SkeletonError",
           "forward_kinematics", "forward_kinematics_np", "heading_angle_np", "heading_cos_sin", "joint_index",
           "refine_arms", "two_bone_ik", "yaw_matrix", "yaw_matrix_np"]
