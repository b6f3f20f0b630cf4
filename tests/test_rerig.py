"""Rig-invariant retargeting: a real clip written onto generated Character Creator rigs (random
joint frames, other units, up axes and channel orders, twist/finger/eye/toe bones, Character-Creator-like
spines of 2-4 segments off SMPL's) imports to the same SMPL motion, up to the documented rules
(single-bone twists, the spine's even split, knees and elbows about their axes, planted feet level),
within the humanoid's joint ranges."""
from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.data.bvh import parse_bvh, write_bvh
from avatarposer.data.floor import planted_heel_toe_difference
from avatarposer.data.motion import Motion
from avatarposer.data.retarget import UNIT_SCALES, bvh_global_positions, detect_joint_map, retarget_bvh
from avatarposer.geometry.rotations import geodesic_angle_np
from avatarposer.geometry.skeleton import BODY_TO_WORLD, JOINT_NAMES, PARENTS, joint_range_excess_deg

ORDERS = tuple("".join(p) for p in itertools.permutations("XYZ"))
HEAD, WRISTS, TOES = 15, (20, 21), (10, 11)
_CC_SMPL = {"CC_Base_Hip": 0, "CC_Base_L_Thigh": 1, "CC_Base_R_Thigh": 2, "CC_Base_Waist": 3,
            "CC_Base_L_Calf": 4, "CC_Base_R_Calf": 5, "CC_Base_Spine01": 6, "CC_Base_L_Foot": 7,
            "CC_Base_R_Foot": 8, "CC_Base_Spine02": 9, "CC_Base_L_ToeBase": 10, "CC_Base_R_ToeBase": 11,
            "CC_Base_NeckTwist01": 12, "CC_Base_L_Clavicle": 13, "CC_Base_R_Clavicle": 14, "CC_Base_Head": 15,
            "CC_Base_L_Upperarm": 16, "CC_Base_R_Upperarm": 17, "CC_Base_L_Forearm": 18, "CC_Base_R_Forearm": 19,
            "CC_Base_L_Hand": 20, "CC_Base_R_Hand": 21}


# Spines other than SMPL's (``_cc_joints(spine=...)``): (name, SMPL joint whose frame it follows, offset [m] from
# the joint below in the rest, body frame). CC-like: the waist just above the hip, then a zig-zag (forward,
# back) that puts no joint where SMPL's spine joints are; the last joint carries the neck and collars.
CC_LIKE_SPINES = {
    2: (("CC_Base_Waist", 3, (0.0, 0.10, -0.015)), ("CC_Base_Spine02", 9, (0.0, 0.21, 0.02))),
    3: (("CC_Base_Waist", 3, (0.0, 0.06, -0.01)), ("CC_Base_Spine01", 6, (0.0, 0.12, 0.035)),
        ("CC_Base_Spine02", 9, (0.0, 0.13, -0.035))),
    4: (("CC_Base_Waist", 3, (0.0, 0.06, -0.01)), ("CC_Base_Spine01", 3, (0.0, 0.07, 0.03)),
        ("CC_Base_Spine01b", 6, (0.0, 0.09, -0.02)), ("CC_Base_Spine02", 9, (0.0, 0.09, 0.02))),
}
UPPER_BODY = tuple(range(12, 22))  # neck, collars, head, arms


