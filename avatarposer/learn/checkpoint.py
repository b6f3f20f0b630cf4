"""Checkpoints: saving and reading a network's weights with its training body and smoothing, the shipped
models (``'default'``, ``'streaming'``) and the official ``avatarposer.pth``.

Files are read with ``torch.load(weights_only=True)`` (tensors and plain containers; no code from the file
runs). A bad file raises :class:`CheckpointError`, naming it.
"""
from __future__ import annotations

import importlib.resources
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..atomic import atomic_path
from ..geometry.skeleton import NUM_JOINTS, InputError, check_rest_plausible
from ..headset.features import num_inputs_of

from .networks import AvatarPoser, _short, build_model, check_model_args, model_name
from .predictor import Predictor

DEFAULT_CHECKPOINT = "default_model.pt"  # in avatarposer/assets
# The streaming student (in avatarposer/assets): a 1-block CausalAvatarPoser distilled from the default model
# (``train --layers 1 --init default --teacher default``), for ``StreamingPoser``'s per-frame budget.
STREAMING_CHECKPOINT = "streaming_model.pt"
SHIPPED_CHECKPOINTS = {"default": DEFAULT_CHECKPOINT, "streaming": STREAMING_CHECKPOINT}


class CheckpointError(InputError):
    """A checkpoint or official state dict that cannot be loaded; the message names the file."""


# ---------------------------------------------------------- checkpoints ---

def checkpoint_state(model: nn.Module) -> dict:
    """The weights-only checkpoint of ``model``: ``model_name``, ``model_args``, ``model`` (state dict)."""
    return {"model_name": model_name(model), "model_args": dict(model.model_args), "model": model.state_dict()}


def save_weights(model: nn.Module, path: str | Path, **extra) -> Path:
    """Write a weights-only checkpoint (plus ``extra`` entries) atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({**checkpoint_state(model), **extra}, tmp)
    return path


def _keys(mapping, limit: int = 5) -> list[str]:
    """The first ``limit`` keys of ``mapping``, as short strings, for messages."""
    return sorted(str(k)[:40] for k in list(mapping)[:50])[:limit]


def model_from_checkpoint(ckpt: dict, where: str = "checkpoint") -> nn.Module:
    """Rebuild the network stored in a checkpoint dict (as written by ``train.py`` or :func:`save_weights`).

    ``model_args`` are checked (:func:`check_model_args`) before the network is built; every problem
    raises CheckpointError naming ``where``.
    """
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{where}: not an avatarposer checkpoint: holds a {type(ckpt).__name__}, not a dict")
    missing = [k for k in ("model_name", "model_args", "model") if k not in ckpt]
    if missing:
        raise CheckpointError(f"{where}: not an avatarposer checkpoint, missing {missing} (has {_keys(ckpt, 10)})")
    name, args = ckpt["model_name"], ckpt["model_args"]
    if not isinstance(args, dict) or not all(isinstance(k, str) for k in args) or "num_inputs" not in args:
        raise CheckpointError(f"{where}: model_args must be a dict of named network sizes with num_inputs, "
                              f"got {type(args).__name__} {_keys(args) if isinstance(args, dict) else ''}")
    args = dict(args)
    num_inputs = args.pop("num_inputs")
    try:
        check_model_args(name, num_inputs, args)
    except ValueError as exc:
        raise CheckpointError(f"{where}: {exc}") from None
    model = build_model(name, num_inputs, **args)
    _load_weights(model, ckpt["model"], f"{where}: weights do not fit the {name!r} network")
    return model


def _load_weights(model: nn.Module, state: dict, problem: str) -> None:
    """Load ``state`` (as float32) strictly; a mismatch raises CheckpointError starting with ``problem``.

    Names, shapes and dtypes are checked against the network before any value is touched (a tensor
    expanded to 10^9 elements is refused by its shape), then NaN and inf.
    """
    if not isinstance(state, dict):
        raise CheckpointError(f"{problem}: the state dict is a {type(state).__name__}, not a dict of tensors")
    wrong = [str(k)[:40] for k, v in state.items() if not (isinstance(k, str) and isinstance(v, torch.Tensor))]
    if wrong:
        raise CheckpointError(f"{problem}: entries {wrong[:5]} are not named tensors")
    expected = model.state_dict()  # names and shapes compared first: nothing of the file's is computed on before
    missing = [k for k in expected if k not in state]
    unexpected = [k[:60] for k in state if k not in expected]
    if missing or unexpected:
        raise CheckpointError(f"{problem}: missing keys {missing[:8]}, unexpected keys {unexpected[:8]}")
    for key, want in expected.items():
        value = state[key]
        if tuple(value.shape) != tuple(want.shape):
            raise CheckpointError(f"{problem}: {key} has shape {_short(tuple(value.shape), 80)} in the file, "
                                  f"{tuple(want.shape)} in the network")
        if value.is_complex() or value.dtype == torch.bool:
            raise CheckpointError(f"{problem}: {key} must hold real numbers, got {value.dtype}")
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise CheckpointError(f"{problem}: {key} holds NaN or inf values")
    model.load_state_dict({k: state[k].float() for k in expected})


def read_checkpoint(path: str | Path) -> dict:
    """The dict saved in the checkpoint file ``path``, read with ``torch.load(weights_only=True)`` (tensors and
    plain containers; no code from the file runs). Raises FileNotFoundError, or CheckpointError naming the
    file for an unreadable file or one that holds no dict (a bare tensor, a number)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle/zip errors of a corrupt or foreign file, refused classes
        raise CheckpointError(f"{path}: cannot read as a torch checkpoint "
                              f"({type(exc).__name__}: {' '.join(str(exc).split())[:200]})") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: holds a {type(ckpt).__name__}, not a checkpoint dict")
    return ckpt


