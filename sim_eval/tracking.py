"""A physics-based tracking controller: can a simulated humanoid follow this motion?

:func:`track_motion` simulates (``mj_step``, contacts and gravity, no help by
default) the hinge humanoid of :mod:`mjcf` built for the motion's skeleton,
starting in the motion's first pose and velocity, and drives it with
sampling-based model-predictive control (:mod:`sim_eval.mpc`) in the style of
MuJoCo MPC's humanoid tracking task. It reports how long the humanoid tracks
before it falls and its joint position error: a trackability check for any
motion (captured, predicted or synthetic).

Plant: x-y-z hinge triples (``joint_type="hinge"``) with one position servo per
hinge, stiffness ``JOINT_KP`` [N m/rad] (for the ``mjcf.DEFAULT_MASS_KG``
humanoid) times the subject's mass over it, damping ``kd_ratio * kp`` on the hinge
(never clamped by the torque limit ``torque_limit``; inside the actuator, a saturated ankle
servo lost its damping and the foot chattered at 240 Hz, see ``mjcf.ActuatorGains``);
timestep 1/480 s, implicitfast. The servo target of a
hinge is ``q_ref + (kv / kp) qdot_ref + u``: the reference angle (the motion's
frames as intrinsic XYZ Euler angles, linear between frames; joints whose
angles leave the hinge ranges are refitted inside them by
:func:`fit_hinge_angles`) with a velocity feed-forward (clipped at
``MAX_FEEDFORWARD_RAD_S``), plus the planner's offset ``u``. The body geoms
collide with the floor only: mocap limbs pass through the humanoid's capsules
(hands through the torso, knee past knee), and those contacts trip it. The
floor contact is stiffer than MuJoCo's default (``CONTACT_SOLREF``, 10 ms
rather than 20 ms): with the default, heels sank 12 mm at heel strike. Its friction
cones are elliptic with ``impratio`` 10 (``CONTACT_CONE``, ``CONTACT_IMPRATIO``), MuJoCo's
setting against slip: with pyramidal cones, stance feet slid and tripped the walks.
Plain servos (``u = 0``) fall within about 1.3 s of a walk. With
``torque_feedforward`` the servo targets also carry :func:`support_torques`
(the reference's inverse dynamics with the ground holding the body up through
its stance feet) as offsets ``tau / kp``.

Planner (:class:`sim_eval.mpc.MPPIPlanner`): MPPI over ``u`` as a linear spline
of 4 knots over a 0.5 s horizon, 32 rollouts, replanning at 60 Hz (every frame), rollouts on
the plant's own model and timestep. Noise per actuator: ``config.mppi.noise``
(0.05 rad) times ``NOISE_SCALE`` of its joint group.

Cost of a rollout, mean over its states at 60 Hz (``COST_WEIGHTS``; ``|.|_s`` is
the smooth-abs norm ``sqrt(|x|^2 + d^2) - d`` with ``d = SMOOTH_ABS_M``):
``e_j`` = simulated minus target world position of joint ``j`` [m], ``m`` their mean,

* ``mean_position * |m|_s``, plus ``key_position * sum_k |e_k - m|_s`` over
  ``KEY_JOINTS`` (pelvis, knees, ankles, toes, wrists): where the body is, then its shape;
* ``root_orientation`` times the pelvis's rotation angle from its target [rad];
* ``mean_velocity * |dm/dt|_s`` [m/s];
* ``joint_velocity`` times the mean squared joint velocity error [rad^2/s^2]
  and ``control`` times the mean squared offset ``u`` [rad^2];
* ``fall`` when the pelvis is below ``FALL_PENALTY_HEIGHT`` of its target height.

Residual force (``residual_force=True``, off by default): a soft weld (spring
and damper, ``root_frequency_hz`` natural frequency, critically damped) between
the pelvis and a mocap body at the pelvis's target, the "residual force
control" of Yuan and Kitani (NeurIPS 2020) that makes physically impossible
motions trackable; its mean force in body weights says how much help the
motion needed.

Tracked time: until the pelvis is more than ``fall_pelvis_distance`` (0.5 m,
PHC's termination distance, Luo et al. ICCV 2023) from its target, or below
``fall_height_ratio`` (half) of its target height. MPJPE is global (no root
alignment), mean over the 22 joints and the tracked frames, in cm. Motions are
tracked at ``FRAME_HZ`` (resampled if their rate differs).

:func:`stitch_motions` joins clips into one longer motion (heading and position
aligned, cross-faded) for tracking tests longer than one capture.
"""
from __future__ import annotations

import dataclasses
import time

import mujoco
import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

import mjcf
from avatarposer.config import check_numbers
from avatarposer.data.contact import ContactRule
from avatarposer.errors import AvatarPoserError
from avatarposer.geometry.heading import facing_rotations_np
from avatarposer.data.motion import Motion
from avatarposer.geometry.skeleton import FOOT_JOINTS, HAND_JOINTS, JOINT_NAMES, KNEE_JOINTS, PELVIS
from avatarposer.geometry.splines import slerp

from sim_eval.export import qpos_velocity
from sim_eval.metrics import geom_lowest_points, inverse_dynamics
from sim_eval.thresholds import Thresholds
from sim_eval.mpc import STATE_SPEC, BatchRollout, MPPIConfig, MPPIPlanner, interpolate_knots
from sim_eval.replay import CHUNK_FRAMES, check_motion, chunks, poses_to_qpos, qpos_to_motion