def _cc_joints(rest: np.ndarray, spine=None):
    """The generated CC rig: (name, parent, SMPL joint whose frame it follows, position, twist axis).

    Position: ``("smpl", j)`` at SMPL joint j, or ``("parent", o)``: ``o`` [m] in the parent's
    SMPL-aligned frame. Joints with a twist axis (body frame) spin about it over the clip.
    Fingers, eyes and toes are placed in the SMPL hand/head/toe frames as the retargeter reads
    them: index/pinky bases symmetric about the arm axis, eyes along x, toes symmetric about z.
    ``spine`` (``CC_LIKE_SPINES``) replaces the spine joints at SMPL's spine1-3: the upper body then
    hangs from the last of them with its own shape (a rigid skeleton other than the reference's).
    """
    out = _cc_joints_smpl_spine(rest)
    if spine is None:
        return out
    out = [j for j in out if j[0] not in ("CC_Base_Waist", "CC_Base_Spine01", "CC_Base_Spine02")]
    at = next(k for k, j in enumerate(out) if j[0] == "CC_Base_NeckTwist01")
    parent, chain = "CC_Base_Hip", []
    for name, follow, offset in spine:
        chain.append((name, parent, follow, ("parent", np.asarray(offset)), None))
        parent = name
    out[at:at] = chain
    top = chain[-1][0]
    names = [j[0] for j in out]
    where: dict[str, np.ndarray] = {}  # rest positions (body frame)
    converted = []
    shift = None
    for name, par, follow, (kind, value), axis in out:
        if par == "CC_Base_Spine02" and top != "CC_Base_Spine02":
            par = top
        if kind == "smpl" and value in UPPER_BODY:
            if shift is None:
                shift = where[top] - rest[9]  # the upper body keeps its shape, moved with the spine's top
            value, kind = rest[value] + shift - where[par], "parent"
        where[name] = rest[value] if kind == "smpl" else where[par] + value
        converted.append((name, par, follow, (kind, value), axis))
    assert len(set(names)) == len(names)
    return converted


