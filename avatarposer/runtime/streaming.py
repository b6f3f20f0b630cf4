"""Frame-by-frame (real-time) full-body prediction from live tracker poses.

:class:`StreamingPoser` has two entry points:

* :meth:`StreamingPoser.step` -- clean 60 Hz frames: gives, frame after frame, what
  ``Predictor.predict_motion`` gives offline for the same frames (frames 1..T-1; the
  first frame only primes the velocities), to float32 rounding.
* :meth:`StreamingPoser.push` -- what a real device gives: frames at any rate with
  timestamps, jitter and gaps, quaternions that may be NaN, zero or non-unit,
  trackers marked lost, jumps and recentres. The network runs on a 60 Hz grid
  (inputs interpolated onto it), the pose comes back at the input's timestamp
  (the newest grid frame's rotations carried on at their rate to that time, root
  and arm IK from this frame's trackers), always finite, with a status from
  :data:`STATUSES`.

With the default :class:`~avatarposer.learn.networks.CausalAvatarPoser` each step runs
the network on the new frame alone: the model's one-frame step
(``CausalAvatarPoser.step``, its key/value cache of the previous ``window - 1``
frames as inputs and outputs) exported to ONNX and run by onnxruntime on one
thread (:class:`~avatarposer.learn.onnx_step.OnnxStep`; int8 weights by default). The
faithful :class:`~avatarposer.learn.networks.AvatarPoser` re-encodes its whole 40-frame
window in torch every step. Root placement, arm IK and the feet's floor contact
(:class:`~avatarposer.data.contact.FloorContact`: no sole under the floor, planted feet
stay planted) run in numpy.

A smaller network streams the same way: ``load_checkpoint('streaming')`` is the shipped 1-block
student distilled from the default model (``train --layers 1 --init default --teacher default``);
its int8 step costs about 0.6x the full one. It is an option, not the default: its MPJPE is a few
per cent above the full model's (``assets/MODEL_CARD.md``, "Streaming student").
"""
from __future__ import annotations

import collections
import copy
import dataclasses
import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..data.contact import DEFAULT_RULE, FloorContact
from ..data.motion import DEFAULT_FPS
from ..errors import AvatarPoserError
from ..geometry.ik import IK_METHODS, STREAMING_IK_METHODS, two_bone_ik
from ..geometry.rotations import geodesic_angle_np, matrix_to_axis_angle_np, quaternion_to_matrix_np
from ..geometry.skeleton import (BODY_TO_WORLD, FOOT_JOINTS, HEAD, JOINT_NAMES, LEFT_WRIST, NUM_JOINTS, RIGHT_WRIST,
                                 Skeleton)
from ..geometry.splines import slerp
from ..headset.features import MAX_POSITION, is_rotation, tracked_joints, tracker_features
from ..headset.resample import GAP_SECONDS  # a longer pause between frames is a gap: no interpolation across it
from ..learn.networks import HEAD_CHAIN, CausalAvatarPoser, pose_from_6d
from ..learn.onnx_step import OnnxStep
from ..learn.predictor import Predictor, RotationSmoother, check_body_scale, resolve_device

# Statuses of a pushed frame (StreamPose.status):
#   ok        every tracker valid; the pose is predicted from this frame.
#   degraded  predicted, but an input was repaired: a non-unit quaternion normalised, a wrist
#             missing for <= HOLD_SECONDS carried with the head, velocities restarted after a
#             gap > GAP_SECONDS, or a timestamp that did not increase (the previous pose again).
#   lost      no usable input (head missing, a tracker glitching, or a tracker missing for longer
#             than HOLD_SECONDS): the last good pose is held; after HOLD_SECONDS the next good
#             frame restarts the stream.
#   reset     the model state was (re)started at this frame: the first frame, a recentre, a gap
#             over HOLD_SECONDS, or the first good frame after a loss over HOLD_SECONDS.
STATUSES = ("ok", "degraded", "lost", "reset")
HOLD_SECONDS = 0.5  # the last good pose is held this long, then the stream resets
JUMP_METRES = 0.5  # a tracker that moves further in one frame jumped (a glitch, or a recentre)
RECENTRE_SHAPE_METRES = 0.1  # all trackers jumping with their distances kept to this is a recentre
MAX_HEAD_TURN = np.radians(60.0)  # a head turn beyond this in one frame is a recentre (no neck turns that fast)
# After frames without a good sample, the jump and turn limits grow by what a person can do meanwhile.
MAX_TRACKER_SPEED = 5.0  # [m/s] fast hand motion
MAX_HEAD_TURN_SPEED = np.radians(600.0)  # [rad/s] fast head turns
QUATERNION_NORM_TOLERANCE = 0.01  # |1 - |q|| beyond this is reported (and normalised)
# A pushed frame runs the network on the 60 Hz grid frames since the last one: at most this many
# (a longer pause is a gap, over which nothing is interpolated: the grid restarts at the new frame).
MAX_TICKS_PER_FRAME = int(math.ceil(GAP_SECONDS * DEFAULT_FPS)) + 2
MAX_TIMESTAMP = 1.0e9  # [s] |time| beyond this is refused (31 years; nanoseconds sent as seconds exceed it)


