"""BVH reading, forward kinematics in the file's world, writing, and error messages."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.data.bvh import BvhError, euler_to_matrix, parse_bvh, write_bvh

TINY = """HIERARCHY
ROOT Hips
{
	OFFSET 0.0 90.0 0.0
	CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
	JOINT Spine
	{
		OFFSET 0.0 10.0 0.0
		CHANNELS 3 Zrotation Xrotation Yrotation
		End Site
		{
			OFFSET 0.0 5.0 0.0
		}
	}
	JOINT Leg
	{
		OFFSET 10.0 0.0 0.0
		CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
		End Site
		{
			OFFSET 0.0 -40.0 0.0
		}
	}
}
MOTION
Frames: 2
Frame Time: 0.0333333
1.0 90.0 2.0 0.0 0.0 0.0 0.0 0.0 0.0 10.0 0.0 0.0 0.0 0.0 0.0
0.0 90.0 0.0 90.0 0.0 0.0 0.0 0.0 0.0 20.0 0.0 0.0 0.0 0.0 0.0
"""


def _write(tmp_path, text, name="clip.bvh"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_parse_structure(tmp_path):
    bvh = parse_bvh(_write(tmp_path, TINY))
    assert bvh.names == ["Hips", "Spine", "Leg"]
    assert bvh.parents == [-1, 0, 0]
    np.testing.assert_allclose(bvh.offsets, [[0, 90, 0], [0, 10, 0], [10, 0, 0]])
    assert bvh.channels[1] == ("Zrotation", "Xrotation", "Yrotation")
    assert len(bvh.channels[2]) == 6
    np.testing.assert_allclose(bvh.end_sites[2], [0, -40, 0])
    assert bvh.motion.shape == (2, 15)
    assert bvh.fps == pytest.approx(30.0, rel=1e-5)


def test_global_transforms_by_hand(tmp_path):
    rot, pos = parse_bvh(_write(tmp_path, TINY)).global_transforms(scale=0.01)
    # Frame 0: no rotation; Leg's position channels (10, 0, 0) replace its offset.
    np.testing.assert_allclose(pos[0], [[0.01, 0.9, 0.02], [0.01, 1.0, 0.02], [0.11, 0.9, 0.02]], atol=1e-12)
    # Frame 1: root turned +90 deg about z: local +x -> world +y, +y -> -x; Leg channel x = 20.
    np.testing.assert_allclose(rot[1, 0], Rotation.from_euler("z", 90, degrees=True).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(pos[1], [[0, 0.9, 0], [-0.1, 0.9, 0], [0, 1.1, 0]], atol=1e-12)


def _one_joint_bvh(order: str, angles) -> str:
    ch = " ".join(f"{a}rotation" for a in order)
    return (f"HIERARCHY\nROOT R\n{{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition {ch}\n"
            f" JOINT C\n {{\n  OFFSET 1 2 3\n  CHANNELS 3 {ch}\n  End Site\n  {{\n   OFFSET 0 1 0\n  }}\n }}\n}}\n"
            f"MOTION\nFrames: 1\nFrame Time: 0.01\n0 0 0 {' '.join(map(str, angles[0]))} "
            f"{' '.join(map(str, angles[1]))}\n")


@pytest.mark.parametrize("order", ["XYZ", "ZXY", "YZX", "ZYX"])
def test_channel_orders_give_the_same_transforms(tmp_path, order):
    """The same two rotations written in different channel orders read back identically."""
    rots = Rotation.from_rotvec([[0.3, -0.7, 0.5], [-1.1, 0.2, 0.4]])
    angles = rots.as_euler(order, degrees=True)  # intrinsic, as BVH
    rot, pos = parse_bvh(_write(tmp_path, _one_joint_bvh(order, angles))).global_transforms()
    np.testing.assert_allclose(rot[0, 0], rots[0].as_matrix(), atol=1e-9)
    np.testing.assert_allclose(rot[0, 1], (rots[0] * rots[1]).as_matrix(), atol=1e-9)
    np.testing.assert_allclose(pos[0, 1], rots[0].apply([1, 2, 3]), atol=1e-9)


def test_euler_to_matrix_is_intrinsic_in_the_channel_order():
    # intrinsic ZXY, BVH style: R = Rz @ Rx @ Ry
    zxy = euler_to_matrix(np.array([30.0, 20.0, 10.0]), "ZXY")
    rz, rx, ry = (Rotation.from_euler(a, d, degrees=True).as_matrix() for a, d in (("z", 30), ("x", 20), ("y", 10)))
    np.testing.assert_allclose(zxy, rz @ rx @ ry, atol=1e-12)


def test_euler_to_matrix_matches_scipy():
    angles = np.random.default_rng(0).uniform(-180, 180, (5, 4, 3))
    for order in ("XYZ", "ZXY", "YXZ"):
        expect = Rotation.from_euler(order, angles.reshape(-1, 3), degrees=True).as_matrix().reshape(5, 4, 3, 3)
        np.testing.assert_allclose(euler_to_matrix(angles, order), expect, atol=1e-12)


def test_zero_pose(tmp_path):
    """Rotations 0, the root at its OFFSET, bone lengths from frame 0's position channels."""
    text = TINY.replace("0.0 0.0 0.0 10.0 0.0 0.0 0.0 0.0 0.0\n0.0", "0.0 0.0 0.0 12.0 0.0 0.0 30.0 0.0 0.0\n0.0")
    zero = parse_bvh(_write(tmp_path, text)).zero_pose()
    _, pos = zero.global_transforms()
    np.testing.assert_allclose(pos[0], [[0, 90, 0], [0, 100, 0], [12, 90, 0]])


