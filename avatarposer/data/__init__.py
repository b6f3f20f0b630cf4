"""Motions and the files they come from: the ``Motion`` record, the readers and writers, the floor, data sets.

* ``motion``: :class:`Motion` (SMPL-22 local rotations, AMASS ``trans``, rest joints, fps) and its ``.npz``.
* Readers: ``bvh`` (BVH files), ``retarget`` (any BVH rig onto SMPL-22, with its joint maps in ``maps/``),
  ``amass`` and ``body_model`` (AMASS ``.npz`` and SMPL/SMPL-H model files), ``deepmimic`` (DeepMimic
  motion and character files); ``npz`` and ``safe_pickle`` read those containers without running code.
* ``repair``: the readers' last step: capture flips, glitches and over-twists made into rotations a body can
  make (the humanoid's joint ranges), with no joint moved.
* ``floor`` and ``contact``: soles, putting a motion on the floor, and the causal floor contact.
* ``dataset``: ``data build`` (a folder of clips -> a 60 fps data set with split lists); ``synthetic``
  (generated walks for tests and the demo); ``augment`` (training-time augmentation).
"""
from .._lazy import lazy_exports

_EXPORTS = {
    "ContactRule": "contact", "FloorContact": "contact", "apply_floor_contact": "contact",
    "build_dataset": "dataset", "load_motion_file": "dataset",
    "Motion": "motion", "MotionFileError": "motion",
    "RetargetError": "retarget", "export_bvh": "retarget", "retarget_bvh": "retarget",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
