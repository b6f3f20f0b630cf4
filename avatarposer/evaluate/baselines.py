"""Baselines for full-body pose from a headset and two controllers.

Every baseline has ``fit(train_motions)`` and the predictor interface of
:mod:`avatarposer.evaluate.runner`: ``predict_motion(signals, rest_joints, ik) -> Motion``,
running causally (frame t uses trackers up to t) and returning one pose per
signal frame. The pelvis is placed so that the predicted head joint lands on
the tracked head, as AvatarPoser does.

* :class:`PureIK` (Final-IK-like): upright pelvis facing the head's heading,
  spine leaning so the head can sit at its tracked height, neck and head
  turning to the head orientation, analytic two-bone IK for each arm, legs in
  the standing rest pose.
* :class:`NearestNeighbour` (CoolMoves, Ahuja et al. 2021): k nearest training
  frames on heading-relative tracker features of the current frame and a short
  history (scipy ``cKDTree``); their poses are averaged.
* :class:`GRUBaseline` (LoBSTr-style, Yang et al. 2021): a GRU over the 54-D
  AvatarPoser features predicting all 22 local rotations in 6D.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..atomic import atomic_path
from ..config import config_from_dict
from ..data.motion import Motion
from ..errors import AvatarPoserError
from ..geometry.fk import forward_kinematics, forward_kinematics_np
from ..geometry.heading import facing_rotations_np
from ..geometry.ik import IK_METHODS, two_bone_ik
from ..geometry.rotations import matrix_to_axis_angle_np, matrix_to_rot6d, rot6d_to_matrix
from ..geometry.skeleton import (BODY_TO_WORLD, FOOT_JOINTS, HEAD, LEFT_ARM, NECK, NUM_JOINTS, PELVIS, RIGHT_ARM,
                                 SPINE_JOINTS, TRACKED_JOINTS, Skeleton)
from ..headset.features import FEATURE_DIM, TrackerSignals, feature_slices, tracker_features

# ------------------------------------------------------------ helpers ---

def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)




def _check_signals(signals: TrackerSignals, rest_joints: np.ndarray, ik: str) -> np.ndarray:
    if ik not in IK_METHODS:
        raise AvatarPoserError(f"ik must be one of {IK_METHODS}, got {ik!r}")
    signals.index(*TRACKED_JOINTS)
    return Skeleton(rest_joints).rest_joints


def motion_from_head(local_rotmats: np.ndarray, signals: TrackerSignals, rest_joints: np.ndarray, ik: str) -> Motion:
    """Motion whose head joint follows the head tracker; optional arm refinement by :mod:`avatarposer.geometry.ik`.

    Args:
        local_rotmats: (T,22,3,3) local rotations, root = global orientation.
        signals: the T-frame tracker signals the pose was predicted from.
        rest_joints: (22,3) [m] body-frame rest joints.
        ik: "none", or an :func:`avatarposer.geometry.ik.refine_arms` method pulling the wrists onto the controllers.
    """
    head_target = signals.positions[:, signals.index(HEAD)]
    pos, _ = forward_kinematics_np(local_rotmats, np.zeros((len(local_rotmats), 3)), rest_joints)
    trans = head_target - pos[:, HEAD]
    if ik != "none":
        from ..geometry.ik import refine_arms

        hands = signals.positions[:, signals.index(LEFT_ARM[-1], RIGHT_ARM[-1])]
        local_rotmats = refine_arms(*(torch.as_tensor(x, dtype=torch.float64) for x in (local_rotmats, trans, rest_joints, hands)),
                                    ik).numpy()
    return Motion(matrix_to_axis_angle_np(local_rotmats), trans, rest_joints, signals.fps, "prediction")


def _pad_first(signals: TrackerSignals) -> TrackerSignals:
    """The signals with frame 0 repeated in front, so features exist for every frame causally."""
    return dataclasses.replace(signals, rotations=np.concatenate([signals.rotations[:1], signals.rotations]),
                               positions=np.concatenate([signals.positions[:1], signals.positions]))


# ------------------------------------------------------------- pure IK ---

@dataclasses.dataclass
class PureIKConfig:
    """Pure IK settings.

    Attributes:
        max_lean_deg: largest forward spine lean [deg]; a head lower still lowers the pelvis.
        pole: elbow pole direction in the rest-facing frame (x = body left, y = back, z = up), mirrored for the right arm.
    """

    max_lean_deg: float = 75.0
    pole: tuple[float, float, float] = (0.3, 0.5, -1.0)


class PureIK:
    """Final-IK-like analytic solver: heading-upright pelvis, leaning spine, two-bone arm IK, standing legs."""

    def __init__(self, config: PureIKConfig | None = None):
        self.config = config or PureIKConfig()
        self.floor_height = 0.0  # [m] world z of the lowest foot joint when standing

    def fit(self, train_motions: list[Motion]) -> "PureIK":
        """Estimate the floor height: median over frames of the lowest foot joint's z."""
        lows = [m.forward_kinematics()[0][:, list(FOOT_JOINTS), 2].min(1) for m in train_motions]
        self.floor_height = float(np.median(np.concatenate(lows)))
        return self

    def predict_motion(self, signals: TrackerSignals, rest_joints: np.ndarray, ik: str = "none") -> Motion:
        """(T,) tracker frames -> T-frame Motion; the arms are solved analytically, ``ik`` refines them further."""
        rest = _check_signals(signals, rest_joints, ik)
        t = signals.positions.shape[0]
        head_rot = signals.rotations[:, signals.index(HEAD)]
        head_pos = signals.positions[:, signals.index(HEAD)]
        heading = facing_rotations_np(head_rot)
        local = np.tile(np.eye(3), (t, NUM_JOINTS, 1, 1))
        local[:, 0] = heading @ BODY_TO_WORLD

        # Spine: lean forward, spread over spine1-3, so the head can reach its height above a standing pelvis.
        foot_low = rest[list(FOOT_JOINTS), 1].min()
        standing_pelvis = self.floor_height + rest[0, 1] - foot_low
        spine_height = rest[HEAD, 1] - rest[0, 1]
        cos_lean = np.clip((head_pos[:, 2] - standing_pelvis) / spine_height, math.cos(math.radians(self.config.max_lean_deg)), 1.0)
        lean = Rotation.from_euler("x", np.arccos(cos_lean)[:, None] / 3).as_matrix()
        spine3 = local[:, PELVIS]
        for j in SPINE_JOINTS:
            local[:, j] = lean
            spine3 = spine3 @ lean
        # Neck and head share the remaining head rotation.
        rest_of_head = Rotation.from_matrix(np.swapaxes(spine3, -1, -2) @ head_rot).as_rotvec()
        local[:, NECK] = Rotation.from_rotvec(rest_of_head / 2).as_matrix()
        local[:, HEAD] = np.swapaxes(local[:, NECK], -1, -2) @ np.swapaxes(spine3, -1, -2) @ head_rot

        pos, _ = forward_kinematics_np(local, np.zeros((t, 3)), rest)
        trans = head_pos - pos[:, HEAD]
        # Two-bone IK of both arms (``ik.two_bone_ik``), elbows bending toward the configured poles.
        arms = (LEFT_ARM, RIGHT_ARM)
        targets = signals.positions[:, signals.index(*(arm[-1] for arm in arms))]
        poles = np.stack([heading @ (np.array(self.config.pole) * (side, 1.0, 1.0)) for side in (1.0, -1.0)], 1)
        local = two_bone_ik(local, trans, rest, targets, poles)
        _, glob = forward_kinematics_np(local, trans, rest)
        for _, elbow, wrist in arms:
            wrist_rot = signals.rotations[:, signals.index(wrist)]
            local[:, wrist] = np.swapaxes(glob[:, elbow], -1, -2) @ wrist_rot
        return motion_from_head(local, signals, rest, ik)