def _cc_joints_smpl_spine(rest: np.ndarray):
    """``_cc_joints`` with the CC spine joints at SMPL's spine1-3."""
    out = [("CC_Base_BoneRoot", None, 0, ("smpl", 0), None), ("CC_Base_Hip", "CC_Base_BoneRoot", 0, ("smpl", 0), None),
           ("CC_Base_Pelvis", "CC_Base_Hip", 0, ("smpl", 0), None)]
    bone = lambda a, b: rest[b] - rest[a]  # noqa: E731
    for side, s in (("L", 1.0), ("R", -1.0)):
        hip, knee, ankle, toe = (1, 4, 7, 10) if s > 0 else (2, 5, 8, 11)
        out += [(f"CC_Base_{side}_Thigh", "CC_Base_Pelvis", hip, ("smpl", hip), None),
                (f"CC_Base_{side}_ThighTwist01", f"CC_Base_{side}_Thigh", hip, ("parent", 0.4 * bone(hip, knee)),
                 bone(hip, knee)),
                (f"CC_Base_{side}_Calf", f"CC_Base_{side}_Thigh", knee, ("smpl", knee), None),
                (f"CC_Base_{side}_CalfTwist01", f"CC_Base_{side}_Calf", knee, ("parent", 0.5 * bone(knee, ankle)),
                 bone(knee, ankle)),
                (f"CC_Base_{side}_CalfTwist02", f"CC_Base_{side}_CalfTwist01", knee,
                 ("parent", 0.25 * bone(knee, ankle)), bone(knee, ankle)),
                (f"CC_Base_{side}_Foot", f"CC_Base_{side}_Calf", ankle, ("smpl", ankle), None),
                (f"CC_Base_{side}_ToeBase", f"CC_Base_{side}_Foot", toe, ("smpl", toe), None)]
        for k, digit in enumerate(("Big", "Index", "Mid", "Ring", "Pinky")):
            out.append((f"CC_Base_{side}_{digit}Toe1", f"CC_Base_{side}_ToeBase", toe,
                        ("parent", np.array([s * (-0.02 + 0.01 * k), 0.0, 0.03 - 0.002 * (k % 4)])), None))
    out += [("CC_Base_Waist", "CC_Base_Hip", 3, ("smpl", 3), None),
            ("CC_Base_Spine01", "CC_Base_Waist", 6, ("smpl", 6), None),
            ("CC_Base_Spine02", "CC_Base_Spine01", 9, ("smpl", 9), None),
            ("CC_Base_NeckTwist01", "CC_Base_Spine02", 12, ("smpl", 12), None),
            ("CC_Base_NeckTwist02", "CC_Base_NeckTwist01", 12, ("parent", 0.5 * bone(12, 15)), bone(12, 15)),
            ("CC_Base_Head", "CC_Base_NeckTwist02", 15, ("smpl", 15), None),
            ("CC_Base_FacialBone", "CC_Base_Head", 15, ("parent", np.array([0.0, 0.05, 0.02])), None),
            ("CC_Base_L_Eye", "CC_Base_FacialBone", 15, ("parent", np.array([0.032, 0.02, 0.06])), None),
            ("CC_Base_R_Eye", "CC_Base_FacialBone", 15, ("parent", np.array([-0.032, 0.02, 0.06])), None)]
    for side, s in (("L", 1.0), ("R", -1.0)):
        collar, shoulder, elbow, wrist = (13, 16, 18, 20) if s > 0 else (14, 17, 19, 21)
        out += [(f"CC_Base_{side}_Clavicle", "CC_Base_Spine02", collar, ("smpl", collar), None),
                (f"CC_Base_{side}_Upperarm", f"CC_Base_{side}_Clavicle", shoulder, ("smpl", shoulder), None),
                (f"CC_Base_{side}_UpperarmTwist01", f"CC_Base_{side}_Upperarm", shoulder,
                 ("parent", 0.3 * bone(shoulder, elbow)), bone(shoulder, elbow)),
                (f"CC_Base_{side}_UpperarmTwist02", f"CC_Base_{side}_UpperarmTwist01", shoulder,
                 ("parent", 0.3 * bone(shoulder, elbow)), bone(shoulder, elbow)),
                (f"CC_Base_{side}_Forearm", f"CC_Base_{side}_Upperarm", elbow, ("smpl", elbow), None),
                (f"CC_Base_{side}_ForearmTwist01", f"CC_Base_{side}_Forearm", elbow,
                 ("parent", 0.5 * bone(elbow, wrist)), bone(elbow, wrist)),
                (f"CC_Base_{side}_Hand", f"CC_Base_{side}_Forearm", wrist, ("smpl", wrist), None)]
        bases = {"Thumb": (0.025, -0.012, 0.03), "Index": (0.09, 0.0, 0.02), "Mid": (0.095, 0.003, 0.004),
                 "Ring": (0.09, 0.0, -0.008), "Pinky": (0.09, 0.0, -0.02)}
        for finger, (x, y, z) in bases.items():
            parent = f"CC_Base_{side}_Hand"
            for seg in (1, 2, 3):
                o = np.array([s * x, y, z]) if seg == 1 else np.array([s * 0.03, 0.0, 0.0])
                name = f"CC_Base_{side}_{finger}{seg}"
                out.append((name, parent, wrist, ("parent", o), np.array([0.0, 0.0, 1.0]) if seg > 1 else None))
                parent = name
    return out


