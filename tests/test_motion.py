import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.data.motion import Motion, MotionFileError
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS


def _motion(frames=6, fps=30.0, seed=0):
    rng = np.random.default_rng(seed)
    return Motion(rng.normal(0, 0.4, (frames, 22, 3)), rng.normal(0, 0.1, (frames, 3)), NEUTRAL_REST_JOINTS, fps, "test")


def test_save_load_round_trip(tmp_path):
    m = _motion()
    path = m.save(tmp_path / "m.npz")
    back = Motion.load(path)
    np.testing.assert_allclose(back.poses, m.poses, atol=1e-6)  # stored as float32
    np.testing.assert_allclose(back.trans, m.trans, atol=1e-6)
    np.testing.assert_array_equal(back.rest_joints, m.rest_joints)
    assert (back.fps, back.source, back.num_frames, back.duration) == (30.0, "test", 6, 0.2)
    assert not list(tmp_path.glob(".m.*"))  # no temporary file left


@pytest.mark.parametrize("change,message", [
    ({"poses": np.zeros((4, 21, 3))}, r"poses must have shape \(T, 22, 3\), got \(4, 21, 3\)"),
    ({"poses": np.zeros((0, 22, 3)), "trans": np.zeros((0, 3))}, "motion has no frames"),
    ({"trans": np.zeros((3, 3))}, r"trans must have shape \(4, 3\) to match poses"),
    ({"rest_joints": np.zeros((24, 3))}, r"rest_joints must have shape \(22, 3\)"),
    ({"trans": np.r_[np.zeros((2, 3)), [[0, np.nan, 0]], np.zeros((1, 3))]}, r"trans contains NaN or inf \(first at index 2\)"),
    ({"fps": 0.0}, r"fps must be in \[1, 1000\], got 0.0"),
    ({"fps": 5000.0}, "fps must be in"),
    ({"fps": float("nan")}, "fps must be in"),
    ({"poses": np.full((4, 22, 3), 1e300)}, r"poses beyond 1000 rad rotation vectors \(first at index 0\)"),
    ({"trans": np.r_[np.zeros((3, 3)), [[0, 0, 1e30]]]}, r"trans beyond 1000 m \(first at index 3\)"),
    ({"rest_joints": NEUTRAL_REST_JOINTS * 1e30}, "rest_joints beyond 10 m"),
    ({"fps": np.array([30.0, 60.0])}, r"fps must be a single number, got shape \(2,\)"),
    ({"poses": np.zeros((4, 22, 3)).astype(str)}, "poses must hold real numbers, got dtype <U3"),
    ({"trans": np.zeros((4, 3), complex)}, "trans must hold real numbers, got dtype complex128"),
    ({"rest_joints": np.zeros((22, 3), object)}, "rest_joints must hold real numbers, got dtype object"),
])
def test_invalid_motions_are_rejected(change, message):
    args = {"poses": np.zeros((4, 22, 3)), "trans": np.zeros((4, 3)), "rest_joints": NEUTRAL_REST_JOINTS,
            "fps": 30.0, "source": "bad.bvh"} | change
    with pytest.raises(MotionFileError, match="bad.bvh: " + message):
        Motion(**args)


