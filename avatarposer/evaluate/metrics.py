"""Accuracy metrics of predicted full-body motion against ground truth (AvatarPoser, Table 1).

Every metric is computed per sequence, then averaged with equal weight over
sequences, as the original ``main_test_avatarposer.py`` does:

============== ====== ==========================================================
key            unit   definition
============== ====== ==========================================================
mpjre          deg    mean |a_pred - a_gt| over the components of the local
                      axis-angle vectors of joints 1-21 (root excluded, the
                      reference code's ``pose_body``)
mpjre_geodesic deg    mean geodesic angle between the same local rotations
mpjpe          cm     mean joint position error, all 22 joints
mpjve          cm/s   mean norm of the velocity error, velocity = fps * first difference
jitter         10^2   mean norm of the jerk, fps^3 * third difference, of the
               m/s^3  predicted joints (the reference code divides by 100)
jitter_gt      10^2   the same for the ground truth
               m/s^3
hand_pe        cm     position error of ``HAND_JOINTS`` (the wrists)
upper_pe       cm     position error of ``UPPER_BODY_JOINTS``
lower_pe       cm     position error of ``LOWER_BODY_JOINTS``
root_pe        cm     position error of the pelvis
============== ====== ==========================================================
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial.transform import Rotation

from ..data.motion import Motion
from ..errors import AvatarPoserError
from ..geometry.skeleton import HAND_JOINTS, LOWER_BODY_JOINTS, NUM_JOINTS, UPPER_BODY_JOINTS

ROTATION_JOINTS: tuple[int, ...] = tuple(range(1, NUM_JOINTS))  # pose_body: every joint but the root
ROOT_JOINT = 0
METRES_TO_CM = 100.0
JERK_UNIT = 100.0  # jitter is reported in 10^2 m/s^3
MIN_FRAMES = 4  # the third difference needs four frames


@dataclasses.dataclass(frozen=True)
class Metric:
    """A reported quantity: its dict key, table header and unit."""

    key: str
    header: str
    unit: str


METRICS: tuple[Metric, ...] = (
    Metric("mpjre", "MPJRE", "deg"),
    Metric("mpjre_geodesic", "MPJRE (geodesic)", "deg"),
    Metric("mpjpe", "MPJPE", "cm"),
    Metric("mpjve", "MPJVE", "cm/s"),
    Metric("jitter", "Jitter", "10^2 m/s^3"),
    Metric("jitter_gt", "Jitter (GT)", "10^2 m/s^3"),
    Metric("hand_pe", "H-PE", "cm"),
    Metric("upper_pe", "U-PE", "cm"),
    Metric("lower_pe", "L-PE", "cm"),
    Metric("root_pe", "R-PE", "cm"),
)
METRIC_BY_KEY = {m.key: m for m in METRICS}
# Columns of the paper's Table 1, then the region errors of later work (AGRoL).
TABLE_COLUMNS: tuple[str, ...] = ("mpjre", "mpjpe", "mpjve", "jitter", "hand_pe", "upper_pe", "lower_pe", "root_pe")


def jerk_per_frame(positions: np.ndarray, fps: float) -> np.ndarray:
    """(T-3,) mean over joints of the jerk magnitude [m/s^3] of (T,J,3) positions [m], T >= 4.

    Jerk is ``fps^3 *`` the third difference; row i belongs to frames i..i+3.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.shape[0] < MIN_FRAMES:
        raise AvatarPoserError(f"jitter needs at least {MIN_FRAMES} frames, got {p.shape[0]}")
    jerk = (p[3:] - 3 * p[2:-1] + 3 * p[1:-2] - p[:-3]) * fps ** 3
    return np.linalg.norm(jerk, axis=-1).mean(-1)


def jitter(positions: np.ndarray, fps: float) -> float:
    """Mean jerk magnitude [m/s^3] of (T,J,3) positions [m] over frames and joints (:func:`jerk_per_frame`).

    Reported by ``eval`` divided by ``JERK_UNIT`` (10^2 m/s^3) and by ``sim-eval`` as is (``jitter_m_s3``).
    """
    return float(jerk_per_frame(positions, fps).mean())


def position_metrics(pred_positions: np.ndarray, gt_positions: np.ndarray, fps: float) -> dict[str, float]:
    """Position, velocity and jitter metrics of one sequence.

    Args:
        pred_positions, gt_positions: (T,22,3) world joint positions [m], T >= 4.
        fps: frames per second of both.

    Returns:
        ``mpjpe``, ``mpjve``, ``jitter``, ``jitter_gt``, ``hand_pe``, ``upper_pe``,
        ``lower_pe``, ``root_pe`` in the units of the module table.
    """
    pred = np.asarray(pred_positions, dtype=np.float64)
    gt = np.asarray(gt_positions, dtype=np.float64)
    if pred.shape != gt.shape or pred.shape[1:] != (NUM_JOINTS, 3):
        raise AvatarPoserError(f"positions must both have shape (T, 22, 3), got {pred.shape} and {gt.shape}")
    if pred.shape[0] < MIN_FRAMES:
        raise AvatarPoserError(f"metrics need at least {MIN_FRAMES} frames, got {pred.shape[0]}")
    err = np.linalg.norm(pred - gt, axis=-1)  # (T,22) [m]
    vel_err = np.linalg.norm(np.diff(pred, axis=0) - np.diff(gt, axis=0), axis=-1) * fps
    return {
        "mpjpe": err.mean() * METRES_TO_CM,
        "mpjve": vel_err.mean() * METRES_TO_CM,
        "jitter": jitter(pred, fps) / JERK_UNIT,
        "jitter_gt": jitter(gt, fps) / JERK_UNIT,
        "hand_pe": err[:, list(HAND_JOINTS)].mean() * METRES_TO_CM,
        "upper_pe": err[:, list(UPPER_BODY_JOINTS)].mean() * METRES_TO_CM,
        "lower_pe": err[:, list(LOWER_BODY_JOINTS)].mean() * METRES_TO_CM,
        "root_pe": err[:, ROOT_JOINT].mean() * METRES_TO_CM,
    }