_read = read_checkpoint


def _checkpoint_extras(ckpt: dict, where: str) -> dict:
    """The checkpoint's ``smoothing`` (22,), ``training_rest_joints`` (22,3) [m] and ``training_head_height`` [m],
    checked (None where absent)."""
    out = {}
    for key, shape in (("smoothing", (NUM_JOINTS,)), ("training_rest_joints", (NUM_JOINTS, 3)),
                       ("training_head_height", ())):
        value = ckpt.get(key)
        if value is None:
            out[key] = None
            continue
        try:
            array = np.asarray(value.numpy() if isinstance(value, torch.Tensor) else value, dtype=np.float64)
        except (TypeError, ValueError, RuntimeError, OverflowError):  # strings, ragged lists, ints of 40 digits
            array = None
        if array is None or array.shape != shape or not np.isfinite(array).all():
            raise CheckpointError(f"{where}: {key} must be finite numbers of shape {shape}, got "
                                  f"{type(value).__name__} {getattr(array, 'shape', '')}")
        out[key] = array if shape else float(array)
    if out["training_rest_joints"] is not None:  # upright, bones and height of a person
        check_rest_plausible(out["training_rest_joints"], f"{where}: training_rest_joints", error=CheckpointError)
    if out["smoothing"] is not None and not ((out["smoothing"] > 0) & (out["smoothing"] <= 1)).all():
        raise CheckpointError(f"{where}: smoothing weights must lie in (0, 1]")
    if out["training_head_height"] is not None and not 0.1 < out["training_head_height"] < 3.0:
        raise CheckpointError(f"{where}: training_head_height {out['training_head_height']:.4g} m is not a "
                              "standing head height")
    return out


def load_checkpoint(path: str | Path = "default", device: str | torch.device = "cpu") -> "Predictor":
    """A :class:`Predictor` on ``device`` (:func:`resolve_device`) from a checkpoint file, or a shipped model:
    ``'default'`` (the full network, offline prediction) or ``'streaming'`` (its distilled 1-block student)."""
    if str(path) in SHIPPED_CHECKPOINTS:
        resource = importlib.resources.files("avatarposer") / "assets" / SHIPPED_CHECKPOINTS[str(path)]
        with importlib.resources.as_file(resource) as file:
            ckpt, where = _read(Path(file)), str(file)
    else:
        ckpt, where = _read(Path(path)), str(path)
    extras = _checkpoint_extras(ckpt, where)
    return Predictor(model_from_checkpoint(ckpt, where), smoothing=extras["smoothing"],
                     training_rest_joints=extras["training_rest_joints"],
                     training_head_height=extras["training_head_height"], device=device)


def load_official_state_dict(path: str | Path) -> AvatarPoser:
    """An :class:`AvatarPoser` with the weights of an official ``avatarposer.pth``.

    Accepts a bare state dict or one under ``params``, with or without the
    ``module.`` prefix of ``DataParallel``; the body model's buffers
    (``body_model.*``) are dropped. 3 or 4 inputs are read off the embedding.
    """
    path = Path(path)
    state = _read(path)
    state = state.get("params", state)
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise CheckpointError(f"{path}: not an AvatarPoser state dict (a dict of named tensors, optionally under "
                              f"'params'); got a {type(state).__name__}"
                              + (f" with keys {_keys(state)}" if isinstance(state, dict) else ""))
    state = {k.removeprefix("module."): v for k, v in state.items() if not k.removeprefix("module.").startswith("body_model.")}
    if "linear_embedding.weight" not in state:
        raise CheckpointError(f"{path}: not an AvatarPoser state dict (no linear_embedding.weight; "
                              f"keys start {_keys(state)})")
    embedding = state["linear_embedding.weight"]
    if not isinstance(embedding, torch.Tensor) or embedding.ndim != 2:
        raise CheckpointError(f"{path}: linear_embedding.weight must be a 2-d tensor, got "
                              f"{type(embedding).__name__} {tuple(getattr(embedding, 'shape', ()))}")
    in_dim = embedding.shape[1]
    try:
        num_inputs = num_inputs_of(in_dim)
    except ValueError as exc:
        raise CheckpointError(f"{path}: linear_embedding takes {in_dim} features: {exc}") from None
    model = AvatarPoser(num_inputs)
    _load_weights(model, state, f"{path}: does not match the AvatarPoser layout")
    return model