FRAME_HZ = 60.0  # rate of the cost, the recorded simulation and the fall check [Hz]
# A tracked motion is a success (TrackingResult.success: the one definition, used by `avatarposer track`,
# `avatarposer eval --physics --track` and benchmarks/bench_tracking.py) when it was followed to the end
# (no fall), with no residual force, at this mean global MPJPE (root included) to the tracked motion or
# better, and with the pelvis within SUCCESS_ROOT_HEIGHT_CM of the target's height on this share of the
# frames (issue 22): a target that hovers above the floor is not followed by a humanoid standing on it.
# Issue 20 first asked for <= 10 cm; 5 cm is the bar the tracker is held to (docs/tracking.md).
SUCCESS_MPJPE_CM = 5.0
SUCCESS_ROOT_HEIGHT_CM = 2.0
SUCCESS_ROOT_HEIGHT_SHARE = 0.95
# Servo stiffness [N m/rad] of the mjcf.DEFAULT_MASS_KG humanoid, stiffest where the body's weight is carried:
# 1.5x the first MPPI tracker's gains, chosen with CONTACT_SOLREF so the stance legs sag less (the runs that
# chose them: docs/tracking.md).
JOINT_KP: dict[str, float] = {
    "left_hip": 1200.0, "right_hip": 1200.0, "spine1": 1500.0, "left_knee": 900.0, "right_knee": 900.0,
    "spine2": 1500.0, "left_ankle": 2250.0, "right_ankle": 2250.0, "spine3": 1200.0, "left_foot": 450.0,
    "right_foot": 450.0, "neck": 300.0, "left_collar": 450.0, "right_collar": 450.0, "head": 150.0,
    "left_shoulder": 450.0, "right_shoulder": 450.0, "left_elbow": 225.0, "right_elbow": 225.0,
    "left_wrist": 75.0, "right_wrist": 75.0,
}
# Floor contact of the body geoms: MuJoCo solref (time constant [s], damping ratio). 0.01 s is 4x stiffer than
# MuJoCo's default 0.02 s, which lets a heel sink 12 mm at heel strike (2 body weights); stiffer tracked worse
# (docs/tracking.md).
CONTACT_SOLREF = (0.01, 1.0)
# Friction: elliptic cones with impratio 10, MuJoCo's setting against slip: with the default pyramidal cones
# (impratio 1) loaded stance feet slide. About 20 % more CPU a step (the comparison: docs/tracking.md).
CONTACT_CONE = mujoco.mjtCone.mjCONE_ELLIPTIC
CONTACT_IMPRATIO = 10.0
# Planner noise per joint group, times MPPIConfig.noise: the legs carry the body, the head matters least.
NOISE_SCALE: dict[str, float] = {
    "left_hip": 1.0, "right_hip": 1.0, "left_knee": 1.0, "right_knee": 1.0, "left_ankle": 1.0, "right_ankle": 1.0,
    "spine1": 0.5, "spine2": 0.5, "spine3": 0.5, "left_foot": 0.5, "right_foot": 0.5,
    "left_collar": 0.3, "right_collar": 0.3, "left_shoulder": 0.3, "right_shoulder": 0.3,
    "left_elbow": 0.3, "right_elbow": 0.3, "left_wrist": 0.3, "right_wrist": 0.3,
    "neck": 0.2, "head": 0.2,
}
KEY_JOINTS: tuple[int, ...] = (PELVIS, *KNEE_JOINTS, *FOOT_JOINTS, *HAND_JOINTS)  # where the body is, then its shape
COST_WEIGHTS: dict[str, float] = {
    "mean_position": 300.0, "key_position": 30.0, "root_orientation": 3.0,
    "mean_velocity": 30.0, "key_velocity": 3.0, "joint_velocity": 0.001, "control": 1.0, "fall": 1000.0,
}
SMOOTH_ABS_M = 0.01  # [m] (and m/s) smoothing of the smooth-abs norms
FALL_PENALTY_HEIGHT = 0.6  # pelvis height over its target height below which a rollout pays COST_WEIGHTS["fall"]
MAX_TORQUE_OFFSET_RAD = 0.3  # [rad] clip of the torque feed-forward, as a servo-target offset tau / kp
MAX_FEEDFORWARD_RAD_S = 20.0  # [rad/s] clip of the servos' velocity feed-forward (fitted hinge angles can jump)
_ROOT_TARGET = "root_target"  # mocap body of the residual force


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    """Settings of :func:`track_motion`.

    Attributes:
        kd_ratio: servo damping over stiffness [s].
        gain_scale: multiplies every ``JOINT_KP``.
        torque_limit: servo torque limit [N m].
        root_frequency_hz: natural frequency of the residual-force weld [Hz].
        fall_pelvis_distance: pelvis distance from its target [m] beyond which tracking has failed.
        fall_height_ratio: pelvis height over its target height below which tracking has failed.
        mppi: planner settings.
        seed: seed of the planner's noise.
        nthread: rollout threads (0: the calling thread).
        torque_feedforward: add the reference's support torques to the servo targets
            (:func:`support_torques`, as offsets ``tau / kp``). Off by default: it holds a stance up
            (a crouch sags 0.9 mm instead of 4.3) but tracked no more walks (docs/tracking.md).
    """

    kd_ratio: float = 0.1
    gain_scale: float = 1.0
    torque_limit: float = 500.0
    root_frequency_hz: float = 2.0
    fall_pelvis_distance: float = 0.5
    fall_height_ratio: float = 0.5
    mppi: MPPIConfig = MPPIConfig()
    seed: int = 0
    nthread: int = 0
    torque_feedforward: bool = False

    def __post_init__(self):
        check_numbers(self, strict=True, skip=("mppi", "seed", "nthread", "torque_feedforward"))
        if self.nthread < 0:
            raise AvatarPoserError(f"TrackingConfig.nthread must be >= 0, got {self.nthread}")
        if not isinstance(self.mppi, MPPIConfig):
            raise AvatarPoserError(f"TrackingConfig.mppi must be an MPPIConfig, got {type(self.mppi).__name__}")


