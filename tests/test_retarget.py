"""Retargeting BVH onto SMPL-22: joint maps, T-pose handling, exactness on real clips, BVH export."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.data import retarget
from avatarposer.data.bvh import parse_bvh, write_bvh
from avatarposer.data.motion import Motion
from avatarposer.data.retarget import (RetargetError, bvh_global_positions, calibrate_tpose, detect_joint_map,
                                       export_bvh, load_joint_map, retarget_bvh)
from avatarposer.geometry.rotations import geodesic_angle_np
from avatarposer.geometry.skeleton import (BODY_TO_WORLD, HINGE_FLEXION_AXES, JOINT_NAMES, NEUTRAL_REST_JOINTS, PARENTS,
                                           Skeleton, joint_range_excess_deg)

CMU_NAMES = {
    "pelvis": "Hips", "left_hip": "LeftUpLeg", "right_hip": "RightUpLeg", "spine1": "LowerBack",
    "left_knee": "LeftLeg", "right_knee": "RightLeg", "spine2": "Spine", "left_ankle": "LeftFoot",
    "right_ankle": "RightFoot", "spine3": "Spine1", "left_foot": "LeftToeBase", "right_foot": "RightToeBase",
    "neck": "Neck", "left_collar": "LeftShoulder", "right_collar": "RightShoulder", "head": "Head",
    "left_shoulder": "LeftArm", "right_shoulder": "RightArm", "left_elbow": "LeftForeArm",
    "right_elbow": "RightForeArm", "left_wrist": "LeftHand", "right_wrist": "RightHand",
}
ROOT_CH = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
ROT_CH = ("Zrotation", "Yrotation", "Xrotation")
LIMBS = (1, 2, 4, 5, 7, 8, 16, 17, 18, 19, 20, 21)


def _cmu_rig(tmp_path, frames: int = 6, seed: int = 0, still: tuple[str, ...] = ()):
    """A cgspeed-like CMU rig (y-up, cm) built on the neutral SMPL rest: zero pose = T-pose.

    Extra unmapped joints: LHipJoint/RHipJoint (zero offset, never rotated), Neck1 (never
    rotated) and a finger below each hand; joints in ``still`` are never rotated either. Knees and
    elbows bend about their flexion axes only.
    Frame 0 is the zero pose.
    """
    names, parents, offsets = [], [], []

    def add(name, parent, pos_body):
        parent_pos = offsets_abs[parent] if parent is not None else np.zeros(3)
        names.append(name)
        parents.append(-1 if parent is None else names.index(parent))
        offsets.append((pos_body - parent_pos) * 100)
        offsets_abs[name] = pos_body

    offsets_abs = {}
    rest = NEUTRAL_REST_JOINTS
    add("Hips", None, rest[0])
    for side, s in (("L", "left"), ("R", "right")):
        add(f"{side}HipJoint", "Hips", rest[0])
        leg = "Left" if side == "L" else "Right"
        add(f"{leg}UpLeg", f"{side}HipJoint", rest[JOINT_NAMES.index(f"{s}_hip")])
        add(f"{leg}Leg", f"{leg}UpLeg", rest[JOINT_NAMES.index(f"{s}_knee")])
        add(f"{leg}Foot", f"{leg}Leg", rest[JOINT_NAMES.index(f"{s}_ankle")])
        add(f"{leg}ToeBase", f"{leg}Foot", rest[JOINT_NAMES.index(f"{s}_foot")])
    add("LowerBack", "Hips", rest[3])
    add("Spine", "LowerBack", rest[6])
    add("Spine1", "Spine", rest[9])
    add("Neck", "Spine1", rest[12])
    add("Neck1", "Neck", (rest[12] + rest[15]) / 2)
    add("Head", "Neck1", rest[15])
    for leg, s in (("Left", "left"), ("Right", "right")):
        add(f"{leg}Shoulder", "Spine1", rest[JOINT_NAMES.index(f"{s}_collar")])
        add(f"{leg}Arm", f"{leg}Shoulder", rest[JOINT_NAMES.index(f"{s}_shoulder")])
        add(f"{leg}ForeArm", f"{leg}Arm", rest[JOINT_NAMES.index(f"{s}_elbow")])
        wrist = rest[JOINT_NAMES.index(f"{s}_wrist")]
        add(f"{leg}Hand", f"{leg}ForeArm", wrist)
        add(f"{leg}HandIndex1", f"{leg}Hand", wrist + [0.08 if leg == "Left" else -0.08, 0, 0])
    channels = [ROOT_CH] + [ROT_CH] * (len(names) - 1)
    rng = np.random.default_rng(seed)
    motion = np.zeros((frames, 6 + 3 * (len(names) - 1)))
    motion[:, :3] = offsets[0] + rng.normal(0, 5, (frames, 3))
    motion[0, :3] = offsets[0]
    hinges = {"LeftLeg": (2, 1), "RightLeg": (2, 1), "LeftForeArm": (1, -1), "RightForeArm": (1, 1)}
    for j, name in enumerate(names):
        if name in CMU_NAMES.values() and name not in still:
            start = 3 if j == 0 else 3 + 3 * j
            if name in hinges:  # knees and elbows bend about their axes (x; -y and y), the rig's own axes here
                column, sign = hinges[name]
                motion[1:, start + column] = sign * rng.uniform(10, 70, frames - 1)
            else:
                motion[1:, start:start + 3] = rng.uniform(-40, 40, (frames - 1, 3))
    path = write_bvh(tmp_path / "cmu_rig.bvh", names, parents, np.array(offsets), channels, motion, 1 / 120)
    return path


def _weird_rig(tmp_path, frames: int = 5, seed: int = 1):
    """A z-up, metre rig with random joint orients: its zero pose is scrambled, frame 0 is a T-pose; later
    frames turn every joint randomly but the spine and trunk bones (rigid) and the knees and elbows (about
    their hinge axes).

    Joint names are custom (``j_<smpl name>``), so a user map is needed.
    """
    rng = np.random.default_rng(seed)
    world = NEUTRAL_REST_JOINTS @ BODY_TO_WORLD.T  # T-pose standing in a z-up world
    orient = Rotation.random(22, random_state=seed).as_matrix()  # global joint frames in the T-pose
    offsets = world.copy()
    for j in range(1, 22):
        offsets[j] = orient[PARENTS[j]].T @ (world[j] - world[PARENTS[j]])
    order = "YXZ"
    channels = [("Xposition", "Yposition", "Zposition") + tuple(f"{a}rotation" for a in order)] + \
        [tuple(f"{a}rotation" for a in order)] * 21
    motion = np.zeros((frames, 3 + 66))
    motion[:, :3] = world[0] + rng.normal(0, 0.05, (frames, 3))
    hinges = {4: (1.0, 0.0, 0.0), 5: (1.0, 0.0, 0.0), 18: (0.0, -1.0, 0.0), 19: (0.0, 1.0, 0.0)}
    for t in range(frames):
        world_rot = np.empty((22, 3, 3))  # each joint's world rotation away from the T-pose
        for j in range(22):
            if j in (3, 6, 9, 12, 13, 14):  # spine and trunk bones rigid (see test_cmu_tpose_rig)
                smpl_local = np.eye(3)
            elif j in hinges:  # knees and elbows bend about their axis
                smpl_local = Rotation.from_rotvec(rng.uniform(0.2, 1.2) * np.array(hinges[j])).as_matrix()
            else:
                smpl_local = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
            world_local = BODY_TO_WORLD @ smpl_local @ BODY_TO_WORLD.T
            world_rot[j] = world_local if j == 0 else world_rot[PARENTS[j]] @ world_local
        glob = orient if t == 0 else world_rot @ orient
        local = [glob[0]] + [glob[PARENTS[j]].T @ glob[j] for j in range(1, 22)]
        motion[t, 3:] = Rotation.from_matrix(np.array(local)).as_euler(order, degrees=True).ravel()
    names = [f"j_{n}" for n in JOINT_NAMES]
    path = write_bvh(tmp_path / "weird_rig.bvh", names, list(PARENTS), offsets, channels, motion, 1 / 30)
    return path, {n: f"j_{n}" for n in JOINT_NAMES}


def _angles_deg(motion: Motion) -> np.ndarray:
    return np.degrees(np.linalg.norm(motion.poses, axis=-1))


def _fk_error(motion: Motion, path, joint_map=None) -> np.ndarray:
    pos, _ = motion.forward_kinematics()
    ref = bvh_global_positions(path, joint_map)
    ok = ~np.isnan(ref[0, :, 0])
    return np.linalg.norm(pos[:, ok] - ref[:, ok], axis=-1)


TRUNK_STILL = ("LowerBack", "Spine", "Spine1", "Neck", "LeftShoulder", "RightShoulder")


def test_cmu_tpose_rig(tmp_path):
    # The spine and the trunk bones do not bend: their rest comes from the clip (the spine's even split is
    # fitted to its positions, the neck's and collars' rest bone is their median), here the T-pose.
    path = _cmu_rig(tmp_path, still=TRUNK_STILL)
    assert detect_joint_map(parse_bvh(path).names)[0] == "cmu"
    motion = retarget_bvh(path, fps=120, keep_height=True)
    assert motion.num_frames == 6 and motion.fps == 120
    # Frame 0 is the T-pose: the joints fixed by their geometry (pelvis: hip line + spine; spine3: neck +
    # collars) are at rest, the root is upright facing +y; every bone points along its rest direction
    # (single-bone joints keep a twist set by the clip, see test_rerig.py).
    local = motion.local_rotmats()
    _, glob = motion.forward_kinematics()
    assert np.degrees(geodesic_angle_np(glob[0, 9], glob[0, 0])) < 1e-4
    assert np.degrees(geodesic_angle_np(local[0, 0], BODY_TO_WORLD)) < 2.0
    for j in range(1, 22):
        bone = NEUTRAL_REST_JOINTS[j] - NEUTRAL_REST_JOINTS[PARENTS[j]]
        bone /= np.linalg.norm(bone)
        moved = glob[0, PARENTS[j]] @ bone
        assert np.degrees(np.arccos(np.clip(moved @ (glob[0, 0] @ bone), -1, 1))) < 0.01, JOINT_NAMES[j]
    # Rest joints: the rig's own geometry, which here is the neutral rest.
    np.testing.assert_allclose(motion.skeleton.bone_lengths, Skeleton.neutral().bone_lengths, atol=1e-6)
    np.testing.assert_allclose(motion.rest_joints, NEUTRAL_REST_JOINTS, atol=1e-6)
    assert _fk_error(motion, path).max() < 1e-6


def test_mixamo_prefix_and_other_rigs_are_detected():
    mixamo = ["mixamorig:" + n for n in ("Hips", "Spine", "Spine1", "Spine2", "Neck", "Head", "LeftShoulder",
                                         "LeftArm", "LeftForeArm", "LeftHand", "RightShoulder", "RightArm",
                                         "RightForeArm", "RightHand", "LeftUpLeg", "LeftLeg", "LeftFoot",
                                         "RightUpLeg", "RightLeg", "RightFoot")]
    name, mapping = detect_joint_map(mixamo)
    assert name == "mixamo" and mapping["spine3"] == "mixamorig:Spine2" and "left_foot" not in mapping
    assert detect_joint_map(list(CMU_NAMES.values()) + ["Neck1", "LHipJoint"])[0] == "cmu"
    cc = ["CC_Base_BoneRoot", "CC_Base_Hip", "CC_Base_Pelvis", "CC_Base_Waist", "CC_Base_Spine01", "CC_Base_Spine02",
          "CC_Base_NeckTwist01", "CC_Base_Head"] + [f"CC_Base_{s}_{b}" for s in "LR" for b in (
              "Thigh", "Calf", "Foot", "ToeBase", "Clavicle", "Upperarm", "Forearm", "Hand", "UpperarmTwist01")]
    assert detect_joint_map(cc)[0] == "character_creator"
    assert detect_joint_map(list(JOINT_NAMES))[0] == "smpl"


def test_mixamo_prefixed_file(tmp_path):
    """A Mixamo file (names prefixed, spine levels named differently from CMU) by detection or by name."""
    cmu = parse_bvh(_cmu_rig(tmp_path))
    rename = {"LowerBack": "Spine", "Spine": "Spine1", "Spine1": "Spine2"}
    names = ["mixamorig:" + rename.get(n, n) for n in cmu.names]
    path = write_bvh(tmp_path / "mixamo.bvh", names, cmu.parents, cmu.offsets, cmu.channels, cmu.motion,
                     cmu.frame_time)
    detected = retarget_bvh(path, fps=120)
    by_name = retarget_bvh(path, joint_map="mixamo", fps=120)
    reference = retarget_bvh(cmu.path, fps=120)
    np.testing.assert_allclose(detected.poses, reference.poses, atol=1e-9)
    np.testing.assert_allclose(by_name.poses, reference.poses, atol=1e-9)


def test_unknown_rig_lists_what_was_expected(tmp_path):
    names = ["root", "a", "b"]
    path = write_bvh(tmp_path / "odd_rig.bvh", names, [-1, 0, 1], np.eye(3), [ROOT_CH, ROT_CH, ROT_CH],
                     np.zeros((2, 12)), 0.01)
    with pytest.raises(RetargetError) as err:
        retarget_bvh(path)
    msg = str(err.value)
    assert "odd_rig.bvh" in msg and "unknown rig" in msg
    assert "LeftUpLeg" in msg and "UpperLeg_L" in msg and "CC_Base_L_Thigh" in msg and "root, a, b" in msg


def test_user_map_errors(tmp_path):
    path = _cmu_rig(tmp_path, frames=2)
    with pytest.raises(RetargetError, match="cmu_rig.bvh.*unknown SMPL joint name.*'hand'"):
        retarget_bvh(path, joint_map={**CMU_NAMES, "hand": "LeftHand"})
    with pytest.raises(RetargetError, match="cmu_rig.bvh.*'NoSuchJoint'.*not in the file"):
        retarget_bvh(path, joint_map={**CMU_NAMES, "left_wrist": "NoSuchJoint"})
    partial = {k: v for k, v in CMU_NAMES.items() if k != "left_knee"}
    with pytest.raises(RetargetError, match="lacks required SMPL joint.*left_knee"):
        retarget_bvh(path, joint_map=partial)


def test_unit_and_up_errors(tmp_path):
    path = _cmu_rig(tmp_path, frames=2)
    with pytest.raises(RetargetError, match="unit must be"):
        retarget_bvh(path, unit="furlong")
    bvh = parse_bvh(path)
    tiny = write_bvh(tmp_path / "tiny_rig.bvh", bvh.names, bvh.parents, bvh.offsets * 1e-4, bvh.channels,
                     bvh.motion * np.r_[np.full(3, 1e-4), np.ones(bvh.motion.shape[1] - 3)], bvh.frame_time)
    with pytest.raises(RetargetError, match="tiny_rig.bvh: cannot detect the unit"):
        retarget_bvh(tiny)


def test_weird_orients_tpose_in_channels(tmp_path):
    path, mapping = _weird_rig(tmp_path)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the scrambled zero pose is not used: no warning
        motion = retarget_bvh(path, joint_map=mapping, fps=30, keep_height=True)
    assert _fk_error(motion, path, mapping).max() < 1e-6
    # The knees and elbows bend about their flexion axes (the limbs' twist comes from them).
    local = motion.local_rotmats()
    for j in (4, 5, 18, 19):
        rotvec = Rotation.from_matrix(local[1:, j]).as_rotvec()
        axis = np.asarray(HINGE_FLEXION_AXES[JOINT_NAMES[j]])
        assert np.degrees(np.arccos(rotvec @ axis / np.linalg.norm(rotvec, axis=-1))).max() < 0.5, JOINT_NAMES[j]
    # The same clip on a rig with identity joint frames (zero pose = T-pose) gives the same motion.
    bvh = parse_bvh(path)  # joints in file (depth-first) order
    world = (NEUTRAL_REST_JOINTS @ BODY_TO_WORLD.T)[[JOINT_NAMES.index(n[2:]) for n in bvh.names]]
    glob = bvh.global_transforms()[0] @ np.swapaxes(bvh.global_transforms()[0][:1], -1, -2)  # frame 0: T-pose
    parents = bvh.parents
    plain = [Rotation.from_matrix(glob[:, 0]).as_euler("ZYX", degrees=True)] + [
        Rotation.from_matrix(np.swapaxes(glob[:, parents[j]], -1, -2) @ glob[:, j]).as_euler("ZYX", degrees=True)
        for j in range(1, 22)]
    offsets = world - world[[0, *parents[1:]]]
    offsets[0] = world[0]
    channels = [("Xposition", "Yposition", "Zposition") + ROT_CH] + [ROT_CH] * 21
    columns = np.concatenate([bvh.motion[:, :3], np.concatenate(plain, axis=1)], axis=1)
    plain_path = write_bvh(tmp_path / "plain_rig.bvh", bvh.names, bvh.parents, offsets, channels, columns,
                           bvh.frame_time)
    again = retarget_bvh(plain_path, joint_map=mapping, fps=30, keep_height=True)
    assert np.degrees(geodesic_angle_np(again.local_rotmats(), motion.local_rotmats())).max() < 0.01
    # A stored calibration (a map's "tpose", made on frame 0) makes frame 0 the rest pose.
    map_file = tmp_path / "weird_map.json"
    map_file.write_text(json.dumps({"joints": mapping, "tpose": calibrate_tpose(path, mapping)}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stored = retarget_bvh(map_file.parent / "weird_rig.bvh", joint_map=map_file, fps=30, keep_height=True)
    # The limbs' twist is their knee's or elbow's hinge axis (so the map's rest, which faces 1 deg off the
    # rig's because the neutral hip line is not level, turns them by about that); the rest is exact.
    angles = _angles_deg(stored)[0]
    assert angles[list(LIMBS)].max() < 2.0
    assert np.delete(angles, [0, *LIMBS]).max() < 0.01  # the file rounds to 1e-6
    assert _fk_error(stored, path, mapping).max() < 1e-6


def test_spine2_missing_is_inserted(tmp_path):
    path = _cmu_rig(tmp_path, still=("Spine",))
    mapping = {k: v for k, v in CMU_NAMES.items() if k != "spine2"}
    motion = retarget_bvh(path, joint_map=mapping, fps=120, keep_height=True)
    rest = motion.rest_joints
    # spine2 lies on the segment spine1 -> spine3 ...
    a, b = rest[6] - rest[3], rest[9] - rest[3]
    assert np.linalg.norm(np.cross(a, b)) < 1e-9 and 0 < a @ b < b @ b
    # ... and the spine's total rotation (pelvis -> spine3, the source's) is split evenly over spine1-3.
    local = motion.local_rotmats()
    assert np.degrees(geodesic_angle_np(local[:, 3], local[:, 6])).max() < 1e-4
    assert np.degrees(geodesic_angle_np(local[:, 6], local[:, 9])).max() < 1e-4
    _, glob = motion.forward_kinematics()
    src_rot = parse_bvh(path).global_transforms()[0]
    chest, hips = parse_bvh(path).names.index("Spine1"), parse_bvh(path).names.index("Hips")
    ours = np.swapaxes(glob[:, 0], -1, -2) @ glob[:, 9]
    theirs = np.swapaxes(src_rot[:, hips], -1, -2) @ src_rot[:, chest]  # the rig's frames are the T-pose's
    assert np.degrees(geodesic_angle_np(ours, theirs)).max() < 1e-4
    # Legs and the root keep the source's joint positions exactly; the upper body moves with the spine split.
    pos, _ = motion.forward_kinematics()
    err = np.linalg.norm(pos - bvh_global_positions(path, mapping), axis=-1)  # NaN for spine2
    lower = [0, 1, 2, 4, 5, 7, 8, 10, 11]
    assert err[:, lower].max() < 1e-6 and np.nanmax(err) < 0.15, np.nanmax(err, axis=0)


def test_export_import_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    t = 12
    poses = rng.normal(0, 0.4, (t, 22, 3))
    poses[:, 0] = (Rotation.from_rotvec(rng.normal(0, 0.5, (t, 3))) * Rotation.from_matrix(BODY_TO_WORLD)).as_rotvec()
    rest = NEUTRAL_REST_JOINTS * 1.07 + rng.normal(0, 0.005, (22, 3))
    motion = Motion(poses, rng.normal(0, 0.05, (t, 3)), rest, 30.0, "synthetic")  # under 30 m/s, a body's speed
    path = export_bvh(motion, tmp_path / "exported.bvh")
    assert detect_joint_map(parse_bvh(path).names)[0] == "smpl"
    back = retarget_bvh(path, fps=30, keep_height=True)
    assert back.num_frames == t and back.fps == 30
    assert np.degrees(geodesic_angle_np(back.local_rotmats(), motion.local_rotmats())).max() < 0.1
    pos, _ = motion.forward_kinematics()
    pos_back, _ = back.forward_kinematics()
    assert np.abs(pos_back - pos).max() < 1e-3
    np.testing.assert_allclose(back.rest_joints, rest, atol=1e-6)


@pytest.mark.shared
def test_real_clips_meet_the_quality_bar(bandai_bvh_dir):
    clips = sorted(bandai_bvh_dir.glob("*.bvh"))
    assert len(clips) == 5
    rng = np.random.default_rng(0)
    for path in clips:
        motion = retarget_bvh(path, fps=30, keep_height=True)
        err = _fk_error(motion, path)
        assert err.mean() < 0.01 and np.percentile(err, 99) < 0.03, path.name
        _, rot = motion.forward_kinematics()
        bvh = parse_bvh(path)
        src_rot, _ = bvh.global_transforms()
        i, j = rng.integers(0, motion.num_frames, (2, 300))
        for smpl, name in ((15, "Head"), (20, "Hand_L"), (21, "Hand_R")):
            k = bvh.names.index(name)
            ours = geodesic_angle_np(rot[i, smpl], rot[j, smpl])
            theirs = geodesic_angle_np(src_rot[i, k], src_rot[j, k])
            diff = np.degrees(np.abs(ours - theirs))
            if smpl == 15:
                assert diff.max() < 2.0, (path.name, name)
            else:  # a hand beyond the wrist's range turns back into it (a few frames, by at most ~12 deg each)
                assert np.median(diff) < 1.0 and diff.max() < 25.0, (path.name, name, diff.max())
        assert 1.3 < motion.skeleton.height < 1.9  # a plausible adult
    # The rig's stored calibration was made on this standing frame: upright pelvis, trunk near rest (the
    # spine's split and the neck's median bone come from the clip).
    motion = retarget_bvh(bandai_bvh_dir / "dataset-2_walk_normal_001.bvh", fps=30)
    assert _angles_deg(motion)[0, [3, 6, 9, 12, 15]].max() < 5.0
    up = motion.local_rotmats()[0, 0] @ [0.0, 1.0, 0.0]
    assert up[2] > np.cos(np.radians(1.0))


def test_malformed_joint_map_files_raise_retarget_errors(tmp_path):
    good = json.loads((Path(retarget.MAPS_DIR) / "cmu.json").read_text())
    deep = b'{"joints": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    cases = {
        "latin1.json": (b'{"pelvis": "H\xfcfte"}', r"not UTF-8 text \(byte 13\)"),
        "deep.json": (deep, "nested too deep"),
        "int.json": (b'{"pelvis": 1}', r"joint 'pelvis' maps to 1; each SMPL joint maps to a source joint's name"),
        "list.json": (b'[1, 2]', "a joint map must be a JSON object .* got list"),
        "joints.json": (b'{"joints": "Hips"}', "joints must be an object .* got str"),
        "unknown.json": (b'{"pelvis": "Hips", "tail": "Tail"}', r"unknown SMPL joint name\(s\) \['tail'\]"),
        "tpose_str.json": (json.dumps({**good, "tpose": "upright"}).encode(), "tpose must be null"),
        "tpose_huge.json": (json.dumps({**good, "tpose": {"hip": [1e308, 0, 0]}}).encode(),
                            "tpose of 'hip' must be a rotation vector"),
        "tpose_nan.json": (json.dumps({**good, "tpose": {"hip": [float("nan"), 0, 0]}}).encode(), "tpose of 'hip'"),
        "tpose_short.json": (json.dumps({**good, "tpose": {"hip": [1, 2]}}).encode(), "tpose of 'hip'"),
        "tpose_bool.json": (json.dumps({**good, "tpose": {"hip": [True, 0, 0]}}).encode(), "tpose of 'hip'"),
        "name.json": (json.dumps({**good, "name": ["x"]}).encode(), "name must be a string"),
        "digits.json": (b'{"pelvis": ' + b"9" * 5000 + b"}", "cannot read joint map JSON"),
    }
    for name, (content, message) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(RetargetError, match=re.escape(str(tmp_path / name)) + ": .*" + message) as info:
            load_joint_map(tmp_path / name)
        assert len(str(info.value)) < 500
    path = _cmu_rig(tmp_path, frames=2)
    with pytest.raises(RetargetError, match=r"cmu_rig\.bvh: joint map 'user': joint 'pelvis' maps to 1"):
        retarget_bvh(path, joint_map={**CMU_NAMES, "pelvis": 1})
    with pytest.raises(RetargetError, match=r"int\.json: joint 'pelvis' maps to 1"):
        retarget_bvh(path, joint_map=str(tmp_path / "int.json"))


@pytest.mark.shared
def test_real_bandai_clips_import_within_the_joint_ranges(bandai_bvh_dir):
    """After the repair (``data/repair.py``) no joint of the five mixed Bandai clips is more than 5 deg beyond
    the humanoid's range, but on a few frames of a run's ankles (0.11 % of frames over every 8th clip of the
    set, 13 % on the worst run; ``docs/retargeting.md``)."""
    over = {}
    for path in sorted(bandai_bvh_dir.glob("*.bvh")):
        excess = joint_range_excess_deg(retarget_bvh(path, fps=30).local_rotmats())
        over[path.stem] = float((excess > 5.0).any(1).mean())
        if "run" not in path.stem:
            assert excess.max() < 5.0, (path.stem, JOINT_NAMES[int(excess.max(0).argmax())])
    assert over["dataset-2_run_active_001"] < 0.15 and np.mean(list(over.values())) < 0.03, over


@pytest.mark.shared
def test_acrnn_daz_clips_import_with_no_flags_within_the_joint_ranges(acrnn_bvh_dir):
    """The acRNN CMU clips (Daz rig: hip, abdomen, chest, neck, head, l/rShldr, ...; two spine segments, no toe
    joint) import with no flags; ``fps_in`` reads the salsa clip at its true 60 Hz (its header says 120)."""
    from avatarposer.data.floor import planted_heel_toe_difference
    from avatarposer.geometry.skeleton import joint_range_excess_deg

    for clip, fps_in in (("martial/05.bvh", None), ("salsa/03.bvh", 60.0)):
        path = acrnn_bvh_dir / clip
        bvh = parse_bvh(path)
        assert detect_joint_map(bvh.names)[0] == "daz" and bvh.fps == pytest.approx(120, abs=0.01)
        motion = retarget_bvh(path, fps=30, fps_in=fps_in)
        assert motion.duration == pytest.approx((bvh.num_frames - 1) / (fps_in or 120), abs=0.05)
        local = motion.local_rotmats()
        for a, b in ((3, 6), (6, 9)):  # the two source segments' rotation split evenly over spine1-3
            assert np.degrees(geodesic_angle_np(local[:, a], local[:, b])).max() < 1e-4
        excess = joint_range_excess_deg(local)
        trunk = [3, 6, 9, 12, 13, 14, 15, 1, 2, 4, 5, 18, 19]  # spine, neck, collars, head, hips, knees, elbows
        assert excess[:, trunk].max() < 5.0, (clip, JOINT_NAMES[trunk[int(excess[:, trunk].max(0).argmax())]])
        assert (excess > 5.0).any(1).mean() < 0.01, clip  # (0.0 on both; 8.2 % over the whole acRNN set)
        assert np.abs(planted_heel_toe_difference(motion)).max() < 0.005, clip  # planted feet lie flat
        assert 1.4 < motion.skeleton.height < 2.0