def rotation_metrics(pred_rotvecs: np.ndarray, gt_rotvecs: np.ndarray) -> dict[str, float]:
    """MPJRE of one sequence, the reference way and as a geodesic angle.

    Args:
        pred_rotvecs, gt_rotvecs: (T,22,3) local axis-angle [rad], root first.

    Returns:
        ``mpjre`` (component-wise axis-angle difference) and ``mpjre_geodesic``, both [deg],
        over ``ROTATION_JOINTS``.
    """
    pred = np.asarray(pred_rotvecs, dtype=np.float64)
    gt = np.asarray(gt_rotvecs, dtype=np.float64)
    if pred.shape != gt.shape or pred.shape[1:] != (NUM_JOINTS, 3):
        raise AvatarPoserError(f"rotations must both have shape (T, 22, 3), got {pred.shape} and {gt.shape}")
    joints = list(ROTATION_JOINTS)
    flat_pred, flat_gt = pred[:, joints].reshape(-1, 3), gt[:, joints].reshape(-1, 3)
    angle = (Rotation.from_rotvec(flat_pred).inv() * Rotation.from_rotvec(flat_gt)).magnitude()
    return {
        "mpjre": math.degrees(np.abs(pred[:, joints] - gt[:, joints]).mean()),
        "mpjre_geodesic": math.degrees(angle.mean()),
    }


def sequence_metrics(pred: Motion, gt: Motion) -> dict[str, float]:
    """All metrics of the module table for one predicted motion against its ground truth.

    Both motions need the same frame count (>= 4) and fps; joint positions come
    from each motion's own forward kinematics.
    """
    if pred.num_frames != gt.num_frames:
        raise AvatarPoserError(f"prediction has {pred.num_frames} frames but ground truth {gt.source or ''} has "
                               f"{gt.num_frames}")
    if abs(pred.fps - gt.fps) > 1e-6:
        raise AvatarPoserError(f"prediction is at {pred.fps} fps but ground truth {gt.source or ''} at {gt.fps} fps")
    pred_pos, _ = pred.forward_kinematics()
    gt_pos, _ = gt.forward_kinematics()
    out = rotation_metrics(pred.poses, gt.poses)
    out.update(position_metrics(pred_pos, gt_pos, gt.fps))
    return {m.key: float(out[m.key]) for m in METRICS}


def aggregate(rows: list[dict[str, float]]) -> dict[str, float]:
    """Mean over sequences of every numeric key, skipping NaN (undefined for that sequence),
    plus ``sequences`` (the count); a key NaN everywhere stays NaN."""
    if not rows:
        raise AvatarPoserError("aggregate needs at least one sequence")
    out = {}
    for key in dict.fromkeys(k for r in rows for k in r):
        values = [float(r[key]) for r in rows if isinstance(r.get(key), (int, float, np.number))]
        finite = [v for v in values if not math.isnan(v)]
        if values and key != "sequences":
            out[key] = float(np.mean(finite)) if finite else float("nan")
    out["sequences"] = len(rows)
    return out


def _format(value) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(value)
    return f"{value:.2f}"


def markdown_rows(headers: list[str], rows: list[list], numeric_from: int = 1) -> str:
    """A Markdown table: ``headers`` and one line per row of cells (numbers by :func:`format_cell`, other
    values as text); columns from ``numeric_from`` on are right-aligned."""
    lines = ["| " + " | ".join(headers) + " |",
             "|" + "---|" * numeric_from + "---:|" * (len(headers) - numeric_from)]
    for row in rows:
        lines.append("| " + " | ".join(c if isinstance(c, str) else format_cell(c) for c in row) + " |")
    return "\n".join(lines) + "\n"


def format_cell(value) -> str:
    """A table cell: ``-`` for None, NaN or inf, an integer as is, any other number to two decimals."""
    return _format(value)


def markdown_table(rows: dict[str, dict[str, float]], extra_columns: tuple[str, ...] = ()) -> str:
    """A Markdown table laid out like the paper's Table 1: one row per method.

    Args:
        rows: method name -> aggregated metrics (from :func:`aggregate`); a
            missing value prints as ``-``.
        extra_columns: further keys shown after ``TABLE_COLUMNS`` (e.g. physics
            metrics or ``ms_per_frame``), headed by their key unless they are in ``METRICS``.

    Returns:
        The table, headers with units, values to two decimals.
    """
    columns = list(TABLE_COLUMNS) + [c for c in extra_columns if c not in TABLE_COLUMNS]
    headers = []
    for c in columns:
        m = METRIC_BY_KEY.get(c)
        headers.append(f"{m.header} [{m.unit}]" if m else c)
    return markdown_rows(["Method", *headers], [[name, *(values.get(c) for c in columns)] for name, values in rows.items()])
