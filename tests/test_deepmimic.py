"""DeepMimic motion files: the reader and writer on the real clips of ../shared, typed errors and fuzzing.

The real clips (``deepmimic-motions.tar.xz``, 79 clips) are extracted once per session into a temporary
folder and each is read once per module (``real``). Checks on every frame of every clip: forward
kinematics against the character's own, the humanoid's joint ranges (``mjcf.joint_ranges_deg``) and
the even spine split; export round trips on a few.
"""
from __future__ import annotations

import json
import math
import os
import tarfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from scipy.spatial.transform import Rotation

from avatarposer.cli import main
from avatarposer.data.dataset import build_dataset, load_motion_file
from avatarposer.data.deepmimic import (HUMANOID3D, MAPPED_JOINTS, POSITION_MAP, DeepMimicError, clip_rate,
                                        deepmimic_rest_joints, humanoid3d, is_deepmimic_file, load_deepmimic,
                                        load_deepmimic_character, read_deepmimic_frames, save_deepmimic)
from avatarposer.data.floor import floor_height, sole_points
from avatarposer.data.motion import Motion
from avatarposer.data.repair import twist_angle
from avatarposer.geometry.skeleton import BODY_TO_WORLD, JOINT_NAMES, check_rest_plausible
from avatarposer.data.synthetic import synthetic_motion
from mjcf import joint_ranges_deg

ARCHIVE = "deepmimic-motions.tar.xz"
NUM_CLIPS = 79
LEGS = tuple(JOINT_NAMES.index(n) for n in ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee",
                                            "left_ankle", "right_ankle"))
UPPER = tuple(j for j in MAPPED_JOINTS if j not in LEGS)  # neck, shoulders, elbows, wrists: above the spine split
SPLIT_CHEST_DEG = 40.0  # chest rotations up to this keep the upper body within 1 cm of the character's
# Joints whose rotation the mapping constructs (split, identity); the others are the source's, re-expressed.
CONSTRUCTED = ("spine1", "spine2", "spine3", "neck", "head", "left_collar", "right_collar", "left_wrist",
               "right_wrist", "left_foot", "right_foot")


@pytest.fixture(scope="session")
def deepmimic_root(shared_dir, tmp_path_factory) -> Path:
    """The extracted archive's ``deepmimic-motions`` folder (motions/, characters/), outside the project."""
    archive = shared_dir / "data" / ARCHIVE
    if not archive.is_file():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"{archive} is missing")
        pytest.skip(f"{archive} is missing")
    folder = tmp_path_factory.mktemp("deepmimic")
    with tarfile.open(archive, "r:xz") as tar:
        tar.extractall(folder, filter="data")
    return folder / "deepmimic-motions"


@pytest.fixture(scope="module")
def real(deepmimic_root) -> dict[str, tuple]:
    """Every real clip: relative name -> (parsed frames, Motion), with the file's own character."""
    character = load_deepmimic_character(deepmimic_root / "characters" / "humanoid3d.txt")
    out = {}
    for path in sorted((deepmimic_root / "motions").rglob("*.txt")):
        out[path.relative_to(deepmimic_root / "motions").as_posix()] = (
            read_deepmimic_frames(path, character), load_deepmimic(path, character), path)
    return out


def _same_times(clip, motion) -> np.ndarray:
    """Frame indices where the motion's frame is the clip's: all, unless the clip was resampled (the roll:
    those before its long frame)."""
    if clip_rate(clip.times)[1]:
        return np.arange(len(clip.times))
    times = np.arange(motion.num_frames) / motion.fps
    n = min(len(times), len(clip.times))
    return np.flatnonzero(np.abs(times[:n] - clip.times[:n]) < 1e-4)


def _at_clip_times(clip, motion) -> tuple[np.ndarray, np.ndarray]:
    """The clip's frames within the motion's time span and (F,22,3) [m] the motion's world joints at their times
    (C2 splines, where the clip was resampled)."""
    if clip_rate(clip.times)[1]:
        return np.arange(len(clip.times)), motion.forward_kinematics()[0]
    frames = np.flatnonzero(clip.times <= (motion.num_frames - 1) / motion.fps + 1e-9)
    return frames, motion.at_times(clip.times[frames], motion.fps).forward_kinematics()[0]


