"""A user's SMPL / SMPL-H body model ``.npz``: shaped rest vertices, joints and skin weights.

Only what this project needs from the model, in the smplx vocabulary:

* ``v_template`` (V,3) [m] mean-shape template, SMPL body frame (y up, facing +z);
* ``shapedirs`` (V,3,B) shape blend shapes, one per beta;
* ``J_regressor`` (J,V) joint regressor, a dense array (or a scipy sparse
  matrix pickled into the ``.npz``, as some conversions of the official ``.pkl``
  store it);
* ``kintree_table`` (2,J): row 0 the parent of each joint (root: -1 or 2**32-1);
* optional ``weights`` (V,J) linear-blend-skinning weights and ``f`` (F,3) faces.

SMPL, SMPL-H and SMPL-X share joints 0-21 (``skeleton.JOINT_NAMES``); the hand
and face joints after them are dropped. The model files are licensed by the
Max Planck Institute and are never shipped with this project; AMASS's SMPL-H
layout is ``DIR/{male,female,neutral}/model.npz``.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np


from ..geometry.skeleton import (JOINT_NAMES, MAX_REST_COORD, NUM_JOINTS, PARENTS, InputError, Skeleton,
                                 check_rest_plausible)
from .safe_pickle import UnsafePickleError, npz_object_array

REQUIRED_KEYS = ("v_template", "shapedirs", "J_regressor", "kintree_table")
GENDERS = ("male", "female", "neutral")


class BodyModelError(InputError):
    """A body model file that is missing, unreadable or not an SMPL-family model, or a shape that is no plausible
    body; the message names the file."""


@dataclasses.dataclass(frozen=True)
class BodyModel:
    """An SMPL-family body model, as arrays.

    Attributes:
        v_template: (V,3) [m] mean-shape template vertices, SMPL body frame.
        shapedirs: (V,3,B) shape blend shapes.
        J_regressor: (J,V) dense joint regressor.
        parents: (J,) parent of each joint, -1 for the root.
        weights: (V,J) skinning weights, or None if the file has none.
        faces: (F,3) triangle vertex indices, or None.
        name: the file it was read from.
    """

    v_template: np.ndarray
    shapedirs: np.ndarray
    J_regressor: np.ndarray
    parents: np.ndarray
    weights: np.ndarray | None = None
    faces: np.ndarray | None = None
    name: str = ""

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[2]

    def vertices(self, betas=None) -> np.ndarray:
        """(V,3) [m] rest vertices of the shape ``betas`` (B',) in the body frame.

        Extra betas beyond the model's B are ignored; missing ones count as 0.
        """
        if betas is None:
            return self.v_template.copy()
        betas = np.asarray(betas, dtype=np.float64).reshape(-1)
        if not np.isfinite(betas).all():
            raise BodyModelError(f"{self.name}: betas contain NaN or inf")
        n = min(len(betas), self.num_betas)
        return self.v_template + self.shapedirs[:, :, :n] @ betas[:n]

    def joints(self, betas=None) -> np.ndarray:
        """(J,3) [m] rest joints of all J model joints, ``J_regressor @ vertices(betas)``."""
        return self.J_regressor @ self.vertices(betas)

    def skeleton(self, betas=None) -> Skeleton:
        """The SMPL-22 :class:`Skeleton` (joints 0-21) of the shape ``betas``.

        Raises :class:`BodyModelError` for betas that are not finite or that give no plausible standing body
        (``skeleton.check_rest_plausible``: a joint beyond ``skeleton.MAX_REST_COORD``, upside down, bones or
        height out of range).
        """
        with np.errstate(over="ignore", invalid="ignore"):
            joints = self.joints(betas)[:NUM_JOINTS]
        name = self.name or "body model"
        shown = "None" if betas is None else np.asarray(betas, dtype=np.float64).reshape(-1)[:10].tolist()
        try:
            Skeleton(joints, name)  # finite and in range
        except ValueError as exc:
            raise BodyModelError(f"{self.name}: betas {shown}: {exc}") from None
        return Skeleton(check_rest_plausible(joints, f"{name}: betas {shown}", error=BodyModelError), name)

    def skin_weights_22(self) -> np.ndarray:
        """(V,22) skinning weights with each hand/face joint's weight added to its SMPL-22 ancestor."""
        if self.weights is None:
            raise BodyModelError(f"{self.name}: the model file has no skinning 'weights'")
        out = self.weights[:, :NUM_JOINTS].copy()
        for j in range(NUM_JOINTS, self.weights.shape[1]):
            a = j
            while a >= NUM_JOINTS:
                a = int(self.parents[a])
            out[:, a] += self.weights[:, j]
        return out


def _dense(path: Path, key: str, value) -> np.ndarray:
    """``value`` as a dense float64 array, or :class:`BodyModelError` unless it holds real numbers."""
    if value.dtype == object:  # a pickled scipy sparse matrix, stored as a 0-d object array
        value = value.item() if value.shape == () else value
        if not hasattr(value, "toarray"):
            raise BodyModelError(f"{path}: key {key!r} holds a Python object ({type(value).__name__}), not an array")
        value = np.asarray(value.toarray())
    if value.dtype.kind not in "iuf":
        raise BodyModelError(f"{path}: key {key!r} must hold real numbers, got dtype {value.dtype}")
    return value.astype(np.float64)


def _indices(path: Path, key: str, value) -> np.ndarray:
    """``value`` as an int64 array, or :class:`BodyModelError` unless it holds integers (or integral floats)."""
    value = np.asarray(value)
    if value.dtype.kind == "f" and np.isfinite(value).all() and (value == np.round(value)).all() \
            and (np.abs(value.astype(np.float64)) < 2.0**62).all():  # float64: 2**62 overflows a float16
        value = value.astype(np.int64)
    if value.dtype.kind not in "iu":
        raise BodyModelError(f"{path}: key {key!r} must hold integer indices, got dtype {value.dtype}")
    return value.astype(np.int64)  # uint32 2**32-1 (a root) stays positive


def load_body_model(path: str | Path) -> BodyModel:
    """Read an SMPL/SMPL-H/SMPL-X model ``.npz`` (keys in the module docstring).

    Raises :class:`BodyModelError` naming the file and the missing keys or bad shapes.
    """
    path = Path(path)
    if path.is_dir():
        raise BodyModelError(f"{path}: is a folder; give the model file, e.g. {path / 'neutral' / 'model.npz'}")
    if not path.is_file():
        raise BodyModelError(f"{path}: no such body model file")
    try:
        with np.load(path, allow_pickle=False) as f:
            keys = set(f.files)
            missing = [k for k in REQUIRED_KEYS if k not in keys]
            if missing:
                raise BodyModelError(f"{path}: not an SMPL body model, missing keys {missing} (has {sorted(keys)})")
            data = {}
            for k in (*REQUIRED_KEYS, "weights", "f"):
                if k not in keys:
                    continue
                try:
                    data[k] = f[k]
                except ValueError:  # an object array (a sparse J_regressor): read without running its pickle
                    try:
                        data[k] = npz_object_array(path, k)
                    except UnsafePickleError as exc:
                        raise BodyModelError(f"{path}: {k!r}: {exc}") from None
    except BodyModelError:
        raise
    except Exception as exc:  # zip errors, truncated files
        raise BodyModelError(f"{path}: cannot read as .npz ({exc})") from exc

    v_template = _dense(path, "v_template", data["v_template"])
    shapedirs = _dense(path, "shapedirs", data["shapedirs"])
    regressor = _dense(path, "J_regressor", data["J_regressor"])
    kintree = _indices(path, "kintree_table", data["kintree_table"])
    n_vert = v_template.shape[0] if v_template.ndim == 2 else -1
    if v_template.ndim != 2 or v_template.shape[1] != 3:
        raise BodyModelError(f"{path}: v_template must have shape (V, 3), got {v_template.shape}")
    if shapedirs.ndim != 3 or shapedirs.shape[:2] != (n_vert, 3):
        raise BodyModelError(f"{path}: shapedirs must have shape ({n_vert}, 3, B), got {shapedirs.shape}")
    if regressor.ndim != 2 or regressor.shape[1] != n_vert or regressor.shape[0] < NUM_JOINTS:
        raise BodyModelError(f"{path}: J_regressor must have shape (J>=22, {n_vert}), got {regressor.shape}")
    n_joints = regressor.shape[0]
    if kintree.ndim != 2 or kintree.shape != (2, n_joints):
        raise BodyModelError(f"{path}: kintree_table must have shape (2, {n_joints}), got {kintree.shape}")
    parents = kintree[0].copy()
    parents[(parents < 0) | (parents >= 2**31)] = -1  # root stored as -1 or uint32 max
    unordered = 1 + np.flatnonzero((parents[1:] < 0) | (parents[1:] >= np.arange(1, n_joints)))
    if unordered.size:
        raise BodyModelError(f"{path}: kintree_table: every joint's parent must come before it, not joint(s) "
                             f"{unordered[:10].tolist()} (parents {parents[unordered[:10]].tolist()})")
    if tuple(parents[:NUM_JOINTS].tolist()) != PARENTS:
        bad = [f"{JOINT_NAMES[j]} (parent {int(parents[j])}, expected {PARENTS[j]})"
               for j in range(NUM_JOINTS) if parents[j] != PARENTS[j]]
        raise BodyModelError(f"{path}: kinematic tree does not match SMPL's first 22 joints: {', '.join(bad)}")
    weights = faces = None
    if "weights" in data:
        weights = _dense(path, "weights", data["weights"])
        if weights.shape != (n_vert, n_joints):
            raise BodyModelError(f"{path}: weights must have shape ({n_vert}, {n_joints}), got {weights.shape}")
    if "f" in data:
        faces = _indices(path, "f", data["f"])
        if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and not (0 <= faces.min() and faces.max() < n_vert)):
            raise BodyModelError(f"{path}: f must be (F, 3) vertex indices in [0, {n_vert}), got shape {faces.shape}")
    for name, arr in (("v_template", v_template), ("shapedirs", shapedirs), ("J_regressor", regressor),
                      ("weights", weights)):
        if arr is not None and not np.isfinite(arr).all():
            raise BodyModelError(f"{path}: {name} contains NaN or inf")
    with np.errstate(over="ignore", invalid="ignore"):
        joints = regressor[:NUM_JOINTS] @ v_template
    for name, arr in (("v_template", v_template), ("J_regressor @ v_template (the rest joints)", joints)):
        if not (np.abs(arr) <= MAX_REST_COORD).all():
            raise BodyModelError(f"{path}: {name} beyond {MAX_REST_COORD:g} m; a body model is in metres")
    check_rest_plausible(joints, f"{path}: the mean shape (J_regressor @ v_template)", error=BodyModelError)
    return BodyModel(v_template, shapedirs, regressor, parents, weights, faces, str(path))


def skeleton_from_smpl_model(path: str | Path, betas=None) -> Skeleton:
    """SMPL-22 :class:`Skeleton` of a subject from a user's SMPL/SMPL-H model ``.npz``.

    The model needs keys ``v_template`` (V,3), ``shapedirs`` (V,3,B),
    ``J_regressor`` (J,V) and ``kintree_table`` (2,J); the rest joints [m, SMPL body frame]
    are ``J_regressor @ (v_template + shapedirs @ betas)``, the first 22 kept.
    """
    return load_body_model(path).skeleton(betas)


def body_model_path(model_dir: str | Path, gender: str = "neutral") -> Path:
    """``model_dir/<gender>/model.npz`` (AMASS's SMPL-H layout); raises if absent."""
    gender = gender.lower()
    if gender not in GENDERS:
        raise BodyModelError(f"unknown gender {gender!r}; expected one of {', '.join(GENDERS)}")
    path = Path(model_dir) / gender / "model.npz"
    if not path.is_file():
        raise BodyModelError(f"{path}: no body model for gender {gender!r} "
                             f"(expected the layout {Path(model_dir) / '{male,female,neutral}' / 'model.npz'})")
    return path
