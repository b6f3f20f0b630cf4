"""Training-time augmentation of motion windows: more bodies, speeds, sides and devices than the capture had.

Every function works on a batch of B windows of F frames, in torch, on the
tensors' own device:

* :func:`time_warp`: a random playback speed per window (``speed`` range) with
  a smooth sinusoidal modulation (``warp``), as fractional source frames;
  :func:`interpolate_windows` samples quaternions (nlerp between neighbouring
  60 fps frames) and translations there.
* :func:`mirror`: left-right mirroring across the body's and the world's x = 0
  planes, with the joint map swapped (``skeleton.MIRRORED_JOINTS``).
* :func:`rotate_heading`: a random rotation of the whole motion about world z.
* :func:`curve_path`: a steady turn added to a share of the windows (``turn``
  probability, up to ``turn_rate``): the body's heading turns at a constant yaw
  rate and its horizontal path bends with it, so straight walks become curved ones.
* :func:`scale_bodies`: overall scale (``scale`` range) times a per-segment
  factor (``1 +- segment``, shared by left and right); the pelvis path scales
  with the standing pelvis height so the feet stay on the floor.
* :func:`corrupt_trackers`: per-window device-offset errors and per-frame noise
  on the tracker positions and rotations, and tracker dropout (a tracker held
  at its last pose for a stretch of frames, as a headset does when it loses one).

The network sees tracker positions divided by an *estimated* body scale (the
true head-height ratio times a calibration error of ``scale_error``), as
inference divides by the calibrated ``body_scale``.
"""
from __future__ import annotations

import dataclasses
import math

import torch

from ..geometry.heading import yaw_matrix
from ..geometry.rotations import quaternion_to_matrix
from ..geometry.skeleton import FOOT_JOINTS, HEAD, MIRRORED_JOINTS, NUM_JOINTS, PARENTS

# Body segment of each joint's bone (the offset from its parent), shared by left and right.
_SEGMENT_OF_JOINT = (None, "hip", "hip", "spine", "thigh", "thigh", "spine", "shin", "shin", "spine", "foot", "foot",
                     "neck", "collar", "collar", "head", "shoulder", "shoulder", "upper_arm", "upper_arm",
                     "forearm", "forearm")
SEGMENTS = tuple(sorted({s for s in _SEGMENT_OF_JOINT if s}))
_MIRROR = torch.tensor([-1.0, 1.0, 1.0])


@dataclasses.dataclass(frozen=True)
class Augmentation:
    """Ranges of the training augmentation (see the module docstring); ``NONE`` switches everything off."""

    mirror: float = 0.5                 # probability of a mirrored window
    heading: bool = True                # random rotation about world z
    scale: tuple[float, float] = (0.85, 1.15)  # overall body scale
    segment: float = 0.08               # per-segment bone-length factor 1 +- segment
    speed: tuple[float, float] = (0.8, 1.25)   # playback speed
    warp: float = 0.15                  # amplitude of the smooth speed modulation within a window
    scale_error: float = 0.02           # std of the relative error of the estimated body scale
    offset_noise: float = 0.005         # [m] std of a constant per-window tracker position offset
    position_noise: float = 0.002       # [m] std of per-frame tracker position noise
    rotation_bias_deg: float = 2.0      # std of a constant per-window tracker rotation offset
    rotation_noise_deg: float = 0.5     # std of per-frame tracker rotation noise
    dropout: float = 0.05               # probability that a window holds one tracker for 5-30 frames
    turn: float = 0.3                   # probability of a window with an added steady turn (curve_path)
    turn_rate: float = 1.5              # [rad/s] largest added yaw rate

    def max_span(self, frames: int) -> int:
        """Source frames a window of ``frames`` output frames can cover at the highest speed."""
        return int(math.ceil((frames - 1) * self.speed[1] * (1 + self.warp))) + 2


NONE = Augmentation(mirror=0.0, heading=False, scale=(1.0, 1.0), segment=0.0, speed=(1.0, 1.0), warp=0.0,
                    scale_error=0.0, offset_noise=0.0, position_noise=0.0, rotation_bias_deg=0.0,
                    rotation_noise_deg=0.0, dropout=0.0, turn=0.0)