def _hinge_angle(clip, name: str) -> np.ndarray:
    """(T,) [rad] a revolute joint's angle about z, from its parsed quaternions."""
    q = clip.local_quaternions[:, humanoid3d().index(name)]
    return 2 * np.arctan2(q[:, 3], q[:, 0])


# ----------------------------------------------------------------- real clips ---

@pytest.mark.shared
def test_character_file_is_the_embedded_humanoid3d(deepmimic_root):
    character = load_deepmimic_character(deepmimic_root / "characters" / "humanoid3d.txt")
    table = humanoid3d()
    assert character.names == table.names and character.parents == table.parents and character.types == table.types
    np.testing.assert_array_equal(character.offsets, table.offsets)
    for got, want in zip(character.limits, table.limits):
        np.testing.assert_array_equal(got, want)
    assert character.sole_depth == pytest.approx(0.05) and character.frame_width == 44


@pytest.mark.slow
@pytest.mark.shared
def test_every_clip_loads_at_its_rate(real):
    assert len(real) == NUM_CLIPS
    rates = {}
    for name, (clip, motion, _) in real.items():
        assert np.isfinite(motion.forward_kinematics()[0]).all()
        rates[name] = motion.fps
        if name != "humanoid3d_roll.txt":
            assert motion.num_frames == len(clip.times), name
    assert set(rates.values()) == {16.0, 24.0, 30.0, 60.0, 120.0}
    assert rates["humanoid3d_walk.txt"] == 30 and rates["sie/sie_humanoid3d_run_left00.txt"] == 120
    # The roll has one frame of twice the duration: resampled to 60 Hz over the same 2.03 s.
    clip, roll, _ = real["humanoid3d_roll.txt"]
    assert clip_rate(clip.times) == (60.0, False)
    assert roll.fps == 60 and roll.num_frames == int(clip.times[-1] * 60 + 1e-6) + 1


@pytest.mark.shared
def test_columns_are_read_in_the_documented_order(real):
    clip, _, path = real["humanoid3d_walk.txt"]
    row = json.loads(path.read_text())["Frames"][5]
    np.testing.assert_allclose(clip.times[6] - clip.times[5], row[0])
    np.testing.assert_allclose(clip.root_position[5], row[1:4])
    ch = humanoid3d()
    for name, col in (("root", 4), ("chest", 8), ("right_ankle", 21), ("left_shoulder", 39)):
        q = np.array(row[col:col + 4]) / np.linalg.norm(row[col:col + 4])
        assert abs(abs(np.dot(clip.local_quaternions[5, ch.index(name)], q)) - 1) < 1e-9, name
    for name, col in (("right_knee", 20), ("right_elbow", 29), ("left_knee", 34), ("left_elbow", 43)):
        assert _hinge_angle(clip, name)[5] == pytest.approx(row[col], abs=1e-9), name


@pytest.mark.shared
def test_world_joints_match_the_characters_own_kinematics(real):
    """Pelvis and legs exactly; neck, shoulders and arms within 1 cm while the chest turns <= 40 deg (the
    three-joint spine cannot follow a one-joint chest exactly: 3.6 cm at the sideflip's 82 deg)."""
    ch = humanoid3d()
    worst_upper = 0.0
    for name, (clip, motion, _) in real.items():
        frames, ours = _at_clip_times(clip, motion)
        theirs = clip.forward_kinematics(ch)[0][frames] @ BODY_TO_WORLD.T  # y-up -> z-up
        error = np.stack([np.linalg.norm(ours[:, JOINT_NAMES.index(s)] - theirs[:, ch.index(d)], axis=-1)
                          for s, d in POSITION_MAP.items()], 1)  # (T, 14) [m]
        legs = [k for k, s in enumerate(POSITION_MAP) if JOINT_NAMES.index(s) in LEGS]
        upper = [k for k in range(len(POSITION_MAP)) if k not in legs]
        assert error[:, legs].max() < (1e-4 if clip_rate(clip.times)[1] else 0.01), name  # the roll: resampled
        chest = np.degrees(np.linalg.norm(Rotation.from_quat(clip.local_quaternions[frames, 1], scalar_first=True)
                                          .as_rotvec(), axis=-1))
        small = chest <= SPLIT_CHEST_DEG
        assert error[small][:, upper].max(initial=0.0) < 0.01, name
        assert error[:, upper].max() < 0.04, name
        worst_upper = max(worst_upper, error[:, upper].max())
    assert worst_upper > 0.02  # the sideflip's bend shows: the check above is not vacuous