def test_write_round_trip_reorders_to_file_order(tmp_path):
    # Index order 0, 1, 2, 3 with joint 3 a child of 1: the file is written depth first (0, 1, 3, 2).
    names, parents = ["root", "a", "b", "a_child"], [-1, 0, 0, 1]
    offsets = np.array([[0, 1, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 1.0]])
    channels = [("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")] + \
        [("Zrotation", "Yrotation", "Xrotation")] * 3
    motion = np.random.default_rng(1).uniform(-50, 50, (4, 15))
    path = write_bvh(tmp_path / "out.bvh", names, parents, offsets, channels, motion, 1 / 60)
    back = parse_bvh(path)
    assert back.names == ["root", "a", "a_child", "b"]
    _, pos = back.global_transforms()
    local = [Rotation.from_euler("ZYX", motion[:, 3:6], degrees=True)]
    for k in range(3):
        local.append(Rotation.from_euler("ZYX", motion[:, 6 + 3 * k:9 + 3 * k], degrees=True))
    expect_a_child = motion[:, :3] + local[0].apply(offsets[1] + local[1].apply(offsets[3]))
    np.testing.assert_allclose(pos[:, 2], expect_a_child, atol=1e-5)
    np.testing.assert_allclose(pos[:, 3], motion[:, :3] + local[0].apply(offsets[2]), atol=1e-5)
    assert back.fps == pytest.approx(60.0, rel=1e-6)


def test_write_rejects_nan_and_leaves_no_file(tmp_path):
    motion = np.zeros((2, 6))
    motion[1, 4] = np.nan
    with pytest.raises(BvhError, match="NaN"):
        write_bvh(tmp_path / "bad.bvh", ["r"], [-1], np.zeros((1, 3)),
                  [("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")], motion, 0.01)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("text, problem", [
    ("", "empty"),
    ("HIERARCHY\nMOTION\nFrames: 1\nFrame Time: 0.1\n\n", "no ROOT"),
    (TINY.replace("Frames: 2", "Frames: 3"), "truncated file: declares 3 frames but has 2"),
    (TINY.rstrip() + " 7.0\n", "line 29: frame has 16 values, expected 15"),
    (TINY[:-12], "line 29: frame has 12 values, expected 15"),
    (TINY.replace("20.0 0.0 0.0 0.0", "20.0 nan 0.0 0.0"), "line 29: NaN"),
    (TINY.replace("CHANNELS 3 Zrotation", "CHANNELS 3 Wrotation"), "unknown channel name"),
    (TINY.split("MOTION")[0][:-40], "no MOTION section"),
    (TINY.replace("Frame Time: 0.0333333", "Frame Time: 0"), "Frame Time must be > 0"),
    (TINY.replace("1.0 90.0 2.0", "1.0 abc 2.0"), "line 28: not a number"),
    (TINY.replace("OFFSET 10.0 0.0 0.0", "OFFSET 1e30 0.0 0.0"), "line 17: OFFSET [1e+30, 0.0, 0.0] is beyond 10000"),
    (TINY.replace("1.0 90.0 2.0", "1.0 9e9 2.0"), "line 28: Yposition value 9e+09 in frame 0 is beyond 1e+06"),
    (TINY.replace("0.0 90.0 0.0 90.0", "0.0 90.0 0.0 1e300"), "line 29: Zrotation value 1e+300 in frame 1 is beyond"),
    (TINY.replace("Frame Time: 0.0333333", "Frame Time: 1e-300"), "Frame Time 1e-300 s is outside [0.001, 1] s"),
    (TINY.replace("CHANNELS 3 Zrotation", "CHANNELS \u00b3 Zrotation"), "line 9: malformed CHANNELS line"),
])
def test_errors_name_the_file_and_the_problem(tmp_path, text, problem):
    path = _write(tmp_path, text, "broken_clip.bvh")
    with pytest.raises(BvhError) as err:
        parse_bvh(path)
    assert "broken_clip.bvh" in str(err.value)
    assert problem in str(err.value)


