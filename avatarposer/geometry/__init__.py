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
from .._lazy import lazy_exports

_EXPORTS = {
    "forward_kinematics": "fk", "forward_kinematics_np": "fk",
    "heading_angle_np": "heading", "heading_cos_sin": "heading", "yaw_matrix": "heading", "yaw_matrix_np": "heading",
    "refine_arms": "ik", "two_bone_ik": "ik",
    "BODY_TO_WORLD": "skeleton", "JOINT_NAMES": "skeleton", "NEUTRAL_REST_JOINTS": "skeleton",
    "NUM_JOINTS": "skeleton", "PARENTS": "skeleton", "Skeleton": "skeleton", "SkeletonError": "skeleton",
    "joint_index": "skeleton",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