@pytest.mark.shared
def test_walks_start_with_the_feet_on_the_floor(real):
    for name in ("humanoid3d_walk.txt", "long/humanoid3d_long_walk1.txt", "long/humanoid3d_long_walk2.txt",
                 "humanoid3d_zombie_walk.txt", "sie/sie_humanoid3d_run_forward00.txt"):
        _, motion, path = real[name]
        pos, rot = motion.forward_kinematics()
        lowest = sole_points(pos[:1], rot[:1], motion.rest_joints)[0, :, 2].min()
        assert -0.02 < lowest < 0.02, (name, lowest)  # the file's height: DeepMimic's ground is z = 0
    assert abs(floor_height(load_motion_file(real["humanoid3d_walk.txt"][2], fps=30))) < 1e-3  # data import


@pytest.mark.shared
def test_axes_keep_amass_semantics(real):
    """The walk heads along DeepMimic's +x (world +x), facing its way, left hip on its left, head up."""
    _, motion, _ = real["humanoid3d_walk.txt"]
    pos, rot = motion.forward_kinematics()
    travel = pos[-1, 0] - pos[0, 0]
    assert travel[0] > 0.5 and abs(travel[1]) < 0.2 * travel[0]
    forward = rot[:, 0] @ np.array([0.0, 0.0, 1.0])  # the body's +z
    assert (forward[:, 0] > 0.9).all()
    assert ((pos[:, 1] - pos[:, 2]) @ np.array([0.0, 1.0, 0.0]) > 0.1).all()  # left hip towards world +y
    assert (pos[:, 15, 2] > pos[:, 0, 2] + 0.3).all()


def _excess_deg(rotations: Rotation, ranges: np.ndarray) -> np.ndarray:
    """(T,) [deg] how far (T,) local rotations lie beyond (3,2) XYZ Euler ranges (the nearer of both solutions)."""
    a = rotations.as_euler("XYZ", degrees=True)
    b = (a + [180, 0, 180]) * [1, -1, 1] + [0, 180, 0]
    b = (b + 180) % 360 - 180

    def beyond(e):
        return np.maximum(np.maximum(ranges[:, 0] - e, 0), np.maximum(e - ranges[:, 1], 0)).max(-1)

    return np.minimum(beyond(a), beyond(b))


_B = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # body frame -> humanoid3d frame
_DOWN = {"left": Rotation.from_euler("z", -90, degrees=True).as_matrix(),
         "right": Rotation.from_euler("z", 90, degrees=True).as_matrix()}


def _source_rotation(clip, joint: str) -> Rotation:
    """The file's rotation of a one-to-one joint in the SMPL frame, written out independently of the reader:
    ``F_parent^T R F`` with ``F = B`` (trunk, legs) or ``B T`` (arms: the T-pose turned down)."""
    ch = humanoid3d()
    side = joint.split("_")[0]
    frame = _B @ _DOWN[side] if joint.endswith(("shoulder", "elbow")) else _B
    parent = _B @ _DOWN[side] if joint.endswith("elbow") else _B
    r = Rotation.from_quat(clip.local_quaternions[:, ch.index(joint)], scalar_first=True).as_matrix()
    return Rotation.from_matrix(parent.T @ r @ frame)


