"""The network and its weights: the two AvatarPoser networks, checkpoints, causal prediction, ONNX, training.

* ``networks``: :class:`AvatarPoser` (the ECCV 2022 network) and :class:`CausalAvatarPoser` (the default).
* ``checkpoint``: :func:`load_checkpoint` (a file, or the shipped ``'default'`` / ``'streaming'``), saving,
  the official ``avatarposer.pth``.
* ``predictor``: :class:`Predictor`: a network run causally over tracker signals -> a :class:`Motion`.
* ``onnx_step``: the one-frame step as int8 ONNX for streaming.
* ``train``: ``avatarposer train``, read top to bottom.
"""
from .checkpoint import CheckpointError, load_checkpoint, save_weights
from .networks import AvatarPoser, CausalAvatarPoser, build_model
from .predictor import Predictor

__all__ = ["AvatarPoser", "CausalAvatarPoser", "CheckpointError", "Predictor", "build_model", "load_checkpoint",
           "save_weights"]