def _write_cc_rig(motion: Motion, path, seed: int, unit: str = "cm", up: str = "y", binds: str = "random",
                  spine=None):
    """Write ``motion`` onto a generated CC rig; returns the path.

    Args:
        spine: None (the CC spine at SMPL's spine joints) or one of ``CC_LIKE_SPINES``.
        binds: ``"random"``: every joint's frame is the SMPL frame times a random constant rotation
            (the zero pose is far from a T-pose); ``"identity"``: the SMPL frames themselves;
            ``"cc"``: each bone runs along its parent's local +y (the zero pose is a vertical
            line with the head below the ankles, like a Character Creator export).
    """
    rng = np.random.default_rng(seed)
    pos_m, rot_m = motion.forward_kinematics()  # AMASS world (z-up) [m]
    t = np.arange(motion.num_frames)
    joints = _cc_joints(motion.rest_joints, spine)
    names = [j[0] for j in joints]
    parents = [-1 if j[1] is None else names.index(j[1]) for j in joints]
    first_child = {p: k for k, p in reversed(list(enumerate(parents)))}
    body_frame, pos = [], []  # per joint: SMPL-aligned frame E_k(t), position p_k(t)
    for k, (name, _, follow, (kind, where), axis) in enumerate(joints):
        frame = rot_m[:, follow]
        if axis is not None and binds != "identity":
            spin = np.radians(25.0) * np.sin(t / (7.0 + k % 5) + k)
            frame = frame @ Rotation.from_rotvec(spin[:, None] * axis / np.linalg.norm(axis)).as_matrix()
        body_frame.append(frame)
        pos.append(pos_m[:, where] if kind == "smpl" else pos[parents[k]] + body_frame[parents[k]] @ where)
    bind = []
    for k in range(len(joints)):
        if binds == "random":
            bind.append(Rotation.random(random_state=rng).as_matrix())
        elif binds == "cc" and k in first_child:  # the bone to the first child along local +y
            child = first_child[k]
            offset = body_frame[k][0].T @ (pos[child][0] - pos[k][0])
            bind.append(np.eye(3) if np.linalg.norm(offset) < 1e-9 else
                        Rotation.align_vectors([offset], [[0.0, 1.0, 0.0]])[0].as_matrix())
        else:
            bind.append(np.eye(3))
    to_file = np.eye(3) if up == "z" else BODY_TO_WORLD.T  # AMASS world -> file world
    scale = UNIT_SCALES[unit]
    frames = [to_file @ body_frame[k] @ bind[k] for k in range(len(joints))]
    points = [pos[k] @ to_file.T / scale for k in range(len(joints))]
    offsets, channels, columns = np.zeros((len(joints), 3)), [], []
    for k, p in enumerate(parents):
        order = ORDERS[rng.integers(len(ORDERS))]
        rot_channels = tuple(f"{a}rotation" for a in order)
        if p < 0:
            local, channels = frames[k], [("Xposition", "Yposition", "Zposition") + rot_channels]
            columns.append(points[k])
        else:
            local = np.swapaxes(frames[p], -1, -2) @ frames[k]
            channels.append(rot_channels)
            offset = (np.swapaxes(frames[p], -1, -2) @ (points[k] - points[p])[..., None])[..., 0]
            assert np.abs(offset - offset[0]).max() < 1e-9, names[k]  # bones are rigid
            offsets[k] = offset[0]
        with warnings.catch_warnings():  # exact right angles (CC binds): the Euler angles still rebuild `local`
            warnings.filterwarnings("ignore", message="Gimbal lock detected")
            columns.append(Rotation.from_matrix(local).as_euler(order, degrees=True))
    head = names.index("CC_Base_Head")
    end_sites = {head: bind[head].T @ np.array([0.0, 0.2, 0.0]) / scale}  # head top
    return write_bvh(path, names, parents, offsets, channels, np.concatenate(columns, axis=1),
                     1.0 / motion.fps, end_sites)


def _local_error_deg(a: Motion, b: Motion) -> np.ndarray:
    return np.degrees(geodesic_angle_np(a.local_rotmats(), b.local_rotmats()))


@pytest.fixture(scope="module")
def reference(bandai_bvh_dir) -> Motion:
    """A real Bandai clip retargeted with its stored calibration, from a mid-walk frame (not a T-pose)."""
    m = retarget_bvh(bandai_bvh_dir / "dataset-2_walk_normal_001.bvh", fps=30, keep_height=True)
    return Motion(m.poses[40:], m.trans[40:], m.rest_joints, m.fps, m.source)


@pytest.fixture(scope="module")
def whole_walk(bandai_bvh_dir) -> Motion:
    """The whole real Bandai walk: re-rigged, its clip statistics (planted feet, upright frames, hinge axes) are
    those the import of the original read, so the rule gives its frames back."""
    return retarget_bvh(bandai_bvh_dir / "dataset-2_walk_normal_001.bvh", fps=30, keep_height=True)