@pytest.mark.shared
def test_joint_ranges_and_even_spine_split(real):
    """No constructed joint leaves the humanoid's ranges by more than 5 deg on any frame; the one-to-one
    joints do only where the file's own rotation does (a knee bent 158 deg in a get-up, ankles dorsiflexed
    64 deg in a landing). Spine1-3 are one even split; knees and elbows hinges but for the twist a joint
    beyond its range hands on (``repair``): the ankle's to the knee (at most its 20 deg), the shoulder's to the
    elbow (at most 90)."""
    beyond = {}
    for name, (clip, motion, _) in real.items():
        np.testing.assert_allclose(motion.poses[:, 3], motion.poses[:, 6], atol=1e-9)
        np.testing.assert_allclose(motion.poses[:, 3], motion.poses[:, 9], atol=1e-9)
        np.testing.assert_allclose(motion.poses[:, 12], motion.poses[:, 15], atol=1e-9)
        local = motion.local_rotmats()
        for knee, ankle in ((4, 7), (5, 8)):
            shin = motion.rest_joints[ankle] - motion.rest_joints[knee]
            shin = shin / np.linalg.norm(shin)
            twist = twist_angle(local[:, knee], shin)
            assert np.degrees(np.abs(twist)).max() <= 20.0 + 1e-6, name
            swing = Rotation.from_matrix(local[:, knee] @ Rotation.from_rotvec(-twist[:, None] * shin).as_matrix())
            assert np.abs(swing.as_rotvec()[:, 1:]).max() < 1e-6  # flexion about +x only
        for shoulder, elbow in ((16, 18), (17, 19)):  # the humerus' twist the elbow may take, then its flexion
            upper = motion.rest_joints[elbow] - motion.rest_joints[shoulder]
            upper = upper / np.linalg.norm(upper)
            twist = -twist_angle(np.swapaxes(local[:, elbow], -1, -2), upper)
            assert np.degrees(np.abs(twist)).max() <= 90.0 + 1e-6, name
            flexion = Rotation.from_matrix(Rotation.from_rotvec(-twist[:, None] * upper).as_matrix() @ local[:, elbow])
            assert np.abs(flexion.as_rotvec()[:, [0, 2]]).max() < 1e-6  # about -y (left) and +y (right)
        frames = _same_times(clip, motion)
        for j, joint in enumerate(JOINT_NAMES[1:], 1):
            excess = _excess_deg(Rotation.from_rotvec(motion.poses[frames, j]), joint_ranges_deg(joint))
            if excess.max() <= 5.0:
                continue
            assert joint not in CONSTRUCTED, (name, joint, excess.max())
            source = _excess_deg(_source_rotation(clip, joint)[frames], joint_ranges_deg(joint))
            assert (excess <= source + 0.01).all(), f"{name} {joint}"
            if not joint.endswith("ankle"):  # only an ankle hands some of its excess on
                np.testing.assert_allclose(excess, source, atol=0.01, err_msg=f"{name} {joint}")
            beyond.setdefault(joint, []).append(name)
    # What the sources do: ankles (dorsiflexion), hips, shoulders and knees, in flips, dances, get-ups.
    assert set(beyond) <= {"left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
                           "left_shoulder", "right_shoulder"}
    assert "humanoid3d_getup_faceup.txt" in beyond["left_knee"] and "humanoid3d_jump.txt" in beyond["right_ankle"]
    assert not any(n.startswith("sie/") for names in beyond.values() for n in names)  # the Sony clips stay in


@pytest.mark.shared
def test_hinge_signs_follow_the_humanoids_conventions(real):
    """A DeepMimic knee bends negative about z, SMPL's positive about x; the elbows' y flexion is negative on
    the left and positive on the right (``mjcf`` ranges)."""
    clip, motion, _ = real["humanoid3d_walk.txt"]
    np.testing.assert_allclose(motion.poses[:, 4, 0], -_hinge_angle(clip, "left_knee"), atol=1e-9)
    np.testing.assert_allclose(motion.poses[:, 18, 1], -_hinge_angle(clip, "left_elbow"), atol=1e-9)
    np.testing.assert_allclose(motion.poses[:, 19, 1], _hinge_angle(clip, "right_elbow"), atol=1e-9)


@pytest.mark.shared
@pytest.mark.parametrize("name", ["humanoid3d_walk.txt", "humanoid3d_spinkick.txt", "humanoid3d_sideflip.txt",
                                  "humanoid3d_dance_b.txt", "sie/sie_humanoid3d_punch_left00.txt"])