@dataclasses.dataclass(frozen=True)
class TrackingResult:
    """Outcome of :func:`track_motion`.

    Attributes:
        fell: whether tracking failed (pelvis too far or too low) before the motion ended.
        fall_frame: the frame (at ``fps``) at which it failed, or None.
        tracked_seconds: time tracked before the failure (the whole duration if none) [s].
        duration: the motion's duration [s], ``(F - 1) / fps``.
        mpjpe_cm: (n,) per-frame global MPJPE [cm] of the simulation against the motion, frames 0..n-1.
        root_height_error_cm: (n,) simulated pelvis height minus the motion's [cm] (negative: sat lower).
        root_error_cm: (n,) distance of the simulated pelvis from the motion's [cm].
        target: the motion's own plausibility (``metrics.evaluate_plausibility`` kinematic scalars:
            ``floating_mean_cm``, ``penetration_mean_cm``, ...), reported beside the result so a
            floating target cannot pass as physically plausible; empty when not measured.
        qpos: (n, 70) simulated hinge ``qpos`` at those frames.
        residual_force: whether the residual force was on.
        residual_force_n: (n,) magnitude of the residual force [N] (zeros when off).
        body_weight_n: the humanoid's weight [N].
        fps: frame rate of the frames above (``FRAME_HZ``).
        rest_joints: (22, 3) the motion's skeleton.
        cpu_seconds: process CPU time of the run (all threads) [s].
        seed: the planner's seed.
        wall_seconds: wall-clock time of the run [s].
    """

    fell: bool
    fall_frame: int | None
    tracked_seconds: float
    duration: float
    mpjpe_cm: np.ndarray
    root_height_error_cm: np.ndarray
    root_error_cm: np.ndarray
    qpos: np.ndarray
    residual_force: bool
    residual_force_n: np.ndarray
    body_weight_n: float
    fps: float
    rest_joints: np.ndarray
    cpu_seconds: float
    seed: int
    target: dict = dataclasses.field(default_factory=dict)
    wall_seconds: float = float("nan")

    @property
    def _tracked(self) -> slice:
        return slice(0, self.fall_frame if self.fell else len(self.mpjpe_cm))

    @property
    def mean_mpjpe_cm(self) -> float:
        """Mean MPJPE [cm] over the tracked frames."""
        return float(self.mpjpe_cm[self._tracked].mean()) if len(self.mpjpe_cm[self._tracked]) else float("nan")

    @property
    def residual_force_bw(self) -> float:
        """Mean residual force over the tracked frames in body weights (0 when off)."""
        if not self.residual_force or not len(self.residual_force_n[self._tracked]):
            return 0.0
        return float(self.residual_force_n[self._tracked].mean() / self.body_weight_n)

    @property
    def root_height_within_fraction(self) -> float:
        """Share of the tracked frames whose simulated pelvis height is within ``SUCCESS_ROOT_HEIGHT_CM``
        of the motion's."""
        errors = np.abs(self.root_height_error_cm[self._tracked])
        return float((errors <= SUCCESS_ROOT_HEIGHT_CM).mean()) if len(errors) else 0.0

    @property
    def success(self) -> bool:
        """Whether the motion was followed physically (the ``SUCCESS_*`` constants): tracked to the end,
        MPJPE (root included) at most ``SUCCESS_MPJPE_CM``, the pelvis height within
        ``SUCCESS_ROOT_HEIGHT_CM`` on ``SUCCESS_ROOT_HEIGHT_SHARE`` of the frames, and no residual force.
        A target that floats is not followed by a humanoid standing on the floor: it fails here."""
        return (not self.fell and self.mean_mpjpe_cm <= SUCCESS_MPJPE_CM and not self.residual_force
                and self.root_height_within_fraction >= SUCCESS_ROOT_HEIGHT_SHARE)

    def simulated_motion(self) -> Motion:
        """The simulated humanoid's motion (frames 0..n-1 at ``fps``), e.g. to render against the target."""
        return qpos_to_motion(self.qpos, self.rest_joints, self.fps, "tracking simulation")

    def trackability(self) -> dict[str, float]:
        """The flat row ``avatarposer eval --physics --track`` adds per clip (means over clips are rates):
        ``track_success`` (1.0 or 0.0, :attr:`success`), ``track_fell`` (1.0 or 0.0), ``track_seconds``
        (tracked time [s]), ``track_fall_seconds`` (time to the fall [s], NaN without one, so its mean
        over clips is the mean time to a fall of those that fell), ``track_duration_seconds``,
        ``track_mpjpe_cm`` (mean MPJPE to the tracked motion over the tracked frames),
        ``track_root_height_share`` (:attr:`root_height_within_fraction`, the success rule's pelvis-height
        share) and ``track_cpu_seconds_per_second`` (CPU seconds per simulated second)."""
        simulated = max(self.tracked_seconds, 1.0 / self.fps)
        return {"track_success": float(self.success), "track_fell": float(self.fell),
                "track_seconds": float(self.tracked_seconds),
                "track_fall_seconds": float(self.tracked_seconds) if self.fell else float("nan"),
                "track_duration_seconds": float(self.duration), "track_mpjpe_cm": self.mean_mpjpe_cm,
                "track_root_height_share": self.root_height_within_fraction,
                "track_cpu_seconds_per_second": float(self.cpu_seconds / simulated)}

    def report(self) -> dict:
        """The JSON report: ``duration_seconds``, ``tracked_seconds``, ``fell``, ``mpjpe_cm``,
        ``residual_force_bw``, ``cpu_seconds``, plus ``cpu_seconds_per_simulated_second``,
        ``wall_seconds_per_simulated_second`` and ``seed``."""
        simulated = max(self.tracked_seconds, 1.0 / self.fps)
        tracked = self._tracked
        return {"duration_seconds": float(self.duration), "tracked_seconds": float(self.tracked_seconds),
                "fell": bool(self.fell), "mpjpe_cm": self.mean_mpjpe_cm, "residual_force_bw": self.residual_force_bw,
                "success": bool(self.success),
                "root_error_cm": float(self.root_error_cm[tracked].mean()) if len(self.root_error_cm) else None,
                "root_height_error_cm": (float(self.root_height_error_cm[tracked].mean())
                                         if len(self.root_height_error_cm) else None),
                "root_height_within_2cm_share": self.root_height_within_fraction,
                "target": dict(self.target),
                "cpu_seconds": float(self.cpu_seconds),
                "cpu_seconds_per_simulated_second": float(self.cpu_seconds / simulated),
                "wall_seconds": float(self.wall_seconds),
                "wall_seconds_per_simulated_second": float(self.wall_seconds / simulated), "seed": int(self.seed)}

    def summary(self) -> str:
        """One line for people."""
        status = (f"fell at frame {self.fall_frame} ({self.tracked_seconds:.2f} s of {self.duration:.2f} s)"
                  if self.fell else f"tracked all {self.duration:.2f} s")
        extra = f", mean residual force {self.residual_force_bw:.2f} body weights" if self.residual_force else ""
        target = (f"; the target floats {self.target['floating_mean_cm']:.1f} cm and penetrates "
                  f"{self.target['penetration_mean_cm']:.1f} cm" if "floating_mean_cm" in self.target else "")
        return (f"tracking ({'with' if self.residual_force else 'no'} residual force): {status}, "
                f"MPJPE mean {self.mean_mpjpe_cm:.1f} cm, max {self.mpjpe_cm.max():.1f} cm{extra}, pelvis height "
                f"within {SUCCESS_ROOT_HEIGHT_CM:g} cm on {100 * self.root_height_within_fraction:.0f} % of frames: "
                f"{'success' if self.success else 'not a success'}{target}, {self.cpu_seconds:.0f} CPU s")


def _target_plausibility(motion: Motion) -> dict:
    """The target's own floating, penetration and skating (``metrics.evaluate_plausibility``, kinematic)."""
    from .metrics import evaluate_plausibility

    scalars = evaluate_plausibility(motion, dynamics=False, curves=False).scalars
    return {k: float(scalars[k]) for k in ("floating_mean_cm", "floating_ratio", "penetration_mean_cm",
                                           "foot_skate_speed_cm_s") if k in scalars}


