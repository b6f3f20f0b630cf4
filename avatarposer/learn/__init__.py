"""The network and its weights: the two AvatarPoser networks, checkpoints, causal prediction, ONNX, training.

* ``networks``: :class:`AvatarPoser` (the ECCV 2022 network) and :class:`CausalAvatarPoser` (the default).
* ``checkpoint``: :func:`load_checkpoint` (a file, or the shipped ``'default'`` / ``'streaming'``), saving,
  the official ``avatarposer.pth``.
* ``predictor``: :class:`Predictor`: a network run causally over tracker signals -> a :class:`Motion`.
* ``onnx_step``: the one-frame step as int8 ONNX for streaming.
* ``train``: ``avatarposer train``, read top to bottom.
"""
from .._lazy import lazy_exports

_EXPORTS = {
    "CheckpointError": "checkpoint", "load_checkpoint": "checkpoint", "save_weights": "checkpoint",
    "AvatarPoser": "networks", "CausalAvatarPoser": "networks", "build_model": "networks",
    "Predictor": "predictor",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