def _uniform(shape, low: float, high: float, generator: torch.Generator) -> torch.Tensor:
    return low + (high - low) * torch.rand(shape, generator=generator)


def time_warp(batch: int, frames: int, aug: Augmentation, generator: torch.Generator) -> torch.Tensor:
    """(B,F) fractional source-frame offsets from each window's first frame (0 at frame 0, increasing)."""
    log_lo, log_hi = math.log(aug.speed[0]), math.log(aug.speed[1])
    speed = torch.exp(_uniform((batch, 1), log_lo, log_hi, generator))
    phase = _uniform((batch, 1), 0.0, 2 * math.pi, generator)
    cycles = _uniform((batch, 1), 0.25, 1.5, generator)
    amplitude = _uniform((batch, 1), 0.0, aug.warp, generator)
    k = torch.arange(frames - 1, dtype=torch.float32)
    rate = speed * (1 + amplitude * torch.sin(phase + 2 * math.pi * cycles * k / max(frames - 1, 1)))
    return torch.cat([torch.zeros(batch, 1), rate.cumsum(1)], 1)


def interpolate_windows(quats: torch.Tensor, trans: torch.Tensor, first: torch.Tensor, offsets: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Local rotations (B,F,22,3,3) and trans (B,F,3) at rows ``first + offsets``.

    Args:
        quats: (N,22,4) wxyz local rotations, sign-continuous along each clip; trans: (N,3) [m].
        first: (B,) int64 first row of each window; offsets: (B,F) fractional rows (nlerp / lerp).
    """
    base = offsets.floor()
    w = (offsets - base)[..., None]
    rows = first[:, None] + base.long()
    q = (1 - w[..., None]) * quats[rows] + w[..., None] * quats[rows + 1]
    t = (1 - w) * trans[rows] + w * trans[rows + 1]
    return quaternion_to_matrix(q), t


def mirror(local: torch.Tensor, trans: torch.Tensor, rest: torch.Tensor, flags: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mirror the windows where ``flags`` (B,) is True across x = 0 (body and world).

    Rotations ``R -> M R M`` with ``M = diag(-1, 1, 1)`` and the joint map swapped; rest joints
    ``M rest[swap]``; ``trans -> M trans``. Shapes: local (B,F,22,3,3), trans (B,F,3), rest (B,22,3).
    """
    m = _MIRROR.to(local.device, local.dtype)
    swap = list(MIRRORED_JOINTS)
    mirrored_local = local[:, :, swap] * m[:, None] * m[None, :]  # M R M elementwise: R_ij m_i m_j
    f = flags[:, None, None, None, None]
    local = torch.where(f, mirrored_local, local)
    trans = torch.where(flags[:, None, None], trans * m, trans)
    rest = torch.where(flags[:, None, None], rest[:, swap] * m, rest)
    return local, trans, rest


def rotate_heading(local: torch.Tensor, trans: torch.Tensor, rest: torch.Tensor, angle: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotate whole windows by ``angle`` (B,) [rad] about world z (through the world origin)."""
    rz = yaw_matrix(angle[:, None]).to(local.dtype)  # (B,1,3,3)
    local = local.clone()
    local[:, :, 0] = rz @ local[:, :, 0]
    pelvis = trans + rest[:, None, 0]
    trans = (rz @ pelvis[..., None])[..., 0] - rest[:, None, 0]
    return local, trans


def curve_path(local: torch.Tensor, trans: torch.Tensor, rest: torch.Tensor, yaw_rate: torch.Tensor, fps: float
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Add a steady turn of ``yaw_rate`` (B,) [rad/s] to windows (B,F,...): the root turns by
    ``yaw_rate * t`` about world z and each frame's horizontal pelvis step is turned with it."""
    frames = local.shape[1]
    yaw = yaw_rate[:, None] * torch.arange(frames, dtype=local.dtype) / fps  # (B,F)
    rz = yaw_matrix(yaw).to(local.dtype)
    local = local.clone()
    local[:, :, 0] = rz @ local[:, :, 0]
    pelvis = trans + rest[:, None, 0]
    step = torch.diff(pelvis, dim=1)
    step[..., :2] = (rz[:, :-1] @ step[..., None])[..., 0][..., :2]
    bent = torch.cat([pelvis[:, :1], pelvis[:, :1] + step.cumsum(1)], 1)
    return local, bent - rest[:, None, 0]


def scale_bodies(rest: torch.Tensor, trans: torch.Tensor, aug: Augmentation, generator: torch.Generator
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random body sizes and proportions.

    Returns the new rest joints (B,22,3), trans (B,F,3) with the pelvis path scaled by the
    standing pelvis-height ratio (feet stay on the floor), and the true head-height ratio (B,).
    """
    batch = rest.shape[0]
    overall = _uniform((batch, 1), *aug.scale, generator)
    factor = _uniform((batch, len(SEGMENTS)), 1 - aug.segment, 1 + aug.segment, generator)
    per_joint = torch.ones(batch, NUM_JOINTS)
    for j, seg in enumerate(_SEGMENT_OF_JOINT):
        if seg:
            per_joint[:, j] = factor[:, SEGMENTS.index(seg)]
    per_joint = (per_joint * overall).to(rest.dtype)
    new = torch.empty_like(rest)
    new[:, 0] = rest[:, 0] * overall
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        new[:, j] = new[:, p] + per_joint[:, j, None] * (rest[:, j] - rest[:, p])
    feet = list(FOOT_JOINTS)  # the head-to-toe span of skeleton.head_to_toe_span, batched
    lowest_old = rest[:, feet, 1].min(1).values
    lowest_new = new[:, feet, 1].min(1).values
    pelvis_ratio = (new[:, 0, 1] - lowest_new) / (rest[:, 0, 1] - lowest_old)
    head_ratio = (new[:, HEAD, 1] - lowest_new) / (rest[:, HEAD, 1] - lowest_old)
    pelvis = (trans + rest[:, None, 0]) * pelvis_ratio[:, None, None]
    return new, pelvis - new[:, None, 0], head_ratio


def _small_rotations(shape, std_rad: float, generator: torch.Generator) -> torch.Tensor:
    """(...,3,3) rotations about random axes by angles ~ N(0, std) (first order: exp of a skew matrix)."""
    v = torch.randn(*shape, 3, generator=generator) * std_rad
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).view(*shape, 3, 3)
    return torch.linalg.matrix_exp(skew)


def corrupt_trackers(rotations: torch.Tensor, positions: torch.Tensor, aug: Augmentation,
                     generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Device errors on tracker poses: rotations (B,F,K,3,3), positions (B,F,K,3) [m] -> the same, corrupted."""
    b, f, k = positions.shape[:3]
    if aug.offset_noise or aug.position_noise:
        positions = (positions + aug.offset_noise * torch.randn(b, 1, k, 3, generator=generator)
                     + aug.position_noise * torch.randn(b, f, k, 3, generator=generator))
    if aug.rotation_bias_deg or aug.rotation_noise_deg:
        bias = _small_rotations((b, 1, k), math.radians(aug.rotation_bias_deg), generator)
        noise = _small_rotations((b, f, k), math.radians(aug.rotation_noise_deg), generator)
        rotations = rotations @ bias @ noise
    if aug.dropout:
        drop = torch.rand(b, generator=generator) < aug.dropout
        if drop.any():
            rotations, positions = rotations.clone(), positions.clone()
        for i in torch.nonzero(drop)[:, 0].tolist():
            tracker = int(torch.randint(k, (1,), generator=generator))
            length = int(torch.randint(5, 31, (1,), generator=generator))
            start = int(torch.randint(1, max(2, f - 4), (1,), generator=generator))
            stop = min(f, start + length)
            positions[i, start:stop, tracker] = positions[i, start - 1, tracker]
            rotations[i, start:stop, tracker] = rotations[i, start - 1, tracker]
    return rotations, positions