@pytest.mark.shared
def test_rerigged_real_clip_imports_to_the_same_motion(reference, tmp_path):
    rigs = {"plain": _write_cc_rig(reference, tmp_path / "plain.bvh", 0, unit="m", up="z", binds="identity"),
            "mm_z": _write_cc_rig(reference, tmp_path / "mm_z.bvh", 1, unit="mm", up="z"),
            "cm_y": _write_cc_rig(reference, tmp_path / "cm_y.bvh", 2, unit="cm", up="y")}
    assert detect_joint_map(parse_bvh(rigs["mm_z"]).names)[0] == "character_creator"
    out = {k: retarget_bvh(p, fps=30, keep_height=True) for k, p in rigs.items()}  # no flags
    ref_pos, ref_rot = reference.forward_kinematics()
    report = {}
    for name, motion in out.items():
        pos, rot = motion.forward_kinematics()
        report[name] = (np.linalg.norm(pos - ref_pos, axis=-1).max() * 1e3,
                        np.degrees(geodesic_angle_np(rot[:, [HEAD, *WRISTS, *TOES]],
                                                     ref_rot[:, [HEAD, *WRISTS, *TOES]])).max(),
                        _local_error_deg(motion, out["plain"]).max())
    print("re-rig errors (max position [mm], head/wrist/toe rotation [deg], local vs rule [deg]):", report)
    for name, (pos_mm, frame_deg, local_deg) in report.items():
        assert pos_mm < 1.0 and frame_deg < 0.1 and local_deg < 0.5, (name, report[name])
    # The rule only re-frames each joint by a constant, Q_j(t) = Q_ref_j(t) X_j (spine1-2 take an even share
    # of the spine's total rotation instead) ...
    _, plain_rot = out["plain"].forward_kinematics()
    x = np.swapaxes(ref_rot, -1, -2) @ plain_rot
    framed = [j for j in range(22) if j not in (3, 6)]
    assert np.degrees(geodesic_angle_np(x[:, framed], x[:1, framed])).max() < 0.1
    # ... such that each collar's local twist about its rest bone (the clip's median bone) has zero circular
    # mean (the knees' and elbows' hinge rule: test_retarget.test_weird_orients_tpose_in_channels).
    local, rest = out["plain"].local_rotmats(), out["plain"].rest_joints
    for j, child in ((13, 16), (14, 17)):
        axis = (rest[child] - rest[j]) / np.linalg.norm(rest[child] - rest[j])
        q = Rotation.from_matrix(local[:, j]).as_quat()
        twist = 2 * np.arctan2(q[:, :3] @ axis, q[:, 3])
        assert abs(np.arctan2(np.sin(twist).mean(), np.cos(twist).mean())) < 1e-6, JOINT_NAMES[j]
    # Idempotent: re-rigging the imported motion again gives it back.
    again = retarget_bvh(_write_cc_rig(out["cm_y"], tmp_path / "again.bvh", 3, unit="inch", up="z"),
                         fps=30, keep_height=True)
    assert _local_error_deg(again, out["cm_y"]).max() < 0.5
    # (the clip rules read the shins' hinge and the planted feet again from the import: 0.2 mm)
    np.testing.assert_allclose(again.rest_joints, out["cm_y"].rest_joints, atol=5e-4)


@pytest.mark.shared
def test_cc_export_with_origin_at_the_hip_imports_with_no_flags(reference, tmp_path):
    """CC convention: bones along the parents' local +y, so the zero pose is a vertical line with the
    head below the ankles; the root (CC_Base_BoneRoot) sits at the hip. Up and unit come from the motion."""
    path = _write_cc_rig(reference, tmp_path / "cc_export.bvh", 4, unit="cm", up="y", binds="cc")
    bvh = parse_bvh(path)
    _, zero = bvh.zero_pose().global_transforms()
    head, ankles = bvh.names.index("CC_Base_Head"), [bvh.names.index(f"CC_Base_{s}_Foot") for s in "LR"]
    assert zero[0, head, 1] < zero[0, ankles, 1].min()  # the zero pose that used to fail up detection
    motion = retarget_bvh(path, fps=30, keep_height=True)
    np.testing.assert_allclose(motion.skeleton.bone_lengths, reference.skeleton.bone_lengths, atol=1e-5)
    pos, _ = motion.forward_kinematics()
    assert np.linalg.norm(pos - reference.forward_kinematics()[0], axis=-1).max() < 1e-3
    np.testing.assert_allclose(motion.trans + motion.rest_joints[0], reference.trans + reference.rest_joints[0],
                               atol=1e-5)