def test_bad_files_name_the_file(tmp_path):
    with pytest.raises(MotionFileError, match=r"absent\.npz: no such motion file"):
        Motion.load(tmp_path / "absent.npz")
    np.savez(tmp_path / "k.npz", poses=np.zeros((2, 22, 3)), trans=np.zeros((2, 3)))
    with pytest.raises(MotionFileError, match=r"k\.npz: not a motion file, missing keys \['rest_joints', 'fps', 'source'\]"):
        Motion.load(tmp_path / "k.npz")
    data = _motion().save(tmp_path / "full.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(MotionFileError, match=r"cut\.npz: cannot read as \.npz"):
        Motion.load(tmp_path / "cut.npz")
    np.savez(tmp_path / "nan.npz", poses=np.full((2, 22, 3), np.nan), trans=np.zeros((2, 3)),
             rest_joints=NEUTRAL_REST_JOINTS, fps=30.0, source="x")
    with pytest.raises(MotionFileError, match=r"nan\.npz: .*poses contains NaN"):
        Motion.load(tmp_path / "nan.npz")
    good = dict(np.load(tmp_path / "full.npz"))
    for change, message in (({"fps": np.array([30.0, 60.0])}, r"fps must be a single number, got shape \(2,\)"),
                            ({"poses": good["poses"].astype("U8")}, "poses must hold real numbers, got dtype <U8"),
                            ({"source": np.arange(3)}, "source must be a single string, got dtype int64"),
                            ({"rest_joints": good["rest_joints"] * 1e30}, "rest_joints beyond 10 m")):
        np.savez(tmp_path / "bad.npz", **(good | change))
        with pytest.raises(MotionFileError, match=r"bad\.npz: " + message):
            Motion.load(tmp_path / "bad.npz")
    np.save(tmp_path / "one.npy", np.zeros(3))
    with pytest.raises(MotionFileError, match=r"one\.npy: a single \.npy array"):
        Motion.load(tmp_path / "one.npy")
    with pytest.raises(MotionFileError, match="must end in .npz"):
        _motion().save(tmp_path / "m.json")
    assert not (tmp_path / "m.json").exists()


def test_resample_30_to_60_is_exact_for_constant_rates():
    """Constant angular velocity and linear trans come back exactly (the splines reproduce them)."""
    t = np.arange(10) / 30.0
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    poses = np.zeros((10, 22, 3))
    poses[:, 4] = np.outer(1.5 * t, axis)  # constant angular velocity 1.5 rad/s about one axis
    poses[:, 0] = Rotation.from_rotvec(np.outer(0.5 + 2.0 * t, [0, 0, 1.0])).as_rotvec()
    trans = np.outer(t, [1.0, -2.0, 0.5]) + [0.0, 0.0, 0.9]
    m = Motion(poses, trans, NEUTRAL_REST_JOINTS, 30.0).resample(60.0)
    assert m.fps == 60.0 and m.num_frames == 19  # the last frame at 9/30 s
    t60 = np.arange(19) / 60.0
    np.testing.assert_allclose(m.poses[:, 4], np.outer(1.5 * t60, axis), atol=1e-9)
    np.testing.assert_allclose(m.poses[:, 0, 2], 0.5 + 2.0 * t60, atol=1e-9)
    np.testing.assert_allclose(m.poses[:, 5], 0.0, atol=1e-12)
    np.testing.assert_allclose(m.trans, np.outer(t60, [1.0, -2.0, 0.5]) + [0.0, 0.0, 0.9], atol=1e-12)
    # two frames fall back to slerp, which takes the short way between axis-angles that flip sign near pi
    flip = np.zeros((2, 22, 3))
    flip[0, 1], flip[1, 1] = [0, 0, np.pi - 0.1], [0, 0, -(np.pi - 0.1)]
    mid = Motion(flip, np.zeros((2, 3)), NEUTRAL_REST_JOINTS, 30.0).resample(60.0).poses[1, 1]
    assert abs(abs(mid[2]) - np.pi) < 1e-6


def test_resample_down_same_and_single_frame():
    m = _motion(frames=7, fps=60.0)
    down = m.resample(30.0)
    assert down.num_frames == 4
    np.testing.assert_allclose(down.poses, Rotation.from_rotvec(m.poses[::2].reshape(-1, 3)).as_rotvec()
                               .reshape(4, 22, 3), atol=1e-9)
    same = m.resample(60.0)
    assert same is not m and np.array_equal(same.poses, m.poses)
    assert _motion(frames=1).resample(60.0).fps == 60.0


# Jitter of a real 30 fps clip resampled to 60 fps over its jitter at 30 fps, all 22 joints. Measured (issue 8):
# walk 1.40, run 1.40, wave 1.33 (1.33-1.61 over 11 Bandai clips); the slerp + linear resampling it replaced gave
# 4.6-6.4. A faithful interpolant cannot reach 1.0: the 30 fps third difference damps the 5-15 Hz content that a
# 60 fps curve keeps (band-limited FFT upsampling of the same clips measures 1.42-1.88).
RESAMPLED_JITTER_RATIO = 1.5


@pytest.mark.shared
@pytest.mark.parametrize("name", ["walk_normal_001", "run_active_001", "wave-both-hands_normal_001"])
def test_resampling_real_mocap_to_60fps_adds_little_jitter(bandai_bvh_dir, name):
    from avatarposer.evaluate.metrics import jitter
    from avatarposer.data.retarget import retarget_bvh

    native = retarget_bvh(next(bandai_bvh_dir.glob(f"*_{name}.bvh")), fps=30.0)  # the file's own frames
    at60 = native.resample(60.0)
    assert at60.num_frames == 2 * native.num_frames - 1
    ratio = jitter(at60.forward_kinematics()[0], 60.0) / jitter(native.forward_kinematics()[0], 30.0)
    assert 1.0 < ratio < RESAMPLED_JITTER_RATIO, ratio


def test_slice_and_forward_kinematics():
    m = _motion(frames=8)
    part = m.slice(2, 5)
    assert part.num_frames == 3 and np.array_equal(part.poses, m.poses[2:5]) and part.fps == m.fps
    pos, rot = m.forward_kinematics()
    assert pos.shape == (8, 22, 3) and rot.shape == (8, 22, 3, 3)
    np.testing.assert_allclose(pos[:, 0], m.trans + m.rest_joints[0])
    assert m.skeleton.rest_joints.shape == (22, 3)


def _walk(frames=90, fps=90.0, rest=NEUTRAL_REST_JOINTS):
    t = np.arange(frames) / fps
    poses = np.zeros((frames, 22, 3))
    poses[:, 0] = (np.pi / 2, 0, 0)  # upright in the z-up world
    return Motion(poses, np.stack([1.4 * t, 0 * t, 0.9 + 0 * t], 1), rest, fps, "walk")


@pytest.mark.parametrize("rest, message", [
    (np.zeros((22, 3)), "rest skeleton is degenerate: all 22 rest joints lie within 0 mm of one point"),
    (NEUTRAL_REST_JOINTS * [1.0, -1.0, 1.0], r"rest skeleton is not upright: .*head joint \(y = -0\.353 m\)"),
    (NEUTRAL_REST_JOINTS * 6, r"rest skeleton is 9\.08 m tall, outside 0\.5-2\.6 m"),
])
def test_load_refuses_an_implausible_rest_skeleton(tmp_path, rest, message):
    path = _walk(rest=rest).save(tmp_path / "odd.npz")  # a Motion in memory is not judged; files are
    with pytest.raises(MotionFileError, match=rf"^{path}: {message}"):
        Motion.load(path)


def test_load_with_a_stated_scale_accepts_a_giant(tmp_path):
    giant = _walk(rest=NEUTRAL_REST_JOINTS * 6)
    giant.trans *= 6
    path = giant.save(tmp_path / "giant.npz")
    assert Motion.load(path, scale=6).skeleton.height == pytest.approx(9.08, abs=0.01)
    with pytest.raises(MotionFileError, match=r"outside 1-5\.2 m \(at the stated scale x2\)"):
        Motion.load(path, scale=2)


def test_load_names_the_frames_where_the_root_teleports(tmp_path):
    motion = _walk()
    motion.trans[60:] += [5.0, 0.0, 0.0]  # 5 m in one frame at 90 fps: 450 m/s
    path = motion.save(tmp_path / "teleport.npz")
    with pytest.raises(MotionFileError, match=rf"^{path}: the root moves faster than 30 m/s: up to 45\d\.\d m/s, "
                                              r"into frame\(s\) 60 \(at 90 fps\)"):
        Motion.load(path)
    with pytest.raises(MotionFileError, match=r"^checked: the root moves faster than 30 m/s"):
        motion.check_plausible("checked")
    assert _walk().check_plausible() is not None  # a walk passes


def test_load_error_messages_are_capped(tmp_path):
    path = _walk().save(tmp_path / "wide.npz")
    wide = np.zeros(2, dtype=[(f"field{i}", "f8") for i in range(400)])  # its dtype's repr is 8 kB
    np.savez(path, **(dict(np.load(path)) | {"trans": wide}))
    with pytest.raises(MotionFileError) as err:
        Motion.load(path)
    assert str(err.value).startswith(f"{path}: ") and len(str(err.value)) < 450
    assert len(str(MotionFileError("x" * 10**6))) < 450


def test_resampling_is_bounded_before_the_splines_run():
    import time

    slow = Motion(np.zeros((2000, 22, 3)), np.zeros((2000, 3)), NEUTRAL_REST_JOINTS, 1.0, "slow.bvh")
    start = time.perf_counter()
    with pytest.raises(MotionFileError, match=r"slow\.bvh: resampling 2000 frames at 1 fps to 60 fps gives 119941 "
                                              r"frames; at most 16x the frame rate and 1000000 frames"):
        slow.resample(60.0)
    assert time.perf_counter() - start < 1
    assert slow.slice(0, 100).resample(16.0).num_frames == 1585  # 16x: within the cap
    for fps in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(MotionFileError, match="cannot resample to"):
            slow.resample(fps)


def test_a_motion_file_declaring_too_many_frames_is_refused_from_its_header(tmp_path):
    import io
    import tracemalloc
    import zipfile

    m = _motion()
    m.save(tmp_path / "m.npz")
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (10**7, 22, 3)})
    with zipfile.ZipFile(tmp_path / "m.npz") as src, zipfile.ZipFile(tmp_path / "big.npz", "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, buf.getvalue() + bytes(64) if info.filename == "poses.npy" else src.read(info))
    tracemalloc.start()
    try:
        with pytest.raises(MotionFileError, match=r"big\.npz: 'poses' has 10000000 frames .* 1000000 frame cap"):
            Motion.load(tmp_path / "big.npz")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20e6