# --------------------------------------------------- nearest neighbour ---

@dataclasses.dataclass
class NearestNeighbourConfig:
    """CoolMoves-style KNN settings.

    Attributes:
        k: neighbours averaged.
        history_s: past times [s] whose tracker positions join the current frame's features.
        stride: keep every ``stride``-th training frame.
        rotation_weight: metres a unit of 6D rotation difference counts as.
        max_train_frames: cap on stored training frames (evenly subsampled beyond it).
    """

    k: int = 8
    history_s: tuple[float, ...] = (0.1, 0.25)
    stride: int = 2
    rotation_weight: float = 0.3
    max_train_frames: int = 400_000


class NearestNeighbour:
    """Returns the average pose of the k training frames whose tracker features are nearest."""

    def __init__(self, config: NearestNeighbourConfig | None = None):
        self.config = config or NearestNeighbourConfig()
        self._tree: cKDTree | None = None
        self._root: np.ndarray | None = None  # (N,4) heading-relative root quaternions xyzw
        self._body: np.ndarray | None = None  # (N,21,4) local quaternions of joints 1-21 xyzw

    def features(self, signals: TrackerSignals) -> np.ndarray:
        """(T,F) heading-relative features: head height, head and wrist rotations (6D), wrists relative
        to the head, and every tracker's past positions relative to the current head, all causal."""
        idx = signals.index(*TRACKED_JOINTS)
        rot, pos = signals.rotations[:, idx], signals.positions[:, idx]
        t = pos.shape[0]
        heading_t = np.swapaxes(facing_rotations_np(rot[:, 0]), -1, -2)  # world -> heading frame
        w = self.config.rotation_weight
        rel_rot = heading_t[:, None] @ rot
        parts = [pos[:, 0, 2:3], w * rel_rot[..., :, :2].swapaxes(-1, -2).reshape(t, -1),
                 np.einsum("tij,tkj->tki", heading_t, pos[:, 1:] - pos[:, :1]).reshape(t, -1)]
        for h in self.config.history_s:
            past = pos[np.maximum(np.arange(t) - round(h * signals.fps), 0)]
            parts.append(np.einsum("tij,tkj->tki", heading_t, past - pos[:, None, 0]).reshape(t, -1))
        return np.concatenate(parts, -1)

    def fit(self, train_motions: list[Motion]) -> "NearestNeighbour":
        """Index every ``stride``-th frame of ``train_motions`` (at most ``max_train_frames``)."""
        if not train_motions:
            raise AvatarPoserError("NearestNeighbour.fit needs at least one training motion")
        feats, roots, bodies = [], [], []
        for m in train_motions:
            sig = TrackerSignals.from_motion(m)
            keep = slice(None, None, self.config.stride)
            feats.append(self.features(sig)[keep].astype(np.float32))
            heading_t = np.swapaxes(facing_rotations_np(sig.rotations[:, 0]), -1, -2)
            roots.append(Rotation.from_matrix((heading_t @ m.local_rotmats()[:, 0])[keep]).as_quat().astype(np.float32))
            bodies.append(Rotation.from_rotvec(m.poses[keep, 1:].reshape(-1, 3)).as_quat().reshape(-1, NUM_JOINTS - 1, 4).astype(np.float32))
        feats, roots, bodies = np.concatenate(feats), np.concatenate(roots), np.concatenate(bodies)
        if len(feats) > self.config.max_train_frames:
            keep = np.linspace(0, len(feats) - 1, self.config.max_train_frames).round().astype(int)
            feats, roots, bodies = feats[keep], roots[keep], bodies[keep]
        self._tree, self._root, self._body = cKDTree(feats), roots, bodies
        return self

    def predict_motion(self, signals: TrackerSignals, rest_joints: np.ndarray, ik: str = "none") -> Motion:
        """Average of the k nearest training poses per frame, turned to the current heading."""
        if self._tree is None:
            raise AvatarPoserError("NearestNeighbour: call fit(train_motions) before predict_motion")
        rest = _check_signals(signals, rest_joints, ik)
        k = min(self.config.k, self._tree.n)
        _, nn = self._tree.query(self.features(signals), k=k)
        nn = np.asarray(nn).reshape(len(signals.positions), k)
        quats = np.concatenate([self._root[nn][:, :, None], self._body[nn]], 2).astype(np.float64)  # (T,k,22,4)
        sign = np.sign((quats * quats[:, :1]).sum(-1, keepdims=True))
        mean = _normalize((quats * np.where(sign == 0, 1.0, sign)).mean(1))
        local = Rotation.from_quat(mean.reshape(-1, 4)).as_matrix().reshape(-1, NUM_JOINTS, 3, 3)
        local[:, 0] = facing_rotations_np(signals.rotations[:, signals.index(HEAD)]) @ local[:, 0]
        return motion_from_head(local, signals, rest, ik)