@dataclasses.dataclass
class StreamPose:
    """One output of :meth:`StreamingPoser.push`.

    Attributes:
        local_rotmats: (22,3,3) local rotations, root = global orientation (world).
        trans: (3,) [m] AMASS translation (pelvis minus rest pelvis), world z-up, floor z = 0.
        status: one of :data:`STATUSES`.
        time: [s] the input frame's timestamp.
        message: why the status is not ``ok`` ('' when it is).
    """

    local_rotmats: np.ndarray
    trans: np.ndarray
    status: str
    time: float
    message: str = ""

    def axis_angle(self) -> np.ndarray:
        """(22,3) local axis-angle [rad]."""
        return matrix_to_axis_angle_np(self.local_rotmats)


class StreamingPoser:
    """Stateful causal predictor: feed one tracker frame per :meth:`step` (clean, 60 Hz)
    or :meth:`push` (a real device: any rate, faults).

    Args:
        predictor: a loaded model (``load_checkpoint``).
        rest_joints: (22,3) [m] the avatar's rest joints (body frame).
        ik: ``'fast'`` (analytic two-bone arm IK) or ``'none'``; the iterative
            ``'adam'`` IK is for offline use (``Predictor.predict_motion``).
        body_scale: the user's size over the network's training body
            (``Calibration.body_scale``): the network sees positions divided by it.
        quantize: the default model's ONNX step with ``'int8'`` weights (the default;
            held-out MPJPE +0.001 cm) or ``'none'`` (fp32, equal to torch to ~1e-5).
        device: where the faithful model's torch step runs (:func:`~avatarposer.learn.predictor.resolve_device`;
            None: the predictor's device). The default model's ONNX step always runs on the CPU.
        floor_contact: the ``contact.ContactRule`` of the feet, or None to leave them as the
            network puts them (ablations); ``Predictor.predict_motion`` takes the same.
    """

    def __init__(self, predictor: Predictor, rest_joints: np.ndarray, ik: str = "fast", *, body_scale: float = 1.0,
                 quantize: str = "int8", device: str | torch.device | None = None,
                 floor_contact=DEFAULT_RULE):
        if ik not in STREAMING_IK_METHODS:
            raise AvatarPoserError(f"streaming supports ik in {STREAMING_IK_METHODS}, got {ik!r}"
                                   + (" (use Predictor.predict_motion for 'adam')" if ik in IK_METHODS else ""))
        if getattr(predictor.model, "pelvis_decoder", None) is not None:
            raise AvatarPoserError("streaming does not support the pelvis-regression ablation; use "
                                   "Predictor.predict_motion")
        self.predictor = predictor
        self.device = predictor.device if device is None else resolve_device(device)
        self.model = predictor.model
        self.ik = ik
        self._floor_rule = floor_contact
        self.set_skeleton(rest_joints, body_scale)
        self._causal = None
        model_device = next(self.model.parameters()).device
        if isinstance(self.model, CausalAvatarPoser):  # exported from a CPU copy, run by onnxruntime on the CPU
            cpu_model = self.model if model_device.type == "cpu" else copy.deepcopy(self.model).cpu()
            self._causal = OnnxStep(cpu_model, quantize=quantize)
        elif model_device != self.device:  # a copy: the predictor keeps its device
            self.model = copy.deepcopy(self.model).to(self.device)
        self._smoother = None if predictor.smoothing is None else RotationSmoother(predictor.smoothing)
        joints = tracked_joints(predictor.num_inputs)
        self._joint_names = [JOINT_NAMES[j] for j in joints]
        self._head, self._hands = joints.index(HEAD), [joints.index(LEFT_WRIST), joints.index(RIGHT_WRIST)]
        self.reset()

    def set_skeleton(self, rest_joints: np.ndarray, body_scale: float = 1.0) -> None:
        """Use another avatar skeleton (22,3) [m] and body scale from now on (e.g. after calibration)."""
        skeleton = Skeleton(rest_joints, "StreamingPoser")  # checks shape and finiteness
        check_body_scale(body_scale)
        self.rest_joints, self.body_scale = skeleton.rest_joints, float(body_scale)
        self._offsets = skeleton.offsets  # (22,3) [m] each joint minus its parent (row 0: the rest pelvis)
        self._contact = None if self._floor_rule is None else FloorContact(self.rest_joints, self._floor_rule)
        self._placed_at: float | None = None  # time of the last placed pose (the contact's dt)

    def reset(self) -> None:
        """Forget all past frames (start a new stream)."""
        self._previous: tuple[np.ndarray, np.ndarray] | None = None
        self._restart_model()
        self._time: float | None = None  # last pushed timestamp
        self._held: StreamPose | None = None  # last good output
        self._good: tuple[float, np.ndarray, np.ndarray] | None = None  # last valid input: time, rotations, positions
        self._wrist_last: dict[int, tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self._restart_pending = True

    def _restart_model(self) -> None:
        if self._contact is not None:  # a recentre or a long gap: the planted feet's places are gone too
            self._contact.reset()
        self._placed_at = None
        if self._causal is not None:
            self._causal.reset()
        if self._smoother is not None:
            self._smoother.reset()
        self._window: collections.deque[torch.Tensor] = collections.deque(maxlen=self.predictor.window)
        self._tick: tuple[np.ndarray, np.ndarray] | None = None  # tracker pose at the last 60 Hz grid frame
        self._grid = (0.0, 0)  # (origin [s], index of the next grid frame): grid frame k at origin + k / 60
        self._tick_time = 0.0  # [s] time of the newest grid frame run
        self._local: np.ndarray | None = None  # newest network output (smoothed)
        self._rate: np.ndarray | None = None  # (22,3) its rotation per 60 Hz frame (local rotvec), for extrapolation

    # ------------------------------------------------------------- clean 60 Hz frames ---
    def step(self, rotations: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Pose of the avatar at the newest tracker frame (clean input at the model's 60 Hz).

        Args:
            rotations: (K,3,3) global tracker rotations, trackers ordered head,
                left wrist, right wrist (, pelvis) as ``TrackerSignals``.
            positions: (K,3) [m] world tracker positions.

        Returns:
            None for the first frame of a stream (it has no velocity); afterwards
            ``(local_rotmats (22,3,3), trans (3,))`` float64, AMASS semantics.
        """
        k = self.predictor.num_inputs
        rotations, positions = np.asarray(rotations, np.float64), np.asarray(positions, np.float64)
        if rotations.shape != (k, 3, 3) or positions.shape != (k, 3):
            raise AvatarPoserError(f"a {k}-input model needs rotations ({k}, 3, 3) and positions ({k}, 3), "
                                   f"got {rotations.shape} and {positions.shape}")
        if not (np.isfinite(rotations).all() and np.isfinite(positions).all() and is_rotation(rotations).all()):
            raise AvatarPoserError("step() takes clean frames: finite positions and rotation matrices (orthonormal, "
                                   "det +1); the stream is unchanged. Use push() for raw device frames (NaN, lost "
                                   "trackers, ...)")
        previous, self._previous = self._previous, (rotations, positions)
        if previous is None:
            return None
        time = 0.0 if self._placed_at is None else self._placed_at + 1.0 / DEFAULT_FPS
        return self._place(self._network(previous, (rotations, positions)), rotations, positions, time)

    def _network(self, previous: tuple[np.ndarray, np.ndarray], current: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """(22,3,3) smoothed local rotations for ``current`` given the ``previous`` 60 Hz frame."""
        s = self.body_scale
        prev, cur = (previous[0], previous[1] / s), (current[0], current[1] / s)
        if self._causal is not None:
            local = self._causal(prev, *cur)
        else:
            local = self._window_step(prev, *cur)
        if self._smoother is not None:
            local = self._smoother(local[None])[0]
        return local

    def _place(self, local: np.ndarray, rotations: np.ndarray, positions: np.ndarray, time: float
               ) -> tuple[np.ndarray, np.ndarray]:
        """Root translation from the tracked head, the feet's floor contact, then arm IK onto the tracked
        wrists (``time`` [s]: this pose's, for the feet's speed)."""
        trans = positions[self._head] - self._head_offset(local)
        if self._contact is not None:  # before the arms: a lifted body still puts its hands on the controllers
            dt = np.nan if self._placed_at is None else time - self._placed_at
            local, trans = self._contact(local, trans, dt)
        if self.ik == "fast":
            local = two_bone_ik(local[None], trans[None], self.rest_joints, positions[None, self._hands])[0]
        self._placed_at = time
        return local, trans

    # ---------------------------------------------------------------- real devices ---
    def push(self, positions: np.ndarray, quaternions: np.ndarray, time: float | None = None,
             lost=None) -> StreamPose:
        """Pose of the avatar at one device frame, at any rate, whatever the frame holds.

        Args:
            positions: (K,3) [m] world tracker positions (head, left wrist, right wrist[, pelvis]),
                floor at z = 0; NaN for a tracker that has none.
            quaternions: (K,4) wxyz world tracker rotations; zero, NaN or non-unit values are handled.
            time: [s] the frame's timestamp (any rate, increasing, |time| <= :data:`MAX_TIMESTAMP`);
                None: 1/60 s after the last. A jump forward of more than ``HOLD_SECONDS``
                restarts the stream; a frame that is not newer is answered with the previous pose.
            lost: (K,) bool, trackers the device reports as not tracked.

        Returns:
            A :class:`StreamPose`, always finite, at this frame's time.

        Raises:
            ValueError: wrong shapes, or a timestamp that is NaN or beyond :data:`MAX_TIMESTAMP`.
        """
        k = self.predictor.num_inputs
        positions = np.asarray(positions, dtype=np.float64)
        quaternions = np.asarray(quaternions, dtype=np.float64)
        if positions.shape != (k, 3) or quaternions.shape != (k, 4):
            raise AvatarPoserError(f"a {k}-input model needs positions ({k}, 3) and quaternions ({k}, 4), "
                                   f"got {positions.shape} and {quaternions.shape}")
        lost = np.zeros(k, bool) if lost is None else np.asarray(lost, dtype=bool).reshape(k)
        if time is None:
            time = 0.0 if self._time is None else self._time + 1.0 / DEFAULT_FPS
        time = float(time)
        if not abs(time) <= MAX_TIMESTAMP:  # NaN fails too
            raise AvatarPoserError(f"timestamp {time:.3g} s is outside [-{MAX_TIMESTAMP:.0e}, {MAX_TIMESTAMP:.0e}] s "
                                   "(nanoseconds sent as seconds?); the stream is unchanged")
        if self._time is not None and time <= self._time:
            return self._hold(self._time, "degraded", f"timestamp {time:.4f} s did not increase")
        silence = np.inf if self._time is None else time - self._time  # since the device's last frame
        self._time = time

        valid, rotations, notes = self._check(positions, quaternions, lost)
        if not valid[self._head]:
            return self._lost(time, f"head tracker {notes[self._head]}")
        positions = positions.copy()
        for w in self._hands:
            if not valid[w]:
                if not self._carry_wrist(w, time, rotations, positions):
                    return self._lost(time, f"{self._joint_names[w]} tracker {notes[w]} for over {HOLD_SECONDS:g} s")
                notes[w] = f"{notes[w]} (carried with the head)"
        status, messages = ("degraded" if notes else "ok"), [f"{self._joint_names[i]} {n}" for i, n in notes.items()]

        if self._restart_pending:
            self._restart_model()
            self._restart_pending = False
            status, messages = "reset", ["stream (re)started", *messages]
        elif self._good is not None:
            t0, r0, p0 = self._good
            dt = time - t0  # since the last good frame
            extra = max(dt - 1.0 / DEFAULT_FPS, 0.0)  # missed frames since the last good one
            jump = np.linalg.norm(positions - p0, axis=-1)
            jumped = jump > JUMP_METRES + MAX_TRACKER_SPEED * extra
            turn = float(geodesic_angle_np(r0[self._head], rotations[self._head]))
            turned = turn > MAX_HEAD_TURN + MAX_HEAD_TURN_SPEED * extra
            if dt > HOLD_SECONDS:
                self._restart_model()
                status, messages = "reset", [f"gap of {1000 * dt:.0f} ms", *messages]
            elif silence <= GAP_SECONDS and (jumped.any() or turned):
                shape0 = np.linalg.norm(p0[:, None] - p0[None], axis=-1)
                shape = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
                rigid = np.abs(shape - shape0).max() < RECENTRE_SHAPE_METRES
                if rigid and (jumped.all() or turned):
                    self._restart_model()
                    status, messages = "reset", [f"recentre (moved {jump.max():.2f} m, turned {np.degrees(turn):.0f} deg)"]
                else:
                    worst = int(np.argmax(jump))
                    return self._lost(time, f"{self._joint_names[worst]} tracker jumped {jump[worst]:.2f} m in one frame")
            elif dt > GAP_SECONDS:  # no interpolation across a gap: restart the velocities, keep the context
                self._tick = None
                status, messages = "degraded", [f"gap of {1000 * dt:.0f} ms", *messages]

        self._advance(time, rotations, positions)
        local, trans = self._place(self._extrapolated(time), rotations, positions, time)
        if not (np.isfinite(local).all() and np.isfinite(trans).all()):
            self._restart_pending = True
            return self._lost(time, "the prediction was not finite; restarting")
        self._good = (time, rotations, positions)
        for w in self._hands:
            if valid[w]:
                self._wrist_last[w] = (time, rotations[self._head], positions[self._head], rotations[w], positions[w])
        self._held = StreamPose(local, trans, status, time, "; ".join(messages))
        return self._held

    def _check(self, positions, quaternions, lost) -> tuple[np.ndarray, np.ndarray, dict[int, str]]:
        """Per tracker: valid (K,) bool, rotations (K,3,3) (identity where invalid), and notes."""
        finite = np.isfinite(positions).all(-1) & np.isfinite(quaternions).all(-1)
        big = np.where(finite, np.abs(quaternions).max(-1), 0.0)  # scale first: |q| of 1e300 must not overflow
        unit = quaternions / np.where(big > 0, big, 1.0)[:, None]
        with np.errstate(over="ignore", invalid="ignore"):
            norms = np.linalg.norm(unit, axis=-1) * big
        notes: dict[int, str] = {}
        valid = np.ones(len(positions), bool)
        for i in range(len(positions)):
            if lost[i]:
                notes[i] = "marked lost"
            elif not finite[i]:
                notes[i] = "has NaN or inf values"
            elif not norms[i] >= 1e-6:
                notes[i] = "has a zero quaternion"
            elif np.abs(positions[i]).max() > MAX_POSITION:
                notes[i] = f"is {np.abs(positions[i]).max():.3g} m away"
            else:
                if abs(norms[i] - 1) > QUATERNION_NORM_TOLERANCE:
                    notes[i] = f"quaternion of norm {norms[i]:.3g} normalised"
                continue
            valid[i] = False
        unit = unit / np.where(valid, np.linalg.norm(np.where(valid[:, None], unit, 1.0), axis=-1), 1.0)[:, None]
        q = np.where(valid[:, None], unit, [1.0, 0, 0, 0])
        return valid, quaternion_to_matrix_np(q), notes

    def _carry_wrist(self, w: int, time: float, rotations: np.ndarray, positions: np.ndarray) -> bool:
        """Fill a missing wrist with its last good pose moved rigidly with the head; False after HOLD_SECONDS."""
        last = self._wrist_last.get(w)
        if last is None or time - last[0] > HOLD_SECONDS:
            return False
        _, r_head0, p_head0, r_w, p_w = last
        move = rotations[self._head] @ r_head0.T
        rotations[w] = move @ r_w
        positions[w] = positions[self._head] + move @ (p_w - p_head0)
        return True

    def _advance(self, time: float, rotations: np.ndarray, positions: np.ndarray) -> None:
        """Run the network on every 60 Hz grid frame up to ``time``, interpolating from the last valid input.

        The grid frames due are computed from the times, not counted: grid frame ``k`` lies at
        ``origin + k / DEFAULT_FPS``. At most :data:`MAX_TICKS_PER_FRAME` run per pushed frame;
        a frame further ahead starts the grid afresh at its own time (as a gap does).
        """
        fresh = self._tick is None
        if fresh:  # (re)start: zero velocity at this frame
            self._tick, self._grid = (rotations, positions), (time, 0)
        origin, first = self._grid
        newest = math.floor((time - origin) * DEFAULT_FPS + 1e-6)  # the last grid frame at or before ``time``
        if newest - first + 1 > MAX_TICKS_PER_FRAME:  # too far ahead to interpolate: restart the grid here
            self._tick, origin, first, newest, fresh = (rotations, positions), time, 0, 0, True
        for k in range(first, newest + 1):  # at most MAX_TICKS_PER_FRAME steps
            tick_time = origin + k / DEFAULT_FPS
            if self._good is not None and tick_time < time - 1e-9 and self._good[0] < tick_time:
                t0, r0, p0 = self._good
                w = (tick_time - t0) / (time - t0)
                turned = slerp(Rotation.from_matrix(r0), Rotation.from_matrix(rotations), np.full(len(r0), w))
                frame = (turned.as_matrix(), p0 + w * (positions - p0))
            else:
                frame = (rotations, positions)
            local = self._network(self._tick, frame)
            self._rate = (None if self._local is None or fresh else
                          Rotation.from_matrix(np.swapaxes(self._local, -1, -2) @ local).as_rotvec())
            fresh = False
            self._local, self._tick = local, frame
            self._tick_time = tick_time
        self._grid = (origin, max(first, newest + 1))

    def _extrapolated(self, time: float) -> np.ndarray:
        """(22,3,3) pose at ``time``: the newest 60 Hz output, carried on at its rate to ``time``.

        Between grid frames (a 90 Hz frame is up to 1/60 s after the newest one) each joint keeps
        turning at its rate over the last grid frame, so the pose does not lag the trackers.
        """
        ahead = (time - self._tick_time) * DEFAULT_FPS  # in [0, 1) grid frames
        if self._rate is None or ahead < 1e-6:
            return self._local
        return self._local @ Rotation.from_rotvec(self._rate * ahead).as_matrix()

    def _lost(self, time: float, why: str) -> StreamPose:
        """Hold the last good pose (status lost); after HOLD_SECONDS the next good frame restarts the stream."""
        if self._good is None or time - self._good[0] > HOLD_SECONDS:
            self._restart_pending = True
        return self._hold(time, "lost", why)

    def _hold(self, time: float, status: str, why: str) -> StreamPose:
        if self._held is None:  # nothing predicted yet: the rest pose standing on the floor at the origin
            local = np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3)).copy()
            local[0] = BODY_TO_WORLD
            feet = (self.rest_joints[list(FOOT_JOINTS)] - self.rest_joints[0]) @ BODY_TO_WORLD.T
            trans = np.array([0.0, 0.0, -feet[:, 2].min()]) - self.rest_joints[0]
            self._held = StreamPose(local, trans, status, time, why)
        return StreamPose(self._held.local_rotmats.copy(), self._held.trans.copy(), status, time, why)

    @torch.inference_mode()
    def _window_step(self, previous, rotations, positions) -> np.ndarray:
        """Faithful model: re-encode the last ``window`` feature rows; (22,3,3) float64."""
        rot = torch.as_tensor(np.stack([previous[0], rotations]), dtype=torch.float32)
        pos = torch.as_tensor(np.stack([previous[1], positions]), dtype=torch.float32)
        self._window.append(tracker_features(rot, pos)[0].to(self.device))
        root6d, body6d = self.model(torch.stack(tuple(self._window))[None])
        return pose_from_6d(root6d[0], body6d[0]).cpu().double().numpy()

    def _head_offset(self, local: np.ndarray) -> np.ndarray:
        """(3,) FK head position [m] of ``local`` (22,3,3) with ``trans = 0``."""
        r, p = local[0], self.rest_joints[0]
        for j in HEAD_CHAIN:
            p = p + r @ self._offsets[j]
            r = r @ local[j]
        return p