def test_export_round_trips(real, tmp_path, name):
    """load -> save -> load reproduces the world joints (also hyperextended knees: spinkick, dance_b)."""
    _, motion, _ = real[name]
    out = save_deepmimic(motion, tmp_path / "clip.txt")
    data = json.loads(out.read_text())
    assert data["Loop"] == "none" and len(data["Frames"]) == motion.num_frames
    assert {len(row) for row in data["Frames"]} == {44} and data["Frames"][0][0] == pytest.approx(1 / motion.fps)
    back = load_deepmimic(out)
    assert back.fps == motion.fps
    error = np.linalg.norm(back.forward_kinematics()[0] - motion.forward_kinematics()[0], axis=-1)
    assert error[:, list(MAPPED_JOINTS)].max() < 1e-4 and error.max() < 1e-4


# ---------------------------------------------------------- without ../shared ---

def test_rest_skeleton_has_the_characters_bones():
    rest = deepmimic_rest_joints()
    check_rest_plausible(rest, "humanoid3d")
    bone = lambda a, b: np.linalg.norm(rest[JOINT_NAMES.index(b)] - rest[JOINT_NAMES.index(a)])
    assert bone("left_hip", "left_knee") == pytest.approx(0.421546)
    assert bone("right_knee", "right_ankle") == pytest.approx(0.40987)
    assert bone("left_shoulder", "left_elbow") == pytest.approx(0.274788)
    assert bone("right_elbow", "right_wrist") == pytest.approx(0.258947)
    assert bone("pelvis", "neck") == pytest.approx(0.236151 + 0.223894)
    # T-pose arms along +-x; spine on the root -> chest line, its mean height the chest joint's.
    np.testing.assert_allclose(rest[[18, 20], 1:], rest[[16, 16], 1:])
    assert rest[18, 0] > rest[16, 0] > 0 > rest[17, 0] > rest[19, 0]
    assert np.mean(rest[[3, 6, 9], 1]) - rest[0, 1] == pytest.approx(0.236151)
    assert rest[0, 1] < rest[3, 1] < rest[6, 1] < rest[9, 1] < rest[12, 1] < rest[15, 1]
    assert (rest[[10, 11], 2] > rest[[7, 8], 2] + 0.05).all()  # toes in front


def _angle_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    cos = np.einsum("ti,ti->t", u, v) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_synthetic_motion_exports_with_its_limbs_and_floor(tmp_path):
    """Another skeleton (neutral SMPL, its legs bent sideways at rest): knees and elbows keep their bend, the
    limbs their aim (ankles and wrists where the motion has them, up to bone proportions), the clip its floor."""
    motion = synthetic_motion("crouch", seconds=1.0, fps=30, seed=1)
    motion.save(tmp_path / "m.npz")
    assert main(["data", "export", str(tmp_path / "m.npz"), "--format", "deepmimic", "--out",
                 str(tmp_path / "m.txt")]) == 0
    back = load_deepmimic(tmp_path / "m.txt")
    assert back.num_frames == motion.num_frames and back.fps == 30
    p, q = motion.forward_kinematics()[0], back.forward_kinematics()[0]
    for a, b, c in ((1, 4, 7), (2, 5, 8), (16, 18, 20), (17, 19, 21)):  # hip, knee, ankle; shoulder, elbow, wrist
        bend = _angle_deg(p[:, b] - p[:, a], p[:, c] - p[:, b])
        np.testing.assert_allclose(_angle_deg(q[:, b] - q[:, a], q[:, c] - q[:, b]), bend, atol=1e-3)
        assert _angle_deg(p[:, c] - p[:, a], q[:, c] - q[:, a]).max() < (1.0 if a > 10 else 3.0)
    assert abs(floor_height(back) - floor_height(motion)) < 1e-3
    assert main(["data", "import", str(tmp_path / "m.txt"), "--out", str(tmp_path / "back.npz"), "--fps", "30"]) == 0
    assert Motion.load(tmp_path / "back.npz").num_frames == motion.num_frames