def _spine_total(motion: Motion) -> np.ndarray:
    """(T,3,3) the spine's total rotation, pelvis -> spine3."""
    _, rot = motion.forward_kinematics()
    return np.swapaxes(rot[:, 0], -1, -2) @ rot[:, 9]


@pytest.mark.shared
@pytest.mark.parametrize("segments", sorted(CC_LIKE_SPINES))
def test_rerigged_spines_of_2_to_4_segments_bend_evenly_within_the_joint_ranges(whole_walk, tmp_path, segments):
    """A Character-Creator-like spine (waist above the hip, joints zig-zag off SMPL's; bones along the parents'
    local +y, so the zero pose is no T-pose; origin at the hip) of 2-4 segments: the spine's total rotation
    is the walk's and is split evenly, every joint is within 5 deg of its range, the feet lie flat."""
    path = _write_cc_rig(whole_walk, tmp_path / f"spine{segments}.bvh", 10 + segments, unit="cm", up="y", binds="cc",
                         spine=CC_LIKE_SPINES[segments])
    bvh = parse_bvh(path)
    assert detect_joint_map(bvh.names)[0] == "character_creator"
    assert sum(n.startswith(("CC_Base_Waist", "CC_Base_Spine")) for n in bvh.names) == segments
    motion = retarget_bvh(path, fps=30, keep_height=True)
    local = motion.local_rotmats()
    assert joint_range_excess_deg(whole_walk.local_rotmats()).max() <= 5.0  # the walk can be met ...
    excess = joint_range_excess_deg(local)
    assert excess.max() <= 5.0, (JOINT_NAMES[int(excess.max(0).argmax())], excess.max())  # ... and is
    for a, b in ((3, 6), (6, 9)):  # an even split: the three local spine rotations are one
        assert np.degrees(geodesic_angle_np(local[:, a], local[:, b])).max() < 1e-4
    flexion = Rotation.from_matrix(local[:, 6]).as_euler("XYZ", degrees=True)[:, 0]
    assert np.abs(np.median(flexion)) < 5.0  # no constant flexion from the rig's spine shape (was -71 / +42)
    ours, ref = _spine_total(motion), _spine_total(whole_walk)
    i, j = np.random.default_rng(0).integers(0, motion.num_frames, (2, 400))
    bend = np.degrees(np.abs(geodesic_angle_np(ours[i], ours[j]) - geodesic_angle_np(ref[i], ref[j])))
    assert bend.max() < 0.5  # the spine bends as the walk's does
    _, rot = motion.forward_kinematics()
    _, ref_rot = whole_walk.forward_kinematics()
    for k in (HEAD, *WRISTS):  # head and hand frames: the walk's up to a constant
        x = np.swapaxes(ref_rot[:, k], -1, -2) @ rot[:, k]
        assert np.degrees(geodesic_angle_np(x, x[:1])).max() < 0.1, JOINT_NAMES[k]
    pos, _ = motion.forward_kinematics()
    src = bvh_global_positions(path)
    err = np.linalg.norm(pos - src, axis=-1)
    assert err[:, [0, 1, 2, 4, 5, 7, 8]].max() < 1e-3  # legs: the rig's own joints
    assert np.nanmax(err) < 0.03, np.nanmax(err, axis=0)  # upper body: the even split, within 3 cm
    assert np.nanmax(np.abs(planted_heel_toe_difference(motion))) < 0.005  # planted feet lie flat
