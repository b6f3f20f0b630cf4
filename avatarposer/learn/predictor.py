"""Causal prediction of full-body motion from tracker signals: :class:`Predictor`.

:class:`Predictor` runs either network (``learn/networks.py``) causally, as the original test does:
output frame t sees only frames <= t (a growing prefix for the first ``window`` frames, then a sliding
window), places the root so the predicted head meets the tracked head (:func:`root_translation`),
smooths the rotations (:class:`RotationSmoother`), puts the feet on the floor (``data.contact``) and
optionally refines the arms by IK (``geometry/ik.py``).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..data.contact import DEFAULT_RULE as DEFAULT_CONTACT_RULE, apply_floor_contact
from ..data.motion import DEFAULT_FPS, Motion
from ..errors import AvatarPoserError
from ..geometry.fk import forward_kinematics
from ..geometry.ik import IK_METHODS
from ..geometry.rotations import matrix_to_axis_angle_np, matrix_to_rot6d_np, rot6d_to_matrix, rot6d_to_matrix_np
from ..geometry.skeleton import HEAD, LEFT_WRIST, LOWER_BODY_JOINTS, NEUTRAL_REST_JOINTS, NUM_JOINTS, RIGHT_WRIST
from ..headset.features import FEATURE_DIM, TrackerSignals, tracked_joints, tracker_features
from .networks import CausalAvatarPoser, model_name, pose_from_6d

# ------------------------------------------------------------ smoothing ---

class RotationSmoother:
    """Causal first-order low-pass filter on predicted local rotations.

    Per joint ``j``: ``s_t = alpha_j * six(R_t) + (1 - alpha_j) * s_{t-1}`` on the 6D
    representation, output ``rot6d_to_matrix(s_t)``. The legs and root, inferred
    from head and hands alone, jitter most and take the smallest ``alpha``. The
    state carries over between calls, so offline prediction and streaming filter
    identically; :meth:`reset` starts a new stream.

    Args:
        alpha: (22,) in (0, 1]; 1 leaves a joint unfiltered.
    """

    def __init__(self, alpha):
        self.alpha = np.asarray(alpha, dtype=np.float64).reshape(NUM_JOINTS, 1)
        if not ((self.alpha > 0) & (self.alpha <= 1)).all():
            raise AvatarPoserError(f"smoothing alpha must lie in (0, 1], got {self.alpha.ravel().tolist()}")
        self.reset()

    def reset(self) -> None:
        self._state: np.ndarray | None = None

    def __call__(self, local: np.ndarray) -> np.ndarray:
        """(T,22,3,3) local rotations, in time order -> (T,22,3,3) filtered, float64."""
        six = matrix_to_rot6d_np(local).astype(np.float64)
        out = np.empty_like(six)
        state = six[0] if self._state is None else self._state
        for t in range(len(six)):
            state = self.alpha * six[t] + (1 - self.alpha) * state
            out[t] = state
        self._state = state
        return rot6d_to_matrix_np(out)


def smoothing_alpha(lower: float, upper: float) -> np.ndarray:
    """(22,) filter weights: ``lower`` for the root and legs (LOWER_BODY_JOINTS), ``upper`` for the rest."""
    alpha = np.full(NUM_JOINTS, float(upper))
    alpha[list(LOWER_BODY_JOINTS)] = lower
    return alpha


# ------------------------------------------------------------ predictor ---

DEVICES = ("auto", "cpu", "cuda", "mps")  # the --device choices of train, eval and demo


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """The torch device for ``name``: ``'auto'`` is CUDA if available, else MPS if available, else the CPU.

    Any torch device string is accepted (``'cuda:1'``, ``'meta'``); ValueError names a device
    that this machine does not have. The result names the device as tensors on it do (``cuda:0``).
    """
    if str(name) == "auto":
        name = "cuda" if torch.cuda.is_available() else "mps" if torch.backends.mps.is_available() else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError:
        raise AvatarPoserError(f"unknown device {str(name)!r}; choose one of {', '.join(DEVICES)}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise AvatarPoserError(f"device {str(name)!r}: CUDA is not available (torch {torch.__version__}); choose auto "
                               "or cpu")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise AvatarPoserError(f"device {str(name)!r}: MPS (Apple GPU) is not available; choose auto or cpu")
    try:
        return torch.empty(0, device=device).device  # as tensors report it: 'cuda:0', not 'cuda'
    except RuntimeError as exc:  # a GPU index this machine does not have
        raise AvatarPoserError(f"device {str(name)!r}: {exc}") from None


class Predictor:
    """Causal full-body prediction with a trained network (use :func:`load_checkpoint`).

    The network runs on ``device`` (:func:`resolve_device`); inputs and outputs stay on the CPU.
    """

    def __init__(self, model: nn.Module, chunk: int = 512, smoothing: np.ndarray | None = None,
                 training_rest_joints: np.ndarray | None = None, training_head_height: float | None = None,
                 device: str | torch.device = "cpu"):
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.chunk = chunk  # windows (faithful) or frames (causal) per forward pass
        self.pelvis_offsets: torch.Tensor | None = None  # set by predict() for a pelvis-regressing network
        # (22,) RotationSmoother weights stored with the checkpoint, or None for the raw network output.
        self.smoothing = None if smoothing is None else np.asarray(smoothing, dtype=np.float64)
        # (22,3) [m] the body the network was trained on (checkpoint key ``training_rest_joints``):
        # the template that calibration scales to a user, and the size network inputs are scaled to.
        rest = NEUTRAL_REST_JOINTS if training_rest_joints is None else training_rest_joints
        self.training_rest_joints = np.array(rest, dtype=np.float64).reshape(NUM_JOINTS, 3)
        # [m] the training clips' standing head height as calibration measures it (checkpoint key
        # ``training_head_height``; ``calibration.measure_standing_head_height``): body_scale = user's / this.
        self.training_head_height = training_head_height

    @property
    def name(self) -> str:
        return model_name(self.model)

    @property
    def num_inputs(self) -> int:
        return self.model.num_inputs

    @property
    def window(self) -> int:
        return self.model.window

    @torch.inference_mode()
    def predict(self, features: torch.Tensor) -> torch.Tensor:
        """Causal poses from features.

        Args:
            features: (N,18K) tracker features (``tracker_features``), one row per frame.

        Returns:
            (N,22,3,3) float32 local rotations on the CPU; row t uses feature rows <= t only
            (rows 0..window-1: the growing prefix; later: the last ``window`` rows).
        """
        features = torch.as_tensor(features, dtype=torch.float32).to(self.device)
        if features.ndim != 2 or features.shape[1] != FEATURE_DIM[self.num_inputs]:
            raise AvatarPoserError(f"features must have shape (N, {FEATURE_DIM[self.num_inputs]}) for a "
                                   f"{self.num_inputs}-input model, got {tuple(features.shape)}")
        if isinstance(self.model, CausalAvatarPoser):
            cache = self.model.new_cache()
            out = [self.model.forward_with_pelvis(features[None, i:i + self.chunk], cache)
                   for i in range(0, len(features), self.chunk)]
            root, body = (torch.cat(parts, 1)[0] for parts in list(zip(*out))[:2])
            self.pelvis_offsets = torch.cat([o[2] for o in out], 1)[0].cpu() if out and out[0][2] is not None else None
        else:
            w = self.window
            out = [self.model(features[None, :i + 1]) for i in range(min(w - 1, len(features)))]
            windows = features.unfold(0, w, 1).permute(0, 2, 1) if len(features) >= w else features[:0, None]
            out += [self.model(windows[i:i + self.chunk]) for i in range(0, len(windows), self.chunk)]
            root, body = (torch.cat(parts, 0) for parts in zip(*out))
        return pose_from_6d(root, body).cpu()

    def predict_motion(self, signals: TrackerSignals, rest_joints: np.ndarray, ik: str = "fast",
                       body_scale: float = 1.0, floor_contact=DEFAULT_CONTACT_RULE) -> Motion:
        """Full-body motion from tracker signals, causally.

        Args:
            signals: head/wrist (and pelvis) poses, 60 fps, K = ``num_inputs`` trackers,
                world frame with the floor at z = 0.
            rest_joints: (22,3) [m] the avatar's rest joints (body frame).
            ik: arm refinement so the wrists meet the trackers, one of ``'fast'``,
                ``'adam'`` (the paper's), ``'none'``.
            body_scale: the user's size over ``training_rest_joints``' (calibration's
                ``body_scale``): the network sees tracker positions divided by it, at the
                body size it was trained on; root placement and IK use ``rest_joints``.
            floor_contact: the ``contact.ContactRule`` of the feet's floor contact (no sole under
                z = 0, planted feet stay planted; frame by frame, as streaming does), or None
                to leave the feet as the network puts them (for ablations).

        Returns:
            A Motion with the signals' T frames. Features start at frame 1 (frame 0
            has no velocity), so frame 0 repeats frame 1's rotations. The root is
            placed so the predicted head meets the tracked head.
        """
        from ..geometry.ik import refine_arms

        if ik not in IK_METHODS:
            raise AvatarPoserError(f"unknown ik method {ik!r}; choose one of {', '.join(IK_METHODS)}")
        expected = tracked_joints(self.num_inputs)
        if tuple(signals.joints) != expected:
            raise AvatarPoserError(f"this {self.num_inputs}-input model needs trackers on joints {expected}, "
                                   f"got {tuple(signals.joints)}")
        if signals.times is not None and len(signals.times) > 2 and np.ptp(np.diff(signals.times)) > 1e-6:
            problem = "uneven timestamps"
        elif signals.missing is not None:
            problem = "lost trackers"
        elif abs(signals.fps - DEFAULT_FPS) > 1e-6:
            problem = f"{signals.fps:g} fps"
        else:
            problem = None
        if problem:
            raise AvatarPoserError(f"the model runs on uniform {DEFAULT_FPS:g} fps frames with every tracker present, "
                                   f"got {problem}; resample first (resample.resample_tracker_signals, or "
                                   "pipeline.predict_from_trackers)")
        if len(signals.positions) < 2:
            raise AvatarPoserError("need at least 2 tracker frames (features use the previous frame)")
        rot = torch.as_tensor(signals.rotations, dtype=torch.float32)
        pos = torch.as_tensor(signals.positions, dtype=torch.float32)
        check_body_scale(body_scale)
        local = self.predict(tracker_features(rot, pos / body_scale))
        if self.smoothing is not None:
            local = torch.from_numpy(RotationSmoother(self.smoothing)(local.numpy())).float()
        local = torch.cat([local[:1], local], 0)
        rest = torch.as_tensor(np.asarray(rest_joints), dtype=torch.float32)
        if self.pelvis_offsets is not None:  # ablation: regressed pelvis, not the chain
            offsets = torch.cat([self.pelvis_offsets[:1], self.pelvis_offsets], 0) * body_scale
            trans = pos[:, expected.index(HEAD)] + offsets - rest[0]
        else:
            trans = root_translation(local, pos[:, expected.index(HEAD)], rest)
        hands = pos[:, [expected.index(LEFT_WRIST), expected.index(RIGHT_WRIST)]]
        if floor_contact is not None:  # before the arms: a lifted body still puts its hands on the controllers
            local, trans = local.double().numpy(), trans.double().numpy()
            times = np.arange(len(local)) / signals.fps
            for part in (slice(0, 1), slice(1, None)):  # frame 0 has no past, as a stream's first pose
                local[part], trans[part] = apply_floor_contact(local[part], trans[part], rest_joints, times[part],
                                                               floor_contact)
            local, trans = torch.from_numpy(local).float(), torch.from_numpy(trans).float()
        local = refine_arms(local, trans, rest, hands, ik)
        local, trans = local.double().numpy(), trans.double().numpy()
        return Motion(matrix_to_axis_angle_np(local), trans, np.asarray(rest_joints), signals.fps,
                      f"{self.name} prediction (ik={ik}{'' if floor_contact is not None else ', no floor contact'})")


BODY_SCALE_RANGE = (0.3, 3.0)  # a user's size over the training body's, outside it: not a person


def check_body_scale(body_scale: float) -> float:
    """``body_scale`` as a float; ValueError unless finite and within ``BODY_SCALE_RANGE``."""
    low, high = BODY_SCALE_RANGE
    if not (np.isfinite(body_scale) and low <= body_scale <= high):
        raise AvatarPoserError(f"body_scale must be in [{low:g}, {high:g}], got {body_scale}")
    return float(body_scale)


def root_translation(local_rotmats: torch.Tensor, head_positions: torch.Tensor, rest_joints: torch.Tensor) -> torch.Tensor:
    """(T,3) AMASS ``trans`` [m] that puts the FK head of each pose at the tracked head.

    Args:
        local_rotmats: (T,22,3,3) local rotations; root = global orientation.
        head_positions: (T,3) [m] tracked head (joint 15) world positions.
        rest_joints: (22,3) [m] rest joints.
    """
    pos, _ = forward_kinematics(local_rotmats, torch.zeros_like(head_positions), rest_joints)
    return head_positions - pos[:, HEAD]