def test_varying_frame_durations_are_resampled(tmp_path):
    path = save_deepmimic(synthetic_motion("reach", seconds=1.0, fps=30, seed=3), tmp_path / "m.json")
    full = load_deepmimic(path)
    data = json.loads(path.read_text())
    data["Frames"] = data["Frames"][:10] + data["Frames"][11:]  # drop a frame: one duration doubles
    data["Frames"][9][0] *= 2
    path.write_text(json.dumps(data))
    back = load_deepmimic(path)
    assert back.fps == 30 and back.num_frames == full.num_frames
    np.testing.assert_allclose(back.forward_kinematics()[0][[5, 20]], full.forward_kinematics()[0][[5, 20]], atol=1e-6)
    np.testing.assert_allclose(back.forward_kinematics()[0][10], full.forward_kinematics()[0][10], atol=0.01)


def test_data_build_tells_deepmimic_files_by_content(tmp_path, capsys):
    clips = tmp_path / "clips"
    for seed, name in enumerate(("a.txt", "sub/b.json")):
        save_deepmimic(synthetic_motion("walk", seconds=0.5, fps=30, seed=seed), clips / name)
    (clips / "labels.json").write_text('{"content": "walk"}')
    (clips / "character.txt").write_text(json.dumps({"Skeleton": {"Joints": []}}))
    with tarfile.open(tmp_path / "clips.tar.gz", "w:gz") as tar:
        tar.add(clips, arcname="clips")
    for source in (clips, tmp_path / "clips.tar.gz", clips / "a.txt"):
        report = build_dataset([source], tmp_path / f"out_{source.name}", fps=30, workers=1, test_fraction=0.0)
        want = 1 if source.name == "a.txt" else 2
        assert report.manifest["counts"] == {"clips": want, "train": want, "test": 0, "test_seen": 0, "skipped": 0}
    assert main(["data", "import", str(clips / "labels.json"), "--out", str(tmp_path / "o.npz")]) == 2
    assert "unsupported motion file type '.json'" in capsys.readouterr().err


def test_is_deepmimic_file(tmp_path):
    assert is_deepmimic_file(b'\xef\xbb\xbf  {\n"Loop": "wrap",\n"Frames": [[0.1]]}')
    assert not is_deepmimic_file(b'{"Skeleton": {}}') and not is_deepmimic_file(b"a.bvh\nb.bvh\n")
    assert not is_deepmimic_file(b'["Frames"]') and not is_deepmimic_file(tmp_path / "absent.txt")


# --------------------------------------------------------------- typed errors ---

def _valid_frames(frames: int = 3) -> dict:
    row = [1 / 30, 0.0, 0.9, 0.0, 1, 0, 0, 0] + [1, 0, 0, 0] * 2 + ([1, 0, 0, 0, -0.5, 1, 0, 0, 0, 1, 0, 0, 0, 0.4] * 2)
    return {"Loop": "wrap", "Frames": [list(row) for _ in range(frames)]}


def _changed(change) -> dict:
    data = _valid_frames()
    change(data)
    return data


BAD_MOTIONS = [
    ("", "not JSON"),
    ("[1, 2]", "needs a JSON object with \"Frames\""),
    ('{"Skeleton": {"Joints": []}}', "a character file, not a motion"),
    ('{"Frames": []}', "non-empty list"),
    ('{"Frames": {"a": 1}}', "non-empty list"),
    ('{"Frames": [[1, 2, 3]]}', "frame 0 has 3 values; humanoid3d needs 44"),
    ('{"Frames": [7]}', "frame 0 has 7"),
    (json.dumps(_changed(lambda d: d["Frames"][1].__setitem__(5, True))), "frame 1: values must be numbers, got True"),
    (json.dumps(_changed(lambda d: d["Frames"][2].__setitem__(9, "0.5"))), "values must be numbers"),
    (json.dumps(_changed(lambda d: d["Frames"][0].__setitem__(3, None))), "values must be numbers, got None"),
    (json.dumps(_changed(lambda d: d["Frames"][1].__setitem__(2, math.nan))), "frame 1: NaN or inf"),
    (json.dumps(_changed(lambda d: d["Frames"][0].__setitem__(1, 1e300))), "root position beyond"),
    (json.dumps(_changed(lambda d: d["Frames"][0].__setitem__(1, 10 ** 400))), "beyond the range of a float"),
    (json.dumps(_changed(lambda d: d["Frames"][1].__setitem__(slice(8, 12), [0, 0, 0, 0]))),
     "frame 1: chest quaternion [0.0, 0.0, 0.0, 0.0] has length 0"),
    (json.dumps(_changed(lambda d: d["Frames"][0].__setitem__(0, 0.0))), "frame 0: duration 0 s is outside"),
    (json.dumps(_changed(lambda d: d["Frames"][1].__setitem__(0, -0.1))), "frame 1: duration -0.1 s"),
    (json.dumps(_changed(lambda d: d["Frames"][0].__setitem__(20, 5e3))), "right_knee angle beyond"),
    ('{"Frames": ' + "[" * 100_000 + "]" * 100_000 + "}", "nested too deeply"),
    ('{"Frames": [[' + "1" * 5000 + "]]}", "not a DeepMimic motion"),
    (b"\xff\xfe{".decode("latin-1"), "not UTF-8"),
]