def build_plant(motion: Motion, config: TrackingConfig, residual_force: bool) -> mujoco.MjModel:
    """The hinge humanoid of ``motion``'s skeleton with the servos, sensors (and weld) of the tracker.

    Sensors: ``framepos`` of the 22 joint bodies (SMPL order), then ``framequat`` of the pelvis.
    The body geoms collide with the floor only (no self-collision), with ``CONTACT_SOLREF``, elliptic
    friction cones and ``CONTACT_IMPRATIO``.
    """
    spec = mjcf.build_humanoid(motion.skeleton, joint_type="hinge", actuators=True,
                               gains=mjcf.humanoid.ActuatorGains(force_limit=config.torque_limit))
    for name in JOINT_NAMES:
        spec.add_sensor(name=f"{name}_pos", type=mujoco.mjtSensor.mjSENS_FRAMEPOS, objtype=mujoco.mjtObj.mjOBJ_XBODY,
                        objname=name)
    spec.add_sensor(name="pelvis_quat", type=mujoco.mjtSensor.mjSENS_FRAMEQUAT, objtype=mujoco.mjtObj.mjOBJ_XBODY,
                    objname=JOINT_NAMES[0])
    if residual_force:
        spec.worldbody.add_body(name=_ROOT_TARGET, mocap=True, pos=motion.skeleton.offsets[0])
        weld = spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                                 name1=_ROOT_TARGET, name2=JOINT_NAMES[0])
        weld.data[:] = [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0]  # anchor, relative pose (identity), torque scale
        weld.solref = [1.0 / (2 * np.pi * config.root_frequency_hz), 1.0]
    model = spec.compile()
    # Body geoms touch the floor only: mocap limbs pass through the humanoid's capsules (arms through the
    # torso, knee past knee) and those contacts trip it. Floor: contype 1, conaffinity 2; bodies the reverse.
    floor = model.geom(mjcf.FLOOR_GEOM).id
    model.geom_contype[:], model.geom_conaffinity[:] = 2, 1
    model.geom_contype[floor], model.geom_conaffinity[floor] = 1, 2
    model.geom_solref[:] = CONTACT_SOLREF
    model.opt.cone, model.opt.impratio = CONTACT_CONE, CONTACT_IMPRATIO
    mass = float(model.body_subtreemass[1])
    for a in range(model.nu):
        joint = model.actuator(a).name[:-2]
        kp = JOINT_KP[joint] * config.gain_scale * mass / mjcf.humanoid.DEFAULT_MASS_KG
        model.actuator_gainprm[a, 0] = kp
        model.actuator_biasprm[a, 1:3] = -kp, 0.0
        # The servo's damping is the hinge's, never clamped by the torque limit (mjcf.ActuatorGains).
        model.dof_damping[model.jnt_dofadr[model.actuator_trnid[a, 0]]] = (mjcf.humanoid.JOINT_DAMPING
                                                                            + config.kd_ratio * kp)
    return model


@dataclasses.dataclass(frozen=True)
class _ReferenceBlock:
    """Targets of frames ``frame0:frame0 + len(joints)`` and physics steps ``step0:step0 + len(ctrl)``, indexed
    from there (beyond the motion's end they hold its last frame). Tracking may use it for frames up to ``stop``.

    Attributes:
        qpos: (n, 70) hinge ``qpos`` of frames ``frame0:frame0 + n`` (within the motion).
        qvel: (n, 69) their forward-difference velocities.
        joints: (m, 22, 3) world joint positions [m] (the cost and the fall check).
        root_quat: (m, 4) pelvis orientation (wxyz).
        ctrl: (s, nu) servo targets per physics step, actuator order.
        step_qvel: (s, nu) hinge velocities per physics step [rad/s] (velocity feed-forward, clipped).
        mocap: (s, 7) pelvis position and orientation per physics step (the residual force's target).
    """

    frame0: int
    step0: int
    stop: int
    qpos: np.ndarray
    qvel: np.ndarray
    joints: np.ndarray
    root_quat: np.ndarray
    ctrl: np.ndarray
    step_qvel: np.ndarray
    mocap: np.ndarray