# ------------------------------------------------------------------ GRU ---

@dataclasses.dataclass
class GRUConfig:
    """LoBSTr-style GRU baseline settings.

    Attributes:
        hidden: GRU width. layers: stacked GRU layers.
        window: training window [frames]. batch: windows per step. lr: Adam learning rate.
        position_weight: weight of the head-relative joint position L1 loss [per m] next to the 6D L1 loss.
        seed: random seed of initialisation and window sampling.
    """

    hidden: int = 256
    layers: int = 2
    window: int = 90
    batch: int = 32
    lr: float = 1e-3
    position_weight: float = 1.0
    seed: int = 0


class _GRUNet(torch.nn.Module):
    def __init__(self, config: GRUConfig, in_dim: int = FEATURE_DIM[3]):
        super().__init__()
        self.gru = torch.nn.GRU(in_dim, config.hidden, config.layers, batch_first=True)
        self.head = torch.nn.Linear(config.hidden, NUM_JOINTS * 6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B,T,54) normalised features -> (B,T,22,6) local 6D rotations."""
        return self.head(self.gru(x)[0]).reshape(*x.shape[:2], NUM_JOINTS, 6)


def gru_inputs(signals: TrackerSignals) -> np.ndarray:
    """(T,54) float32 AvatarPoser features for every frame (frame 0 repeated first), with the
    horizontal head position subtracted from the three tracker positions."""
    sig = _pad_first(signals)
    idx = sig.index(*TRACKED_JOINTS)
    f = tracker_features(torch.as_tensor(sig.rotations[:, idx]), torch.as_tensor(sig.positions[:, idx])).numpy()
    position = feature_slices(len(idx)).position
    pos = f[:, position].reshape(-1, len(idx), 3)
    pos[..., :2] -= pos[:, :1, :2]
    f[:, position] = pos.reshape(len(f), -1)
    return f.astype(np.float32)


class GRUBaseline:
    """A GRU over the AvatarPoser features predicting the full body, pelvis placed from the head."""

    def __init__(self, config: GRUConfig | None = None):
        self.config = config or GRUConfig()
        torch.manual_seed(self.config.seed)
        self.net = _GRUNet(self.config)
        self.mean = np.zeros(FEATURE_DIM[3], np.float32)
        self.std = np.ones(FEATURE_DIM[3], np.float32)
        self.steps = 0

    def fit(self, train_motions: list[Motion], minutes: float = 10.0, log_every: int = 0,
            steps: int | None = None) -> "GRUBaseline":
        """Train on random windows of ``train_motions`` (Adam, L1 losses) for ``steps`` optimisation steps
        when given (the same weights on every machine for a seed), else for ``minutes`` of wall time;
        ``log_every`` > 0 prints the loss every that many steps. ``self.steps`` counts every step so far."""
        if steps is not None and steps < 1:
            raise AvatarPoserError(f"GRUBaseline.fit: steps must be at least 1, got {steps}")
        cfg = self.config
        clips = [m for m in train_motions if m.num_frames >= 2]
        if not clips:
            raise AvatarPoserError("GRUBaseline.fit needs at least one training motion with 2 or more frames")
        inputs = [gru_inputs(TrackerSignals.from_motion(m)) for m in clips]
        allx = np.concatenate(inputs)
        self.mean, self.std = allx.mean(0), np.maximum(allx.std(0), 1e-3)
        targets = [matrix_to_rot6d(torch.as_tensor(m.local_rotmats())).float() for m in clips]
        rests = [torch.as_tensor(m.rest_joints, dtype=torch.float32) for m in clips]
        inputs = [torch.as_tensor((x - self.mean) / self.std) for x in inputs]
        lengths = np.array([len(x) for x in inputs], float)
        rng = np.random.default_rng(cfg.seed)
        opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.net.train()
        stop_step = math.inf if steps is None else self.steps + steps
        deadline = math.inf if steps is not None else time.monotonic() + 60.0 * minutes
        while self.steps < stop_step and time.monotonic() < deadline:
            picks = rng.choice(len(inputs), size=cfg.batch, p=lengths / lengths.sum())
            xs, ys, rs = [], [], []
            for i in picks:
                n = len(inputs[i])
                w = min(cfg.window, n)
                s = int(rng.integers(0, n - w + 1))
                pad = cfg.window - w  # short clips: repeat their last frame
                xs.append(torch.cat([inputs[i][s:s + w], inputs[i][s + w - 1:s + w].expand(pad, -1)]))
                ys.append(torch.cat([targets[i][s:s + w], targets[i][s + w - 1:s + w].expand(pad, -1, -1)]))
                rs.append(rests[i])
            x, y, rest = torch.stack(xs), torch.stack(ys), torch.stack(rs)[:, None]
            pred = self.net(x)
            zeros = torch.zeros(*x.shape[:2], 3)
            p_pos = forward_kinematics(rot6d_to_matrix(pred), zeros, rest)[0]
            g_pos = forward_kinematics(rot6d_to_matrix(y), zeros, rest)[0]
            pos_loss = ((p_pos - p_pos[..., HEAD:HEAD + 1, :]) - (g_pos - g_pos[..., HEAD:HEAD + 1, :])).abs().mean()
            loss = (pred - y).abs().mean() + cfg.position_weight * pos_loss
            opt.zero_grad()
            loss.backward()
            opt.step()
            self.steps += 1
            if log_every and self.steps % log_every == 0:
                print(f"GRU step {self.steps}: loss {loss.item():.4f}", flush=True)
        self.net.eval()
        return self

    @torch.no_grad()
    def predict_motion(self, signals: TrackerSignals, rest_joints: np.ndarray, ik: str = "none") -> Motion:
        """Run the GRU over the whole sequence (causal by construction) -> T-frame Motion."""
        rest = _check_signals(signals, rest_joints, ik)
        x = torch.as_tensor((gru_inputs(signals) - self.mean) / self.std)[None]
        local = rot6d_to_matrix(self.net(x)[0].double()).numpy()
        return motion_from_head(local, signals, rest, ik)

    def save(self, path: str | Path) -> Path:
        """Write weights, normalisation and config to ``path`` (.pt) atomically."""
        path = Path(path)
        with atomic_path(path) as tmp:
            torch.save({"config": dataclasses.asdict(self.config), "state_dict": self.net.state_dict(),
                        "mean": torch.as_tensor(self.mean), "std": torch.as_tensor(self.std), "steps": self.steps}, tmp)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "GRUBaseline":
        """Read a file written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such GRU baseline file")
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)  # tensors and plain types only: no code
            model = cls(config_from_dict(GRUConfig, data["config"], str(path)))
            model.net.load_state_dict(data["state_dict"])
        except Exception as exc:  # a foreign or crafted file, missing keys, wrong shapes
            raise AvatarPoserError(f"{path}: not a GRU baseline file ({exc})") from None
        model.mean, model.std = (np.asarray(data[k], dtype=np.float32) for k in ("mean", "std"))
        model.steps = data["steps"]
        model.net.eval()
        return model