@pytest.mark.parametrize("text,message", BAD_MOTIONS)
def test_malformed_motion_raises_typed_error_naming_the_file(tmp_path, text, message):
    path = tmp_path / "bad.txt"
    path.write_bytes(text.encode("latin-1") if text.startswith("\xff") else text.encode())
    with pytest.raises(DeepMimicError) as info:
        load_deepmimic(path)
    assert str(path) in str(info.value) and message in str(info.value)
    assert len(str(info.value)) < 500


def test_missing_files_and_suffix(tmp_path):
    with pytest.raises(DeepMimicError, match="no such DeepMimic motion file"):
        load_deepmimic(tmp_path / "absent.txt")
    with pytest.raises(DeepMimicError, match="no such DeepMimic character file"):
        load_deepmimic_character(tmp_path / "absent.txt")
    with pytest.raises(DeepMimicError, match="end in .txt or .json"):
        save_deepmimic(synthetic_motion("walk", seconds=0.2), tmp_path / "m.npz")


def _character(change=None) -> dict:
    joints = [{"ID": k, "Name": n, "Type": t, "Parent": p, "AttachX": o[0], "AttachY": o[1], "AttachZ": o[2],
               "AttachThetaX": 0, "AttachThetaY": 0, "AttachThetaZ": 0,
               **{f"Lim{s}{a}": v for a, lim in enumerate(lims) for s, v in zip(("Low", "High"), lim)}}
              for k, (n, p, t, o, lims) in enumerate(HUMANOID3D)]
    data = {"Skeleton": {"Joints": joints},
            "BodyDefs": [{"Name": "left_ankle", "Shape": "box", "AttachY": -0.0225, "Param1": 0.055}]}
    if change:
        change(data)
    return data


BAD_CHARACTERS = [
    (lambda d: d.pop("Skeleton"), "needs {\"Skeleton\": {\"Joints\": [...]}}"),
    (lambda d: d["Skeleton"]["Joints"].pop(), "14 joints; the humanoid3d layout has 15"),
    (lambda d: d["Skeleton"]["Joints"][4].__setitem__("Name", "shin"), "joint 4 'shin' is unknown"),
    (lambda d: d["Skeleton"]["Joints"][4].__setitem__("Type", "spherical"), "joint 'right_knee' has parent"),
    (lambda d: d["Skeleton"]["Joints"][5].__setitem__("Parent", 0), "joint 'right_ankle' has parent 'root'"),
    (lambda d: d["Skeleton"]["Joints"][5].__setitem__("Parent", 9), "must be -1 or an earlier joint's index"),
    (lambda d: d["Skeleton"]["Joints"][2].__setitem__("AttachThetaZ", 0.3), "AttachTheta) are not supported"),
    (lambda d: d["Skeleton"]["Joints"][2].__setitem__("AttachY", "0.2"), "AttachY must be a number"),
    (lambda d: d["Skeleton"]["Joints"][2].__setitem__("AttachY", 1e9), "must be finite and within 10"),
    (lambda d: d["Skeleton"]["Joints"][9].__setitem__("Name", "left_knee"), "is repeated"),
    (lambda d: d["BodyDefs"][0].__setitem__("AttachY", 1.0), "puts the sole"),
]


