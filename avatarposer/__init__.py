"""AvatarPoser: full-body avatar motion from the sparse tracking of a VR/AR headset and two controllers.

Subpackages, lowest floor first; each imports only from those above it in this list
(``tests/test_layers.py`` keeps it so):

* ``errors``, ``config``, ``atomic``: the error root, the config checker, atomic file writes.
* ``geometry/``: rotations, splines, skeleton, forward kinematics, heading, two-bone IK.
* ``data/``: the :class:`~avatarposer.data.motion.Motion` record and its files: BVH, any-rig retargeting,
  AMASS and SMPL models, DeepMimic, the floor and floor contact, data sets, augmentation.
* ``headset/``: device conventions, tracker signals and features, resampling, calibration.
* ``evaluate/``: metrics, baselines, the evaluation runner, the AMASS protocols.
* ``learn/``: the networks, checkpoints, the causal predictor, ONNX export, training.
* ``runtime/``: the tracker-log pipeline and the streaming poser.
* ``live/``: the live server, its wire protocol, VMC output, the WebXR page.
* ``demo``, ``view``: the demo's data and the browser viewer; ``cli/``: the ``avatarposer`` command.

The old flat module names (``avatarposer.model``, ``avatarposer.calibration``, ...) still import, with a
``DeprecationWarning``, for one release (``_moved.py``).
"""
from ._moved import install as _install_moved_names

_install_moved_names()