def _chain(n: int) -> str:
    """A BVH whose n joints each hang from the previous one (nesting n deep)."""
    lines = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0", "CHANNELS 3 Zrotation Xrotation Yrotation"]
    for i in range(1, n):
        lines += [f"JOINT j{i}", "{", "OFFSET 0 1 0", "CHANNELS 3 Zrotation Xrotation Yrotation"]
    lines += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * n
    return "\n".join(lines + ["MOTION", "Frames: 1", "Frame Time: 0.01", " ".join(["0"] * (3 * n))]) + "\n"


def test_deep_hierarchies_parse_in_linear_time_up_to_the_joint_limit(tmp_path, monkeypatch):
    import time

    import avatarposer.data.bvh as bvh

    assert parse_bvh(_write(tmp_path, _chain(1000), "deep.bvh")).num_joints == 1000
    with pytest.raises(BvhError, match=r"huge\.bvh: line 4002: more than 1000 joints"):
        parse_bvh(_write(tmp_path, _chain(20_000), "huge.bvh"))
    monkeypatch.setattr(bvh, "MAX_BVH_JOINTS", 10**6)  # time the parser itself on 5 k and 20 k joints
    seconds = []
    for n in (5_000, 20_000):
        path = _write(tmp_path, _chain(n), f"chain{n}.bvh")
        start = time.perf_counter()
        assert parse_bvh(path).parents[-1] == n - 2
        seconds.append(time.perf_counter() - start)
    assert seconds[1] < 12 * seconds[0] + 0.5  # 4x the joints: ~4x the time (was ~16x: quadratic)


def test_missing_file(tmp_path):
    with pytest.raises(BvhError, match="no such BVH file"):
        parse_bvh(tmp_path / "nope.bvh")


def test_crlf_line_endings(tmp_path):
    path = tmp_path / "windows.bvh"
    path.write_bytes(TINY.replace("\n", "\r\n").encode())
    np.testing.assert_array_equal(parse_bvh(path).motion, parse_bvh(_write(tmp_path, TINY)).motion)


@pytest.mark.parametrize("line, problem", [
    ("CHANNELS 100000 " + " ".join(["Xrotation"] * 100_000), "repeated channel in 100000 channels ('Xrotation', "),
    ("CHANNELS 100000 " + " ".join(["Qrotation"] * 100_000), "100000 unknown channel name(s) ['Qrotation', "),
    ("CHANNELS " + "9" * 5000 + " Xrotation", "malformed CHANNELS line (count '99999"),
    ("x" * 1_000_000, "unexpected token 'xxxx"),
])
def test_error_messages_are_capped_at_a_few_hundred_characters(tmp_path, line, problem):
    path = _write(tmp_path, TINY.replace("CHANNELS 3 Zrotation Xrotation Yrotation", line, 1), "wide.bvh")
    with pytest.raises(BvhError) as err:  # the 1e6-channel file's message was 13 MB
        parse_bvh(path)
    assert str(err.value).startswith(f"{path}: line 9: ") and problem in str(err.value)
    assert len(str(err.value)) < 400


def test_import_refuses_a_root_that_teleports_naming_the_frame(tmp_path):
    from avatarposer.data.motion import MotionFileError
    from avatarposer.data.retarget import export_bvh, retarget_bvh
    from avatarposer.data.synthetic import synthetic_motion

    walk = synthetic_motion("walk", 1.0, 90.0, seed=0)
    assert retarget_bvh(export_bvh(walk, tmp_path / "walk.bvh"), fps=90).num_frames == 90  # real speeds pass
    walk.trans[45:] += [5.0, 0.0, 0.0]  # 5 m in one frame at 90 fps
    path = export_bvh(walk, tmp_path / "teleport.bvh")
    with pytest.raises(MotionFileError, match=rf"^{path}: the root moves faster than 30 m/s: up to 45\d(\.\d)? m/s, "
                                              r"into frame\(s\) 45 \(at 90 fps\)"):
        retarget_bvh(path)