@pytest.mark.parametrize("change,message", BAD_CHARACTERS)
def test_malformed_character_raises_typed_error(tmp_path, change, message):
    path = tmp_path / "character.txt"
    path.write_text(json.dumps(_character(change)))
    with pytest.raises(DeepMimicError) as info:
        load_deepmimic_character(path)
    assert str(path) in str(info.value) and message in str(info.value)


def test_character_file_overrides_bone_lengths(tmp_path):
    path = tmp_path / "tall.txt"
    path.write_text(json.dumps(_character(lambda d: d["Skeleton"]["Joints"][4].__setitem__("AttachY", -0.5))))
    motion_path = tmp_path / "m.txt"
    motion_path.write_text(json.dumps(_valid_frames()))
    default, tall = load_deepmimic(motion_path), load_deepmimic(motion_path, path)
    thigh = lambda m: np.linalg.norm(m.rest_joints[5] - m.rest_joints[2])
    assert thigh(default) == pytest.approx(0.421546) and thigh(tall) == pytest.approx(0.5)
    assert main(["data", "import", str(motion_path), "--character", str(path), "--out", str(tmp_path / "o.npz"),
                 "--keep-height"]) == 0
    assert thigh(Motion.load(tmp_path / "o.npz")) == pytest.approx(0.5)


# --------------------------------------------------------------------- fuzzing ---

FUZZ = settings(max_examples=200, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
JSON_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30), st.text(max_size=3),
                        st.sampled_from([0.0, -1.0, 1e-3, 0.5, 1.0, 30.0, 1e3, 1e300, -1e300]),
                        st.lists(st.floats(-2, 2), max_size=3))


@FUZZ
@given(st.data())
def test_reader_never_crashes(tmp_path, data):
    """Mutated valid files (values replaced, rows dropped or cut, bytes truncated or flipped) read or raise
    DeepMimicError naming the file; what is read has finite forward kinematics."""
    d = _valid_frames(data.draw(st.integers(1, 4)))
    rows = d["Frames"]
    for _ in range(data.draw(st.integers(0, 3))):
        how = data.draw(st.sampled_from(("value", "value", "value", "cut", "drop", "key")))
        k = data.draw(st.integers(0, len(rows) - 1)) if rows else 0
        if how == "value" and rows and rows[k]:
            rows[k][data.draw(st.integers(0, len(rows[k]) - 1))] = data.draw(JSON_VALUES)
        elif how == "cut" and rows:
            rows[k] = rows[k][:data.draw(st.integers(0, 43))]
        elif how == "drop" and rows:
            rows.pop()
        elif how == "key":
            d[data.draw(st.sampled_from(("Frames", "Loop", "x")))] = data.draw(JSON_VALUES)
    raw = json.dumps(d, allow_nan=True).encode()
    mutation = data.draw(st.sampled_from(("keep", "keep", "truncate", "flip")))
    if mutation == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw)))]
    elif mutation == "flip":
        raw = bytearray(raw)
        for _ in range(data.draw(st.integers(1, 4))):
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
        raw = bytes(raw)
    path = tmp_path / "f.txt"
    path.write_bytes(raw)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # numpy overflow / invalid value: a NaN slipped through
        try:
            motion = load_deepmimic(path)
        except DeepMimicError as exc:
            assert str(path) in str(exc)
            return
    assert np.isfinite(motion.forward_kinematics()[0]).all()


@FUZZ
@given(st.data())
def test_character_reader_never_crashes(tmp_path, data):
    d = _character()
    for _ in range(data.draw(st.integers(1, 3))):
        joint = d["Skeleton"]["Joints"][data.draw(st.integers(0, 14))]
        joint[data.draw(st.sampled_from(sorted(joint)))] = data.draw(JSON_VALUES)
    path = tmp_path / "c.txt"
    path.write_text(json.dumps(d, allow_nan=True))
    try:
        character = load_deepmimic_character(path)
    except DeepMimicError as exc:
        assert str(path) in str(exc)
        return
    assert np.isfinite(character.offsets).all() and np.abs(character.offsets).max() <= 10
