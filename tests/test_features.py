import pickle
import re

import numpy as np
import pytest
import torch

from avatarposer.headset.features import (FEATURE_DIM, TrackerLogError, TrackerSignals, feature_slices,
                                          load_tracker_log, motion_features, nominal_fps, num_inputs_of,
                                          save_tracker_log, tracked_joints, tracker_features)
from avatarposer.data.motion import Motion
from avatarposer.geometry.rotations import axis_angle_to_matrix_np, matrix_to_rot6d_np
from avatarposer.geometry.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS

IDENTITY_6D = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]


def _standing(frames, velocity=(0.0, 0.0, 0.0), fps=60.0):
    """Upright T-pose gliding at a constant ``velocity`` [m/s]."""
    poses = np.zeros((frames, 22, 3))
    poses[:, 0] = [np.pi / 2, 0.0, 0.0]  # BODY_TO_WORLD
    trans = np.outer(np.arange(frames) / fps, velocity) + [0.0, 0.0, 0.95]
    return Motion(poses, trans, NEUTRAL_REST_JOINTS, fps)


def test_static_pose_features_by_hand():
    feats = motion_features(_standing(5))
    assert feats.shape == (4, 54) and feats.dtype == np.float32
    rot, rot_vel, pos, delta = feats[:, :18], feats[:, 18:36], feats[:, 36:45], feats[:, 45:]
    np.testing.assert_allclose(rot[0].reshape(3, 6), np.tile(matrix_to_rot6d_np(BODY_TO_WORLD), (3, 1)), atol=1e-6)
    np.testing.assert_allclose(rot_vel.reshape(4, 3, 6), np.broadcast_to(IDENTITY_6D, (4, 3, 6)), atol=1e-6)
    np.testing.assert_allclose(delta, 0.0, atol=1e-6)
    # positions in the order head 15, left wrist 20, right wrist 21, world z-up
    world = (NEUTRAL_REST_JOINTS - NEUTRAL_REST_JOINTS[0]) @ BODY_TO_WORLD.T + [0.0, 0.0, 0.95] + NEUTRAL_REST_JOINTS[0]
    np.testing.assert_allclose(pos[0].reshape(3, 3), world[[15, 20, 21]], atol=1e-6)
    assert pos[0, 3] > 0 > pos[0, 6]  # left wrist at +x (body's left), right wrist at -x


def test_translation_delta_is_velocity_over_fps():
    v = np.array([1.2, -0.6, 0.3])
    feats = motion_features(_standing(6, velocity=v, fps=30.0))
    np.testing.assert_allclose(feats[:, 45:].reshape(5, 3, 3), np.broadcast_to(v / 30.0, (5, 3, 3)), atol=1e-6)


def test_rotation_velocity_is_relative_rotation():
    rot = axis_angle_to_matrix_np(np.outer(np.arange(4) * 0.1, [0.0, 0.0, 1.0]))  # 0.1 rad/frame about z
    rotations = torch.as_tensor(np.broadcast_to(rot[:, None], (4, 3, 3, 3)).copy())
    feats = tracker_features(rotations, torch.zeros(4, 3, 3))
    step = matrix_to_rot6d_np(axis_angle_to_matrix_np(np.array([0.0, 0.0, 0.1])))
    np.testing.assert_allclose(feats[:, 18:24].numpy(), np.broadcast_to(step, (3, 6)), atol=1e-12)
    np.testing.assert_allclose(feats[:, :6].numpy(), matrix_to_rot6d_np(rot[1:]), atol=1e-12)  # frames 1..T-1


def test_batched_features_and_four_inputs():
    rng = np.random.default_rng(0)
    rot = torch.as_tensor(axis_angle_to_matrix_np(rng.normal(size=(2, 7, 4, 3))))
    pos = torch.as_tensor(rng.normal(size=(2, 7, 4, 3)))
    batched = tracker_features(rot, pos)
    assert batched.shape == (2, 6, FEATURE_DIM[4])
    torch.testing.assert_close(batched[1], tracker_features(rot[1], pos[1]))
    assert tracked_joints(4) == (15, 20, 21, 0)
    sig = TrackerSignals.from_motion(_standing(3), num_inputs=4)
    assert sig.joints == (15, 20, 21, 0) and sig.positions.shape == (3, 4, 3) and sig.fps == 60.0
    np.testing.assert_allclose(sig.positions[:, 3], np.tile(NEUTRAL_REST_JOINTS[0] + [0, 0, 0.95], (3, 1)))  # rest + trans
    assert motion_features(_standing(3), num_inputs=4).shape == (2, 72)


