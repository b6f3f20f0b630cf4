"""Physical plausibility of SMPL-22 motions in MuJoCo: kinematic replay (:mod:`sim_eval.replay`) and metrics.

Names are imported lazily, so ``import sim_eval.render`` can choose the GL
backend (``MUJOCO_GL``) before anything imports ``mujoco``.
"""
from avatarposer._lazy import lazy_exports

_EXPORTS = {
    "DYNAMIC_KEYS": "metrics", "KINEMATIC_KEYS": "metrics", "PlausibilityReport": "metrics",
    "evaluate_plausibility": "metrics", "plausibility_metrics": "metrics",
    "KinematicReplay": "replay", "Trajectory": "replay", "motion_to_qpos": "replay", "qpos_to_motion": "replay",
    "replay_kinematics": "replay", "Thresholds": "thresholds",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