class _Reference:
    """The motion's targets on the plant: per physics step (servo targets) and per frame (cost, fall check).

    :meth:`block` computes them for ``chunk_frames`` frames at a time as tracking advances, so nothing
    proportional to the motion's length is allocated. Out-of-range hinge angles are refitted
    (:func:`fit_hinge_angles`) in frame order, each chunk continuing from the last, so every block
    holds what one whole-motion computation would; each block reads ``_HALO`` frames either side for
    its velocities and support torques.
    """

    _HALO = 6  # frames: forward differences (1), and support_torques' inverse dynamics (1) and Gaussian (4)

    def __init__(self, motion: Motion, model: mujoco.MjModel, kd_ratio: float, pad_steps: int,
                 torque_feedforward: bool = False, chunk_frames: int = CHUNK_FRAMES):
        dt = model.opt.timestep
        self.steps_per_frame = int(round(1.0 / (FRAME_HZ * dt)))
        if abs(self.steps_per_frame * dt * FRAME_HZ - 1) > 1e-6:
            raise AvatarPoserError(f"the plant's timestep {dt} s must divide 1/{FRAME_HZ:g} s into whole steps")
        if chunk_frames < 1:
            raise AvatarPoserError(f"chunk_frames must be at least 1, got {chunk_frames}")
        self.motion, self.model, self.kd_ratio = motion, model, kd_ratio
        self.num_frames = motion.num_frames
        self.chunk_frames = int(chunk_frames)
        self.lookahead = pad_steps // self.steps_per_frame + 2  # frames a block holds past its last tracked frame
        self.torque_feedforward = torque_feedforward and self.num_frames > 2
        self._lo, self._hi = model.jnt_range[1:, 0].reshape(-1, 3), model.jnt_range[1:, 1].reshape(-1, 3)
        self._hinge = model.jnt_qposadr[model.actuator_trnid[:, 0]] - 7  # actuator a drives qpos 7 + hinge[a]
        self._kp = np.empty(model.nu)
        self._kp[self._hinge] = model.actuator_gainprm[:, 0]
        self._refit = np.zeros(len(self._lo), bool)  # joints (hinge triples) whose angles leave their ranges
        for chunk in chunks(self.num_frames, self.chunk_frames):
            angles = self._euler(chunk.start, chunk.stop)
            self._refit |= ((angles < self._lo) | (angles > self._hi)).any((0, 2))
        self._fitted = np.empty((0, model.nq))  # hinge qpos of frames _fit_start:_fit_start + len(_fitted)
        self._fit_start = 0
        self._last_angles = None  # (joints, 3) fitted angles of frame _fit_start + len(_fitted) - 1

    def _euler(self, start: int, stop: int, qpos: np.ndarray | None = None) -> np.ndarray:
        """(n, 21, 3) the motion's joint rotations of frames ``start:stop`` as intrinsic XYZ Euler angles [rad]."""
        m = self.motion
        qpos = poses_to_qpos(m.poses[start:stop], m.trans[start:stop], m.rest_joints, "hinge") if qpos is None else qpos
        return qpos[:, 7:].reshape(len(qpos), -1, 3)

    def _hinge_qpos(self, start: int, stop: int) -> np.ndarray:
        """(stop - start, 70) hinge ``qpos`` of frames ``start:stop``, out-of-range joints refitted (in frame order)."""
        if start < self._fit_start:  # behind the fitted frames: fit again from the first frame
            self._fitted, self._fit_start, self._last_angles = np.empty((0, self.model.nq)), 0, None
        while self._fit_start + len(self._fitted) < stop:
            a = self._fit_start + len(self._fitted)
            b = min(a + self.chunk_frames, self.num_frames)
            m = self.motion
            qpos = poses_to_qpos(m.poses[a:b], m.trans[a:b], m.rest_joints, "hinge")
            for k in np.flatnonzero(self._refit):
                cols = slice(7 + 3 * k, 10 + 3 * k)
                qpos[:, cols] = fit_hinge_angles(Rotation.from_euler("XYZ", qpos[:, cols]), self._lo[k], self._hi[k],
                                                 previous=None if self._last_angles is None else self._last_angles[k])
            self._last_angles = self._euler(a, b, qpos)[-1].copy()
            keep = max(0, min(start, a) - self._fit_start)  # frames before ``start`` are no longer needed
            self._fitted = np.concatenate([self._fitted[keep:], qpos])
            self._fit_start += keep
        return self._fitted[start - self._fit_start:stop - self._fit_start]

    def block(self, frame: int) -> _ReferenceBlock:
        """The targets for tracking frames ``frame`` to ``frame + chunk_frames`` (see :class:`_ReferenceBlock`)."""
        n, spf = self.num_frames, self.steps_per_frame
        end = min(frame + self.chunk_frames, n) + self.lookahead  # the block's frames: frame:end
        first, last = max(0, frame - self._HALO), min(n, end + 1 + self._HALO)  # frames read: first:last
        qpos = self._hinge_qpos(first, last)
        qvel = qpos_velocity(self.model, qpos, 1.0 / FRAME_HZ)
        # Servo targets per step s (time s * dt): reference angle, linear between frames, plus velocity feed-forward.
        steps = np.arange(frame * spf, end * spf)
        f = np.minimum(steps / spf, n - 1)
        i0 = np.minimum(f.astype(int), n - 2)
        w = (f - i0)[:, None]
        i1 = np.minimum(i0 + 1, n - 1)
        q = qpos[i0 - first, 7:] * (1 - w) + qpos[i1 - first, 7:] * w
        if self.torque_feedforward:
            offset = np.clip(support_torques(self.model, qpos, FRAME_HZ) / self._kp, -MAX_TORQUE_OFFSET_RAD,
                             MAX_TORQUE_OFFSET_RAD)
            q = q + offset[i0 - first] * (1 - w) + offset[i1 - first] * w
        v = np.clip(qvel[np.minimum(i0, n - 1) - first, 6:], -MAX_FEEDFORWARD_RAD_S, MAX_FEEDFORWARD_RAD_S)
        ctrl = (q + self.kd_ratio * v)[:, self._hinge]  # (steps, nu) in actuator order
        mocap = qpos[np.minimum(steps // spf, n - 1) - first, :7]
        shown = slice(frame, min(end, n))
        m = self.motion
        joints, rots = m.slice(shown.start, shown.stop).forward_kinematics()
        held = np.minimum(np.arange(frame, end), n - 1) - frame  # frames past the end hold the last one
        quat = Rotation.from_matrix(rots[:, 0]).as_quat(scalar_first=True)
        own = slice(frame - first, shown.stop - first)
        return _ReferenceBlock(frame, frame * spf, frame + self.chunk_frames, qpos[own].copy(), qvel[own].copy(),
                               joints[held], quat[held], ctrl, v, mocap)


def support_torques(model: mujoco.MjModel, qpos: np.ndarray, fps: float) -> np.ndarray:
    """(T, nv - 6) joint torques [N m] that (T, nq) hinge ``qpos`` at ``fps`` needs with the ground holding it up.

    :func:`sim_eval.metrics.inverse_dynamics` gives the torques with the root wrench supplied from
    nowhere. The ground supplies the root's force instead, through the reference's feet: the foot
    geoms whose lowest points are under ``Thresholds.support_height`` (the metrics' own), the force
    split between the two feet in inverse proportion to their horizontal distance from the centre
    of mass (and evenly between a foot's heel and toe). Each share ``f`` at point ``p`` is taken off
    the torques, ``tau -= J_p^T f``, so the stance leg pushes the body up while the swing leg and upper body only carry themselves.
    In flight nothing is taken off. Smoothed over time (Gaussian, 1 frame) against capture noise.
    """
    support_height = Thresholds().support_height
    qfrc = inverse_dynamics(model, qpos, fps)
    qfrc[0], qfrc[-1] = qfrc[1], qfrc[-2]
    data = mujoco.MjData(model)
    feet = np.array([model.geom(name).id for name in mjcf.humanoid.FOOT_GEOMS])
    side = np.array([name.startswith("right") for name in mjcf.humanoid.FOOT_GEOMS], dtype=int)  # 0 left, 1 right
    jacp = np.zeros((3, model.nv))
    tau = qfrc.copy()
    for t in range(len(qpos)):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        low = geom_lowest_points(model, data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3), feet)
        down = low[:, 2] < support_height
        if not down.any():
            continue
        com = data.subtree_com[1]
        sides = np.unique(side[down])
        dist = np.array([np.linalg.norm(low[down & (side == k), :2].mean(0) - com[:2]) for k in sides])
        inverse = 1.0 / np.maximum(dist, 1e-3)
        share = inverse / inverse.sum()
        force = qfrc[t, :3].copy()
        force[2] = max(force[2], 0.0)
        for k, w in zip(sides, share):
            points = np.flatnonzero(down & (side == k))
            for g in points:
                mujoco.mj_jac(model, data, jacp, None, low[g], model.geom_bodyid[feet[g]])
                tau[t] -= jacp.T @ (force * w / len(points))
    return gaussian_filter1d(tau[:, 6:], 1.0, axis=0)


def fit_hinge_angles(rotations: Rotation, lo: np.ndarray, hi: np.ndarray, iterations: int = 20,
                     previous: np.ndarray | None = None) -> np.ndarray:
    """(T, 3) intrinsic XYZ Euler angles [rad] within ``lo``..``hi`` (3,) close to (T,) ``rotations``, continuous.

    The hinge triples cannot reach every rotation (an elbow bent near 90 deg about y is near gimbal
    lock: x and z alone are out of range while the rotation is fine). Starts from whichever of the
    two Euler solutions lies nearer the box, clipped, then runs projected Gauss-Newton on the
    rotation-vector residual ``log(R(angles)^-1 R)``. A frame that jumps more than ``_HINGE_JUMP_RAD``
    from the one before is refitted from that one and keeps the continuous solution unless it fits
    ``_HINGE_JUMP_TOLERANCE_RAD`` worse. ``previous`` (3,) is the fitted frame before ``rotations[0]``
    (fitting a long motion chunk by chunk gives the whole motion's fit); None at the motion's start.
    """
    a = rotations.as_euler("XYZ")
    b = (a + [np.pi, 0.0, np.pi]) * [1, -1, 1] + [0.0, np.pi, 0.0]
    b = (b + np.pi) % (2 * np.pi) - np.pi

    def outside(e):
        return (np.maximum(lo - e, 0) + np.maximum(e - hi, 0)).sum(-1)

    theta = np.clip(np.where((outside(b) < outside(a))[:, None], b, a), lo, hi)
    theta, residual = _fit_euler(rotations, theta, lo, hi, iterations)
    last = None if previous is None else np.asarray(previous, dtype=np.float64)
    for t in range(len(theta)):
        if last is not None and np.abs(theta[t] - last).max() > _HINGE_JUMP_RAD:
            cont, res = _fit_euler(rotations[t:t + 1], last[None].copy(), lo, hi, iterations)
            if res[0] < residual[t] + _HINGE_JUMP_TOLERANCE_RAD:
                theta[t], residual[t] = cont[0], res[0]
        last = theta[t]
    return theta


_HINGE_JUMP_RAD = 0.3  # [rad] a fitted angle change between frames above which the frame is refitted
_HINGE_JUMP_TOLERANCE_RAD = 0.2  # [rad] extra rotation error accepted for a continuous fit


def _fit_euler(rotations: Rotation, theta: np.ndarray, lo: np.ndarray, hi: np.ndarray, iterations: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Projected Gauss-Newton of (T, 3) XYZ angles ``theta`` towards ``rotations``; returns them, (T,) errors [rad]."""
    eps = 1e-6
    for _ in range(iterations):
        r = (Rotation.from_euler("XYZ", theta).inv() * rotations).as_rotvec()
        jac = np.stack([((Rotation.from_euler("XYZ", theta + eps * np.eye(3)[i]).inv() * rotations).as_rotvec() - r)
                        / eps for i in range(3)], -1)
        jtj = np.swapaxes(jac, 1, 2) @ jac + 1e-6 * np.eye(3)
        step = np.linalg.solve(jtj, -(np.swapaxes(jac, 1, 2) @ r[..., None]))[..., 0]
        theta = np.clip(theta + step, lo, hi)
    error = np.linalg.norm((Rotation.from_euler("XYZ", theta).inv() * rotations).as_rotvec(), axis=-1)
    return theta, error


def _smooth_abs(x: np.ndarray) -> np.ndarray:
    """Smooth-abs norm over the last axis: ``sqrt(|x|^2 + d^2) - d``."""
    return np.sqrt((x * x).sum(-1) + SMOOTH_ABS_M ** 2) - SMOOTH_ABS_M


def _rollout_costs(sensors: np.ndarray, states: np.ndarray, offsets: np.ndarray, ref: _ReferenceBlock, frame: int,
                   step: int, nq: int, stride: int) -> np.ndarray:
    """(N,) costs (module docstring) of rollouts started at ``frame`` (physics step ``step``), both counted
    within the reference block ``ref``.

    ``sensors`` (N, H, 70) and ``states`` (N, H, nstate) from :class:`sim_eval.mpc.BatchRollout`;
    ``offsets`` (N, H, nu) the planner's offsets. Costs are taken every ``stride`` steps (one frame).
    """
    n, h = sensors.shape[:2]
    j = np.arange(stride, h, stride)  # sensors[:, j] is the state at step + j: frame + j / stride
    k = frame + j // stride
    pos = sensors[:, j, :66].reshape(n, len(j), 22, 3)
    err = pos - ref.joints[k][None]
    mean = err.mean(2)
    w = COST_WEIGHTS
    cost = w["mean_position"] * _smooth_abs(mean)
    cost = cost + w["key_position"] * _smooth_abs(err[:, :, KEY_JOINTS] - mean[:, :, None]).sum(-1)
    dot = np.abs((sensors[:, j, 66:70] * ref.root_quat[k][None]).sum(-1))
    cost = cost + w["root_orientation"] * 2 * np.arccos(np.clip(dot, 0.0, 1.0))
    vel = np.diff(err, axis=1, prepend=err[:, :1]) * FRAME_HZ
    mean_vel = vel.mean(2)
    cost = cost + w["mean_velocity"] * _smooth_abs(mean_vel)
    cost = cost + w["key_velocity"] * _smooth_abs(vel[:, :, KEY_JOINTS] - mean_vel[:, :, None]).sum(-1)
    qvel = states[:, j - 1, 1 + nq + 6:]
    cost = cost + w["joint_velocity"] * ((qvel - ref.step_qvel[step + j][None]) ** 2).mean(-1)
    cost = cost + w["control"] * (offsets[:, j] ** 2).mean(-1)
    low = pos[:, :, 0, 2] < FALL_PENALTY_HEIGHT * ref.joints[k][None, :, 0, 2]
    cost = cost + w["fall"] * low
    return cost.mean(1)


def track_motion(motion: Motion, residual_force: bool = False, config: TrackingConfig = TrackingConfig(),
                 rollout=None, chunk_frames: int = CHUNK_FRAMES) -> TrackingResult:
    """Track ``motion`` with the MPPI controller; see the module docstring.

    Args:
        motion: the target motion (its skeleton gives the humanoid), at least 2 frames.
        residual_force: add the residual-force weld on the pelvis.
        config: servo gains, planner settings, seed and fall thresholds.
        rollout: a batched rollout ``(N, nstate) states, (N, H, nu') controls -> (states, sensordata)`` on the
            plant model (``sim_eval.mpc.BatchRollout`` on ``config.nthread`` threads if None; see
            :mod:`sim_eval.mpc` for an MJX one). ``nu'`` is 63, plus 7 mocap values with the residual force.
        chunk_frames: frames of targets computed at once (:class:`_Reference`); any value tracks the same.
    """
    cpu_start, wall_start = time.process_time(), time.perf_counter()
    check_motion(motion, chunk_frames=chunk_frames)
    if abs(motion.fps - FRAME_HZ) > 1e-9:
        motion = motion.resample(FRAME_HZ)
        check_motion(motion, chunk_frames=chunk_frames)
    mp = config.mppi
    model = build_plant(motion, config, residual_force)
    dt = model.opt.timestep
    horizon = int(round(mp.horizon / dt))
    replan = int(round(1.0 / (mp.replan_hz * dt)))
    ref = _Reference(motion, model, config.kd_ratio, horizon + replan, config.torque_feedforward, chunk_frames)
    stride = ref.steps_per_frame
    if replan % stride:
        raise AvatarPoserError(f"replan_hz {mp.replan_hz:g} must divide {FRAME_HZ:g} Hz into whole frames")
    block = ref.block(0)  # targets are computed block by block as the tracking advances
    data = mujoco.MjData(model)
    data.qpos[:] = block.qpos[0]
    data.qvel[:] = block.qvel[0]
    if residual_force:
        data.mocap_pos[0], data.mocap_quat[0] = block.mocap[0, :3], block.mocap[0, 3:]
    mujoco.mj_forward(model, data)
    noise = np.array([NOISE_SCALE[model.actuator(a).name[:-2]] for a in range(model.nu)])
    planner = MPPIPlanner(mp, model.nu, noise, np.random.default_rng(config.seed))
    spec = mujoco.mjtState.mjSTATE_CTRL
    if residual_force:
        spec |= mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT
    own = rollout is None
    rollout = BatchRollout(model, config.nthread, spec) if own else rollout
    weld_rows = None
    bodies = list(mjcf.JOINT_BODIES)
    state = np.empty(mujoco.mj_stateSize(model, STATE_SPEC))
    step_times = np.arange(horizon) * dt
    mpjpe, qpos, residual, fall_frame, root_height, root_error = [], [], [], None, [], []
    weight = mjcf.body_weight(model)
    try:
        for frame in range(ref.num_frames):
            if frame >= block.stop:
                block = ref.block(frame)
            at, step = frame - block.frame0, frame * stride  # ``at``, ``now``: the frame and step within the block
            now = step - block.step0
            joints = data.xpos[bodies]
            mpjpe.append(100 * np.linalg.norm(joints - block.joints[at], axis=1).mean())
            root_height.append(100 * (joints[0, 2] - block.joints[at, 0, 2]))
            root_error.append(100 * np.linalg.norm(joints[0] - block.joints[at, 0]))
            qpos.append(data.qpos.copy())
            if residual_force:
                weld_rows = np.flatnonzero(data.efc_type[:data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
                residual.append(float(np.linalg.norm(data.efc_force[weld_rows[:3]])) if len(weld_rows) else 0.0)
            else:
                residual.append(0.0)
            target_pelvis = block.joints[at, 0]
            if (np.linalg.norm(joints[0] - target_pelvis) > config.fall_pelvis_distance
                    or joints[0, 2] < config.fall_height_ratio * target_pelvis[2]):
                fall_frame = frame
                break
            if frame == ref.num_frames - 1:
                break
            if step % replan == 0:
                if step:
                    planner.shift(replan * dt)
                mujoco.mj_getState(model, data, state, STATE_SPEC)
                for _ in range(mp.iterations):
                    samples = planner.samples()
                    offsets = interpolate_knots(samples, planner.times, step_times)
                    controls = block.ctrl[now + 1:now + 1 + horizon][None] + offsets
                    if residual_force:
                        mocap = np.broadcast_to(block.mocap[now + 1:now + 1 + horizon], (len(samples), horizon, 7))
                        controls = np.concatenate([controls, mocap], -1)
                    states, sensors = rollout(np.repeat(state[None], len(samples), 0), controls,
                                              np.repeat(data.qacc_warmstart[None], len(samples), 0))
                    costs = _rollout_costs(sensors, states, offsets, block, at, now, model.nq, stride)
                    planner.update(samples, costs)
                plan_start = step
            u = planner.offsets((step - plan_start + np.arange(stride)) * dt)
            for s in range(stride):
                data.ctrl[:] = block.ctrl[now + s + 1] + u[s]
                if residual_force:
                    data.mocap_pos[0], data.mocap_quat[0] = block.mocap[now + s + 1, :3], block.mocap[now + s + 1, 3:]
                mujoco.mj_step(model, data)
    finally:
        if own:
            rollout.close()
    fell = fall_frame is not None
    return TrackingResult(
        fell=fell, fall_frame=fall_frame, tracked_seconds=(fall_frame if fell else ref.num_frames - 1) / FRAME_HZ,
        duration=(ref.num_frames - 1) / FRAME_HZ, mpjpe_cm=np.array(mpjpe), root_height_error_cm=np.array(root_height),
        root_error_cm=np.array(root_error), qpos=np.array(qpos), target=_target_plausibility(motion),
        residual_force=residual_force, residual_force_n=np.array(residual), body_weight_n=weight, fps=FRAME_HZ,
        rest_joints=motion.rest_joints.copy(), cpu_seconds=time.process_time() - cpu_start, seed=config.seed,
        wall_seconds=time.perf_counter() - wall_start)


def trackability(motion: Motion, config: TrackingConfig = TrackingConfig()) -> dict[str, float]:
    """:meth:`TrackingResult.trackability` of ``motion`` tracked with ``config``, no residual force: the
    columns ``avatarposer eval --physics --track`` adds for each predicted clip and its ground truth."""
    return track_motion(motion, config=config).trackability()


def stitch_motions(motions, blend_seconds: float = 0.5, search_seconds: float = 1.0) -> Motion:
    """One motion playing ``motions`` in sequence, each next clip aligned to the previous one and cross-faded.

    The seam is a motion-graph transition (Kovar et al., SIGGRAPH 2002): within the last
    ``search_seconds`` of the clip so far and the first ``search_seconds`` of the next one, the cut
    frames are the pair whose poses match best over the blend (:func:`_transition`): the same gait
    phase, so the cross-fade does not drag a foot between two stances. 0 cuts at the ends.
    Each next clip (resampled to the first clip's fps) is turned about the
    vertical (world z) and moved horizontally onto the clip so far by the
    point-cloud alignment of the overlapping frames (:func:`_planar_alignment`,
    planted feet weighted, so the stance foot stays put through the cross-fade);
    its heights are kept. Without overlap (``blend_seconds=0``) its first frame
    takes the pelvis heading (:func:`avatarposer.geometry.heading.facing_rotations_np`) and
    horizontal position of the previous clip's last frame. The overlapping
    ``round(blend_seconds * fps)`` frames are cross-faded with weights rising
    linearly from the previous clip to the next (positions linear, joint and root
    rotations by slerp). The result has the first clip's skeleton and fps, and, with
    ``search_seconds=0``, ``sum(F_i) - (len(motions) - 1) * blend`` frames (each seam's search
    trims up to ``round(search_seconds * fps)`` frames from either side).

    Raises ValueError for fewer than one motion, different skeletons, a
    negative blend or clips no longer than the blend.
    """
    motions = list(motions)
    if not motions:
        raise AvatarPoserError("stitch_motions needs at least one motion")
    if not blend_seconds >= 0:
        raise AvatarPoserError(f"blend_seconds must be >= 0, got {blend_seconds}")
    if not search_seconds >= 0:
        raise AvatarPoserError(f"search_seconds must be >= 0, got {search_seconds}")
    out = motions[0]
    n = int(round(blend_seconds * out.fps))
    for k, nxt in enumerate(motions[1:], 1):
        if not np.allclose(nxt.rest_joints, out.rest_joints, atol=1e-6):
            raise AvatarPoserError(f"motion {k} ({nxt.source or 'unnamed'}) has another skeleton than motion 0; "
                                   "stitched clips must share rest_joints")
        if abs(nxt.fps - out.fps) > 1e-9:
            nxt = nxt.resample(out.fps)
        if min(out.num_frames, nxt.num_frames) <= n:
            raise AvatarPoserError(f"clips must be longer than the {n}-frame blend; motion {k} has {nxt.num_frames} "
                                   f"frames, the stitch so far {out.num_frames}")
        cut, begin = _transition(out, nxt, n, int(round(search_seconds * out.fps)))
        out, nxt = out.slice(0, cut + n), nxt.slice(begin, nxt.num_frames)
        start = out.num_frames - n
        root_b = Rotation.from_rotvec(nxt.poses[:, 0])
        if n:
            turn, shift = _planar_alignment(out.slice(start, out.num_frames), nxt.slice(0, n))
        else:  # no overlap: the pelvis heading and position of the last frame
            root_a = Rotation.from_rotvec(out.poses[start - 1, 0]).as_matrix()
            turn = facing_rotations_np(root_a[None])[0] @ facing_rotations_np(root_b[:1].as_matrix())[0].T
            shift = out.trans[start - 1, :2] + out.rest_joints[0, :2] - turn[:2, :2] @ (nxt.trans[0, :2]
                                                                                         + nxt.rest_joints[0, :2])
        pelvis_b = nxt.trans + nxt.rest_joints[0]
        pelvis = pelvis_b @ turn.T
        pelvis[:, :2] += shift
        pelvis[:, 2] = pelvis_b[:, 2]
        poses = nxt.poses.copy()
        poses[:, 0] = (Rotation.from_matrix(turn) * root_b).as_rotvec()
        trans = pelvis - nxt.rest_joints[0]
        if n:
            w = np.arange(1, n + 1) / (n + 1)
            trans[:n] = out.trans[start:] * (1 - w[:, None]) + trans[:n] * w[:, None]
            ra = Rotation.from_rotvec(out.poses[start:].reshape(-1, 3))
            rb = Rotation.from_rotvec(poses[:n].reshape(-1, 3))
            poses[:n] = slerp(ra, rb, np.repeat(w, poses.shape[1])).as_rotvec().reshape(n, -1, 3)
        out = Motion(np.concatenate([out.poses[:start], poses]), np.concatenate([out.trans[:start], trans]),
                     out.rest_joints.copy(), out.fps, f"{out.source} + {nxt.source}")
    return out


def _planar_alignment(a: Motion, b: Motion) -> tuple[np.ndarray, np.ndarray]:
    """The turn about world z and horizontal shift that best lay ``b``'s frames onto ``a``'s.

    ``a`` and ``b`` are the overlapping frames of a seam, frame for frame. Kovar et al.'s
    point-cloud alignment (weighted 2D Procrustes) of their joints, each joint weighted 1 and a
    foot joint (ankles, toes) that is planted in both clips ``_PLANTED_FOOT_WEIGHT`` more, so the
    stance foot stays put through the cross-fade. Planted: by ``SEAM_CONTACT_RULE``, the height
    measured from the joint's own lowest height over the overlap, the speed horizontal.
    Returns ((3, 3) rotation about z, (2,) shift [m]): ``b``'s point ``p`` goes to ``turn p + shift``.
    """
    ja, _ = a.forward_kinematics()
    jb, _ = b.forward_kinematics()
    weights = np.ones(ja.shape[:2])
    planted = np.ones((len(ja), len(FOOT_JOINTS)), bool)
    for j in (ja, jb):
        feet = j[:, list(FOOT_JOINTS)]
        speed = SEAM_CONTACT_RULE.speed(np.gradient(feet, axis=0)) * a.fps if len(j) > 1 else 0.0
        planted &= SEAM_CONTACT_RULE.plants(feet[..., 2] - feet[..., 2].min(0), speed)
    weights[:, list(FOOT_JOINTS)] += _PLANTED_FOOT_WEIGHT * planted
    w = weights.ravel() / weights.sum()
    pa, pb = ja[..., :2].reshape(-1, 2), jb[..., :2].reshape(-1, 2)
    ca, cb = w @ pa, w @ pb
    da, db = pa - ca, pb - cb
    angle = np.arctan2(w @ (db[:, 0] * da[:, 1] - db[:, 1] * da[:, 0]), w @ (db * da).sum(1))
    turn = Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()
    return turn, ca - turn[:2, :2] @ cb


# Planted foot joints of a seam (ankles, toes of clean captures): within 3 cm of the joint's own lowest
# height over the overlap (joints, not soles: no floor height to compare with) and slower than 0.3 m/s
# horizontally. No hysteresis and no minimum: a weight per frame, not a stance to hold.
SEAM_CONTACT_RULE = ContactRule(plant_height=0.03, plant_speed=0.3, release_height=0.03, release_speed=0.3)
_PLANTED_FOOT_WEIGHT = 20.0  # extra weight of a planted foot joint in the seam's alignment


def _pose_features(motion: Motion) -> np.ndarray:
    """(F, 22, 3) joints relative to the pelvis in the pelvis's heading frame, plus the pelvis height [m]."""
    joints, rots = motion.forward_kinematics()
    yaw = facing_rotations_np(rots[:, 0])  # (F, 3, 3)
    rel = np.einsum("fji,fkj->fki", yaw, joints - joints[:, :1])
    rel[:, 0, 2] = joints[:, 0, 2]
    return rel


def _transition(a: Motion, b: Motion, n: int, search: int) -> tuple[int, int]:
    """Frames ``(cut, begin)``: ``a`` blends into ``b`` over ``a[cut:cut + n]`` and ``b[begin:begin + n]``.

    Minimises the summed squared joint distance (:func:`_pose_features`) at the blend's first,
    middle and last frame over ``cut`` in the last ``search`` frames before ``a.num_frames - n`` and
    ``begin`` in the first ``search`` frames of ``b`` (keeping ``b`` longer than the blend); ties go to
    the longest result.
    """
    last = a.num_frames - n
    cuts = np.arange(max(0 if n else 1, last - search), last + 1)
    begins = np.arange(0, max(1, min(search + 1, b.num_frames - n)))
    if len(cuts) == 1 and len(begins) == 1:
        return int(cuts[0]), int(begins[0])
    fa, fb = _pose_features(a), _pose_features(b)
    cost = np.zeros((len(cuts), len(begins)))
    for k in sorted({0, n // 2, max(n - 1, 0)}):
        # Without a blend (n = 0) a's last kept frame, cut - 1, meets b's first, begin.
        da = fa[cuts + k if n else cuts - 1].reshape(len(cuts), -1)
        db = fb[begins + k].reshape(len(begins), -1)
        cost += ((da[:, None] - db[None]) ** 2).sum(-1)
    cost += 1e-9 * ((last - cuts)[:, None] + begins[None])  # ties: keep the most frames
    i, j = np.unravel_index(np.argmin(cost), cost.shape)
    return int(cuts[i]), int(begins[j])