@pytest.mark.parametrize("num_inputs", [3, 4])
def test_feature_slices_name_the_layout(num_inputs):
    rng = np.random.default_rng(num_inputs)
    rot = axis_angle_to_matrix_np(rng.normal(size=(2, num_inputs, 3)))
    pos = rng.normal(size=(2, num_inputs, 3))
    feats = tracker_features(torch.as_tensor(rot), torch.as_tensor(pos))[0].numpy()
    layout = feature_slices(num_inputs)
    assert num_inputs_of(feats.shape[-1]) == num_inputs == layout.num_inputs
    parts = (layout.rotation, layout.rotation_velocity, layout.position, layout.position_delta)
    assert [p.start for p in parts] + [parts[-1].stop] == [0, 6 * num_inputs, 12 * num_inputs, 15 * num_inputs,
                                                           FEATURE_DIM[num_inputs]]
    np.testing.assert_allclose(feats[layout.position_delta].reshape(-1, 3), pos[1] - pos[0], atol=1e-12)
    rel = np.swapaxes(rot[0], -1, -2) @ rot[1]
    np.testing.assert_allclose(feats[layout.rotation_velocity].reshape(-1, 6), matrix_to_rot6d_np(rel), atol=1e-12)
    for k in range(num_inputs):
        np.testing.assert_allclose(feats[layout.tracker_rotation(k)], matrix_to_rot6d_np(rot[1, k]), atol=1e-12)
        np.testing.assert_allclose(feats[layout.tracker_position(k)], pos[1, k], atol=1e-12)
    with pytest.raises(ValueError, match=f"tracker must be in 0..{num_inputs - 1}, got {num_inputs}"):
        layout.tracker_position(num_inputs)
    with pytest.raises(ValueError, match=r"features have 50 entries per frame; expected one of 54 \(3 trackers\)"):
        num_inputs_of(50)


def test_bad_inputs():
    with pytest.raises(ValueError, match="num_inputs must be 3 or 4, got 5"):
        tracked_joints(5)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        TrackerSignals(np.zeros((3, 2, 3, 3)), np.zeros((3, 3, 3)), (15, 20, 21), 60.0)
    pos = np.zeros((3, 3, 3))
    pos[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"NaN or inf tracker values at frames \[1\]"):
        TrackerSignals(np.broadcast_to(np.eye(3), (3, 3, 3, 3)).copy(), pos, (15, 20, 21), 60.0)


def test_tracker_logs_round_trip_and_name_their_problems(tmp_path):
    import pytest

    from avatarposer.headset.features import TrackerLogError, TrackerSignals, load_tracker_log, save_tracker_log
    from avatarposer.data.synthetic import synthetic_motion

    signals = TrackerSignals.from_motion(synthetic_motion("reach", seconds=1.0))
    for suffix in (".csv", ".npz"):
        save_tracker_log(signals, tmp_path / f"log{suffix}")
        back = load_tracker_log(tmp_path / f"log{suffix}")
        assert back.joints == signals.joints and back.fps == 60.0
        np.testing.assert_allclose(back.positions, signals.positions, atol=1e-6)
        np.testing.assert_allclose(back.rotations, signals.rotations, atol=1e-6)
    lines = (tmp_path / "log.csv").read_text().splitlines()
    (tmp_path / "nan.csv").write_text("\n".join([lines[0], lines[1].replace(lines[1].split(",")[2], "nan", 1)] + lines[2:]))
    with pytest.raises(TrackerLogError, match=r"nan.csv: NaN or inf tracker values at frames \[0\]"):
        load_tracker_log(tmp_path / "nan.csv")
    (tmp_path / "cols.csv").write_text("\n".join([lines[0].replace("head_px", "hmd_px")] + lines[1:]))
    with pytest.raises(TrackerLogError, match=r"cols.csv: missing columns \['head_px'\]"):
        load_tracker_log(tmp_path / "cols.csv")
    with pytest.raises(TrackerLogError, match="no tracker for"):
        load_tracker_log(tmp_path / "log.npz", num_inputs=4)


# ------------------------------------------------------------ tracker logs ---

def _reach_signals(seconds=1.0, fps=60.0) -> TrackerSignals:
    from avatarposer.data.synthetic import synthetic_motion

    return TrackerSignals.from_motion(synthetic_motion("reach", seconds=seconds, fps=fps))


def _irregular_times(frames, rate=90.0, jitter=0.002, seed=0, start=1234.5):
    """Timestamps [s] at ``rate`` with +-``jitter`` noise, a 150 ms dropout and a device-clock offset."""
    t = np.arange(frames) / rate + np.random.default_rng(seed).uniform(-jitter, jitter, frames)
    t[frames // 2:] += 0.15
    return start + t


def test_tracker_signals_check_times_fps_and_missing():
    sig = _reach_signals(0.2)
    rot, pos = sig.rotations, sig.positions
    t = np.arange(len(pos)) / 60.0
    np.testing.assert_array_equal(TrackerSignals(rot, pos, sig.joints, 60.0, times=t).frame_times(), t)
    np.testing.assert_allclose(sig.frame_times(), t, atol=1e-15)  # times=None: uniform from 0
    for times, message in ((t[:-1], r"time must have shape \(12,\)"),
                           (np.where(np.arange(12) == 3, np.nan, t), r"time is NaN or inf at frames \[3\]"),
                           (np.where(np.arange(12) == 5, t[4], t), "frame 5 has 0.0666666667 s after 0.0666666667 s")):
        with pytest.raises(ValueError, match=message):
            TrackerSignals(rot, pos, sig.joints, 60.0, times=times)
    for fps in (0.0, -60.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="fps must be a finite rate > 0"):
            TrackerSignals(rot, pos, sig.joints, fps)
    lost = np.zeros((12, 3), bool)
    lost[4, 1] = True
    holes = pos.copy()
    holes[4, 1] = np.nan
    TrackerSignals(rot, holes, sig.joints, 60.0, missing=lost)  # NaN where marked missing is fine
    with pytest.raises(ValueError, match=r"NaN or inf tracker values at frames \[4\]"):
        TrackerSignals(rot, holes, sig.joints, 60.0, missing=np.roll(lost, 1, 1))  # NaN where not marked
    with pytest.raises(ValueError, match=r"missing must be a \(12, 3\) bool array"):
        TrackerSignals(rot, holes, sig.joints, 60.0, missing=lost[:, :2])


def test_nominal_fps_is_the_median_rate():
    assert nominal_fps(np.arange(100) / 90.0) == 90.0
    t = np.arange(100) / 72.0
    t[50:] += 0.5  # one long gap does not move the nominal rate
    assert nominal_fps(t) == 72.0
    assert nominal_fps(_irregular_times(301)) == pytest.approx(90.0, abs=0.25)  # the median alone: 0.8 Hz off
    assert nominal_fps(np.array([0.0, 0.011, 0.022, 0.1, 0.111])) == pytest.approx(1 / 0.011, abs=1e-3)  # gap left out


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_irregular_log_round_trip(tmp_path, suffix):
    sig = _reach_signals(2.0, fps=90.0)
    sig.times = _irregular_times(len(sig.positions))
    save_tracker_log(sig, tmp_path / f"log{suffix}")
    back = load_tracker_log(tmp_path / f"log{suffix}")
    np.testing.assert_allclose(back.times, sig.times, rtol=0, atol=1e-8)
    assert back.fps == nominal_fps(sig.times) and abs(back.fps - 90.0) < 0.25
    assert back.joints == (15, 20, 21) and back.missing is None
    np.testing.assert_allclose(back.positions, sig.positions, atol=1e-6)
    np.testing.assert_allclose(back.rotations, sig.rotations, atol=1e-6)


def test_npz_with_fps_only_is_uniform(tmp_path):
    sig = _reach_signals(0.5, fps=72.0)
    save_tracker_log(sig, tmp_path / "log.npz")
    with np.load(tmp_path / "log.npz") as f:
        assert "time" not in f.files and float(f["fps"]) == 72.0
    back = load_tracker_log(tmp_path / "log.npz")
    assert back.times is None and back.fps == 72.0
    np.testing.assert_allclose(back.frame_times(), np.arange(36) / 72.0)


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_lost_trackers_kept_only_with_allow_missing(tmp_path, suffix):
    sig = _reach_signals(0.5)
    sig.positions = sig.positions.copy()
    sig.positions[[7, 8], 1] = np.nan  # left wrist lost for two frames
    sig.rotations = sig.rotations.copy()
    sig.rotations[[7, 8], 1] = np.nan
    lost = np.zeros((30, 3), bool)
    lost[[7, 8], 1] = True
    sig.missing = lost
    path = tmp_path / f"lost{suffix}"
    save_tracker_log(sig, path)
    with pytest.raises(TrackerLogError, match=rf"lost{suffix}: NaN or inf tracker values at frames \[7, 8\]"):
        load_tracker_log(path)
    back = load_tracker_log(path, allow_missing=True)
    np.testing.assert_array_equal(back.missing, lost)
    assert np.isnan(back.positions[7, 1]).all() and np.isnan(back.rotations[8, 1]).all()
    np.testing.assert_allclose(back.positions[~lost], sig.positions[~lost], atol=1e-6)
    np.testing.assert_allclose(back.rotations[~lost], sig.rotations[~lost], atol=1e-6)


def _csv_lines(tmp_path) -> list[str]:
    save_tracker_log(_reach_signals(0.2), tmp_path / "good.csv")
    return (tmp_path / "good.csv").read_text().splitlines()


def _npz_arrays() -> dict:
    sig = _reach_signals(0.2)
    return {"positions": sig.positions, "quaternions": np.tile([1.0, 0.0, 0.0, 0.0], (12, 3, 1)),
            "joints": np.array([15, 20, 21]), "fps": np.float64(60.0)}


def _with(arrays: dict, **changes) -> dict:
    out = {**arrays, **changes}
    return {k: v for k, v in out.items() if v is not None}


def _replace_cell(lines, row, col, value, count=1):
    """``lines`` with cells ``col .. col+count-1`` of line ``row`` (0 = header) set to ``value``."""
    cells = lines[row].split(",")
    cells[col:col + count] = [value] * count
    return "\n".join(lines[:row] + [",".join(cells)] + lines[row + 1:])


CSV_CASES = {
    "non_utf8": (lambda ls: ("\n".join(ls[:2]) + "\n").encode() + ls[2].encode().replace(b",", b",\xff", 1) + b"\n",
                 r"not UTF-8 text: byte 0xff on line 3 \(byte offset \d+\)"),
    "empty": (lambda ls: b"", "empty file"),
    "blank": (lambda ls: b"\n \n", "empty file"),
    "no_header": (lambda ls: "\n".join(ls[1:]), "the first line must be a header with a 'time' column"),
    "duplicate_columns": (lambda ls: "\n".join([ls[0] + ",head_px"] + [r + ",0" for r in ls[1:]]),
                          r"duplicate columns \['head_px'\] in the header"),
    "missing_column": (lambda ls: "\n".join([ls[0].replace("left_wrist_qw", "lw_qw")] + ls[1:]),
                       r"missing columns \['left_wrist_qw'\]"),
    "short_row": (lambda ls: "\n".join(ls[:4] + [ls[4].rsplit(",", 1)[0]] + ls[5:]),
                  "line 5 has 21 values, the header has 22 columns"),
    "non_numeric": (lambda ls: _replace_cell(ls, 3, 1, "abc"), r"line 4: non-numeric value 'abc' in column 'head_px'"),
    "one_frame": (lambda ls: "\n".join(ls[:2]), "need at least 2 frames, got 1"),
    "header_only": (lambda ls: ls[0] + "\n", "need at least 2 frames, got 0"),
    "time_all_nan": (lambda ls: "\n".join([ls[0]] + ["nan" + r[r.index(","):] for r in ls[1:]]),
                     r"line 2: time is nan \(12 rows with NaN or inf time\)"),
    "time_inf": (lambda ls: _replace_cell(ls, 6, 0, "inf"), "line 7: time is inf"),
    "time_backwards": (lambda ls: "\n".join(ls[:5] + [ls[6], ls[5]] + ls[7:]),
                       r"line 7: time 0.0666666667 s does not increase \(previous row 0.0833333333 s\)"),
    "time_repeated": (lambda ls: "\n".join(ls[:6] + ls[5:]),
                      r"line 7: time 0.0666666667 s does not increase \(previous row 0.0666666667 s\)"),
    "far_position": (lambda ls: _replace_cell(ls, 6, 8, "1e300"),
                     r"left_wrist position \[1e\+300, .*\] at frame 5 is beyond 1000 m"),
    "position_km": (lambda ls: _replace_cell(ls, 2, 3, "-1500"), "head position .* at frame 1 is beyond 1000 m"),
    "nan_position": (lambda ls: _replace_cell(ls, 10, 2, "nan"), r"NaN or inf tracker values at frames \[9\]"),
    "zero_quaternion": (lambda ls: _replace_cell(ls, 4, 18, "0", count=4),
                        r"zero-length quaternion at frame 3 \(right_wrist\); expected unit quaternions wxyz"),
    "huge_quaternion": (lambda ls: _replace_cell(ls, 2, 4, "1e300"), r"quaternion of norm > 1e3 at frame 1 \(head\)"),
}


@pytest.mark.parametrize("case", sorted(CSV_CASES))
def test_bad_csv_logs_raise_naming_the_file(tmp_path, case):
    make, message = CSV_CASES[case]
    data = make(_csv_lines(tmp_path))
    path = tmp_path / f"{case}.csv"
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    with pytest.raises(TrackerLogError, match=re.escape(str(path)) + ": " + message):
        load_tracker_log(path)


class _Trap:
    """Unpickling this creates ``path``: a test that it never happens."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


NPZ_CASES = {
    "joints_0d": (lambda a: _with(a, joints=np.array(15)),
                  r"joints must be a 1-d array of K SMPL joint indices, got shape \(\)"),
    "joints_fractional": (lambda a: _with(a, joints=np.array([15.5, 20.0, 21.0])),
                          r"joints must be integer SMPL indices, got \[15.5, 20.0, 21.0\]"),
    "joints_text": (lambda a: _with(a, joints=np.array(["head", "left_wrist", "right_wrist"])),
                    "'joints' must hold real numbers, got dtype <U"),
    "joints_out_of_range": (lambda a: _with(a, joints=np.array([15, 20, 22])),
                            r"joints must be distinct SMPL indices 0-21, got \[15, 20, 22\]"),
    "joints_repeated": (lambda a: _with(a, joints=np.array([15, 20, 20])), "joints must be distinct SMPL indices"),
    "fps_zero": (lambda a: _with(a, fps=np.float64(0.0)), "fps must be a finite rate > 0, got 0.0"),
    "fps_negative": (lambda a: _with(a, fps=np.float64(-90.0)), "fps must be a finite rate > 0, got -90.0"),
    "fps_nan": (lambda a: _with(a, fps=np.float64(np.nan)), "fps must be a finite rate > 0, got nan"),
    "fps_inf": (lambda a: _with(a, fps=np.float64(np.inf)), "fps must be a finite rate > 0, got inf"),
    "fps_array": (lambda a: _with(a, fps=np.array([60.0, 90.0])), r"fps must be a single number, got shape \(2,\)"),
    "fps_too_high": (lambda a: _with(a, fps=np.float64(5000.0)), r"frame rate 5000 Hz is outside \[1, 1000\] Hz"),
    "time_11_us_apart": (lambda a: _with(a, time=np.arange(12) * 11e-6), r"frame rate 90909.1 Hz is outside \[1, 1000\] Hz"),
    "no_fps_or_time": (lambda a: _with(a, fps=None), r"missing keys \['fps'\]"),
    "no_positions": (lambda a: _with(a, positions=None), r"missing keys \['positions'\]"),
    "zero_frames": (lambda a: _with(a, positions=np.zeros((0, 3, 3)), quaternions=np.zeros((0, 3, 4))),
                    "need at least 2 frames, got 0"),
    "one_frame": (lambda a: _with(a, positions=a["positions"][:1], quaternions=a["quaternions"][:1]),
                  "need at least 2 frames, got 1"),
    "positions_2d": (lambda a: _with(a, positions=a["positions"][..., :2]), r"positions must be \(T,K,3\)"),
    "quaternions_short": (lambda a: _with(a, quaternions=a["quaternions"][:-1]),
                          r"positions must be \(T,K,3\) and quaternions \(T,K,4\) for K=3 joints, "
                          r"got \(12, 3, 3\), \(11, 3, 4\)"),
    "positions_object": (lambda a: _with(a, positions=np.array([None, 1.0], dtype=object)),
                         r"'positions' is an object array; logs hold numbers \(pickled data is never loaded\)"),
    "positions_complex": (lambda a: _with(a, positions=a["positions"] + 0j), "'positions' must hold real numbers"),
    "time_nan": (lambda a: _with(a, time=np.where(np.arange(12) == 4, np.nan, np.arange(12) / 90)),
                 r"time is NaN or inf at frames \[4\]"),
    "time_backwards": (lambda a: _with(a, time=np.array([0, 1, 2, 3, 2.5, 5, 6, 7, 8, 9, 10, 11]) / 90),
                       "time must strictly increase; frame 4 has"),
    "time_short": (lambda a: _with(a, time=np.arange(11) / 90), r"time must have shape \(12,\)"),
    "time_2d": (lambda a: _with(a, time=np.arange(12).reshape(3, 4) / 90), r"time must be a 1-d array of seconds"),
    "far_position": (lambda a: _with(a, positions=np.where(np.arange(12)[:, None, None] == 7, 1e300, a["positions"])),
                     "head position .* at frame 7 is beyond 1000 m"),
    "inf_position": (lambda a: _with(a, positions=np.where(np.arange(12)[:, None, None] == 2, np.inf, a["positions"])),
                     r"NaN or inf tracker values at frames \[2\]"),
    "pelvis_missing_for_4": (lambda a: a, r"no tracker for \['pelvis'\]"),
}


@pytest.mark.parametrize("case", sorted(NPZ_CASES))
def test_bad_npz_logs_raise_naming_the_file(tmp_path, case):
    make, message = NPZ_CASES[case]
    path = tmp_path / f"{case}.npz"
    np.savez(path, **make(_npz_arrays()))
    with pytest.raises(TrackerLogError, match=re.escape(str(path)) + ": " + message):
        load_tracker_log(path, num_inputs=4 if case == "pelvis_missing_for_4" else 3)


def test_unreadable_npz_files_raise_and_never_unpickle(tmp_path):
    np.savez(tmp_path / "good.npz", **_npz_arrays())
    data = (tmp_path / "good.npz").read_bytes()
    trap = tmp_path / "unpickled.txt"
    cases = {
        "truncated.npz": (data[: len(data) // 2],
                          r"cannot read as \.npz \(not a zip archive, truncated, or pickled data\): BadZipFile"),
        "text.npz": (b"time,head_px\n0,1\n", "cannot read as .npz"),
        "empty.npz": (b"", "empty file"),
        "pickle.npz": (pickle.dumps(_Trap(trap)),
                       r"cannot read as .npz .*ValueError: This file contains pickled \(object\) data"),
    }
    for name, (content, message) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(TrackerLogError, match=re.escape(str(tmp_path / name)) + ": " + message):
            load_tracker_log(tmp_path / name)
    np.save(tmp_path / "array.npy", np.zeros((3, 3)))
    (tmp_path / "array.npy").rename(tmp_path / "array.npz")
    with pytest.raises(TrackerLogError, match="array.npz: a single .npy array, not an .npz archive"):
        load_tracker_log(tmp_path / "array.npz")
    # an object array inside an archive holding a pickled trap: refused, never loaded
    np.savez(tmp_path / "objects.npz", **_with(_npz_arrays(), quaternions=np.array([_Trap(trap)], dtype=object)))
    with pytest.raises(TrackerLogError, match="objects.npz: 'quaternions' is an object array"):
        load_tracker_log(tmp_path / "objects.npz")
    assert not trap.exists()
    with pytest.raises(TrackerLogError, match="nowhere.csv: no such tracker log"):
        load_tracker_log(tmp_path / "nowhere.csv")
    (tmp_path / "log.txt").write_text("time\n")
    with pytest.raises(TrackerLogError, match=r"log.txt: tracker logs must end in \.npz or \.csv"):
        load_tracker_log(tmp_path / "log.txt")


def test_inf_is_an_error_even_with_allow_missing(tmp_path):
    np.savez(tmp_path / "inf.npz", **_with(_npz_arrays(), time=np.arange(12) / 90.0,
                                           quaternions=np.where(np.arange(12)[:, None, None] == 3, np.inf,
                                                                np.tile([1.0, 0, 0, 0], (12, 3, 1)))))
    with pytest.raises(TrackerLogError, match=r"inf.npz: inf tracker values at frames \[3\] \(NaN marks a lost"):
        load_tracker_log(tmp_path / "inf.npz", allow_missing=True)


def test_tracker_signals_refuse_scaled_or_mirrored_rotations():
    from avatarposer.headset.features import TrackerSignals, is_rotation

    rot = np.broadcast_to(np.eye(3), (4, 3, 3, 3)).copy()
    pos = np.zeros((4, 3, 3))
    TrackerSignals(rot, pos, (15, 20, 21), 60.0)
    scaled, mirrored = rot.copy(), rot.copy()
    scaled[2, 1] *= 1.01
    mirrored[3, 0, 0, 0] = -1.0
    assert is_rotation(rot).all() and not is_rotation(scaled[2, 1]) and not is_rotation(mirrored[3, 0])
    for bad, frame in ((scaled, 2), (mirrored, 3)):
        with pytest.raises(ValueError, match=rf"not rotation matrices .* at frames \[{frame}\]"):
            TrackerSignals(bad, pos, (15, 20, 21), 60.0)


def _teleported(signals: TrackerSignals, tracker: int, frame: int, metres: float) -> TrackerSignals:
    pos = signals.positions.copy()
    pos[frame:, tracker, 0] += metres
    return TrackerSignals(signals.rotations, pos, signals.joints, signals.fps, times=signals.times)


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_a_teleporting_head_is_refused_naming_the_frame(tmp_path, suffix):
    sig = _reach_signals(0.2)  # 12 frames at 60 Hz: 5 m in one frame is 300 m/s
    path = tmp_path / f"jump{suffix}"
    save_tracker_log(_teleported(sig, 0, 7, 5.0), path)
    with pytest.raises(TrackerLogError, match=re.escape(str(path)) + r": the head tracker moves faster than 30 m/s: "
                       r"up to 30\d(\.\d+)? m/s, into frame\(s\) 7; a teleport"):
        load_tracker_log(path, allow_missing=True)
    save_tracker_log(_teleported(sig, 1, 7, 0.6), path)  # a wrist at 36 m/s: hands swing, wrists are not checked
    assert load_tracker_log(path).positions[7, 1, 0] == pytest.approx(sig.positions[7, 1, 0] + 0.6, abs=1e-6)


def test_a_head_lost_then_found_elsewhere_is_no_teleport(tmp_path):
    sig = _teleported(_reach_signals(2.0), 0, 60, 5.0)  # 5 m away after 50 lost frames (0.85 s): 5.9 m/s
    missing = np.zeros((120, 3), bool)
    missing[10:60, 0] = True
    lost = TrackerSignals(np.where(missing[..., None, None], np.nan, sig.rotations),
                          np.where(missing[..., None], np.nan, sig.positions), sig.joints, 60.0, missing=missing)
    save_tracker_log(lost, tmp_path / "lost.csv")
    back = load_tracker_log(tmp_path / "lost.csv", allow_missing=True)
    assert back.missing[10:60, 0].all() and back.positions[60, 0, 0] == pytest.approx(sig.positions[60, 0, 0], abs=1e-5)


def test_frame_and_size_caps(tmp_path, monkeypatch):
    import avatarposer.headset.features as features

    save_tracker_log(_reach_signals(0.2), tmp_path / "log.csv")  # 12 rows
    monkeypatch.setattr(features, "MAX_FRAMES", 10)
    with pytest.raises(TrackerLogError, match=r"log.csv: 12 rows, over the 10 frame cap"):
        load_tracker_log(tmp_path / "log.csv")
    monkeypatch.setattr(features, "MAX_CSV_BYTES", 1024)
    with pytest.raises(TrackerLogError, match=r"log.csv: [\d.]+ MiB, over the 0.000977 MiB cap on a CSV tracker log"):
        load_tracker_log(tmp_path / "log.csv")
    # an .npz member whose header declares 10^9 frames over 12 frames of data: refused before np.load allocates
    import io
    import zipfile

    with zipfile.ZipFile(tmp_path / "huge.npz", "w") as z:
        for key, value in _npz_arrays().items():
            member = io.BytesIO()
            if key == "positions":
                np.lib.format.write_array_header_1_0(member, {"descr": "<f8", "fortran_order": False,
                                                              "shape": (10**9, 3, 3)})
                member.write(value.tobytes())
            else:
                np.lib.format.write_array(member, value)
            z.writestr(f"{key}.npy", member.getvalue())
    with pytest.raises(TrackerLogError,
                       match=r"huge.npz: 'positions' has 1000000000 frames .* over the 1000000 frame cap"):
        load_tracker_log(tmp_path / "huge.npz")


def test_csv_fast_reader_agrees_with_the_row_by_row_one(tmp_path):
    save_tracker_log(_reach_signals(0.2), tmp_path / "plain.csv")
    lines = (tmp_path / "plain.csv").read_text().splitlines()
    cells = lines[3].split(",")
    value = float(cells[1])
    arabic_indic = str.maketrans("0123456789", "٠١٢٣٤٥٦٧٨٩")
    cells[1] = f"{value:.7g}".translate(arabic_indic)  # Python's float reads these digits, numpy's parser not
    (tmp_path / "digits.csv").write_text("\n".join(lines[:3] + [",".join(cells)] + lines[4:]) + "\n")
    plain, digits = load_tracker_log(tmp_path / "plain.csv"), load_tracker_log(tmp_path / "digits.csv")
    np.testing.assert_array_equal(plain.positions, digits.positions)
    np.testing.assert_array_equal(plain.frame_times(), digits.frame_times())


def test_tracker_log_messages_are_capped(tmp_path):
    from avatarposer.geometry.skeleton import MAX_MESSAGE_CHARS

    lines = _csv_lines(tmp_path)
    for name, text in (("header.csv", "x" * 100_000 + "\n" + "\n".join(lines[1:])),
                       ("cell.csv", _replace_cell(lines, 3, 1, "9" * 100_000 + "abc"))):
        (tmp_path / name).write_text(text)
        with pytest.raises(TrackerLogError) as info:
            load_tracker_log(tmp_path / name)
        assert str(tmp_path / name) in str(info.value) and len(str(info.value)) <= MAX_MESSAGE_CHARS + 50


def test_nominal_fps_of_two_unequal_intervals_is_their_median():
    # 10 ms then 100 ms: neither lies within 50 % of their median, 55 ms, which is then the rate's period
    assert nominal_fps(np.array([0.0, 0.01, 0.11])) == pytest.approx(1 / 0.055, abs=1e-3)
    assert nominal_fps(np.arange(10) / 90.0) == 90.0


@pytest.mark.parametrize("chunk", [4, 5, 1 << 16])
def test_csv_read_in_chunks_names_the_same_line(tmp_path, monkeypatch, chunk):
    import avatarposer.headset.features as features

    monkeypatch.setattr(features, "_CSV_CHUNK_ROWS", chunk)  # chunk 4: rows 1-4 | 5-8 | 9-12, row 5 opens one
    lines = _csv_lines(tmp_path)
    (tmp_path / "back.csv").write_text("\n".join(lines[:5] + [lines[4]] + lines[6:]) + "\n")  # row 5 repeats row 4
    with pytest.raises(TrackerLogError, match=r"back.csv: line 6: time 0.05 s does not increase \(previous row 0.05 s\)"):
        load_tracker_log(tmp_path / "back.csv")
    monkeypatch.setattr(features, "_CSV_CHUNK_ROWS", 1 << 16)
    whole = load_tracker_log(tmp_path / "good.csv")
    monkeypatch.setattr(features, "_CSV_CHUNK_ROWS", chunk)
    np.testing.assert_array_equal(load_tracker_log(tmp_path / "good.csv").positions, whole.positions)
