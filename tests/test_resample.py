import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.headset.features import TrackerSignals, load_tracker_log, save_tracker_log
from avatarposer.data.motion import Motion
from avatarposer.headset.resample import GAP_SECONDS, motion_at_times, resample_tracker_signals
from avatarposer.geometry.rotations import geodesic_angle_np
from avatarposer.geometry.splines import locate, slerp
from avatarposer.data.synthetic import synthetic_motion

DENSE = 720  # [Hz] synthetic ground truth; 60, 72, 90, 120 and 30 Hz are every k-th frame of it


def _subsample(sig: TrackerSignals, step: int, dense_fps: float) -> TrackerSignals:
    idx = np.arange(0, len(sig.positions), step)
    return TrackerSignals(sig.rotations[idx], sig.positions[idx], sig.joints, dense_fps / step, times=idx / dense_fps)


def _errors(out: TrackerSignals, truth: TrackerSignals) -> tuple[float, float, float]:
    """Max and mean position error [m] and max rotation error [deg] over the frames ``out`` has."""
    n = len(out.positions)
    pos = np.linalg.norm(out.positions - truth.positions[:n], axis=-1)
    return pos.max(), pos.mean(), np.degrees(geodesic_angle_np(out.rotations, truth.rotations[:n]).max())


def _linear_mean_error(src: TrackerSignals, out_times: np.ndarray, truth: TrackerSignals) -> float:
    """Mean position error [m] of per-coordinate linear interpolation: the baseline cubic must beat."""
    t = src.frame_times()
    flat = src.positions.reshape(len(t), -1)
    lin = np.stack([np.interp(out_times, t, flat[:, c]) for c in range(flat.shape[1])], -1)
    return np.linalg.norm(lin.reshape(len(out_times), -1, 3) - truth.positions[:len(out_times)], axis=-1).mean()


@pytest.fixture(scope="module")
def dense_crouch() -> TrackerSignals:
    return TrackerSignals.from_motion(synthetic_motion("crouch", seconds=3.0, fps=DENSE, seed=2))


def test_uniform_60hz_comes_back_unchanged():
    sig = TrackerSignals.from_motion(synthetic_motion("reach", seconds=2.0, seed=1), num_inputs=4)
    for times in (None, 1234.5 + np.arange(120) / 60.0):  # also on a device clock far from 0
        sig.times = times
        out = resample_tracker_signals(sig, fps=60.0)
        assert out.signals.fps == 60.0 and out.signals.joints == (15, 20, 21, 0) and not out.gap.any()
        np.testing.assert_allclose(out.times, sig.frame_times(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(out.signals.positions, sig.positions, rtol=0, atol=1e-9)
        np.testing.assert_allclose(out.signals.rotations, sig.rotations, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(out.source_times, sig.frame_times())


@pytest.mark.parametrize("rate", [90, 72, 120, 30])
def test_any_rate_resamples_to_the_true_60hz_signals(dense_crouch, rate):
    truth = _subsample(dense_crouch, DENSE // 60, DENSE)
    src = _subsample(dense_crouch, DENSE // rate, DENSE)
    out = resample_tracker_signals(src)
    last = src.times[-1]
    assert len(out.times) == int(np.floor(last * 60 + 1e-6)) + 1  # 2.9861 s at 72 Hz -> 180 frames
    np.testing.assert_allclose(np.diff(out.times), 1 / 60, rtol=0, atol=1e-12)
    assert out.times[0] == 0.0 and out.times[-1] <= last and not out.gap.any()
    pos_max, pos_mean, rot_max = _errors(out.signals, truth)
    assert pos_max < (1e-4 if rate == 30 else 2e-5), pos_max  # metres: 0.1 mm at 30 Hz, 0.02 mm above
    assert rot_max < (0.05 if rate == 30 else 0.01), rot_max  # degrees
    if rate % 60:  # 120 Hz holds every 60 Hz frame exactly; the others interpolate
        assert pos_mean < 0.1 * _linear_mean_error(src, out.times, truth)


def test_jittered_90hz_log_resamples_to_the_true_60hz_signals():
    dense = TrackerSignals.from_motion(synthetic_motion("crouch", seconds=3.0, fps=900, seed=2))
    truth = _subsample(dense, 15, 900)
    idx = np.arange(0, 2700 - 10, 10) + np.random.default_rng(0).integers(-2, 3, 269)  # +-2.2 ms of jitter
    idx[0] = 0
    src = TrackerSignals(dense.rotations[idx], dense.positions[idx], dense.joints, 90.0, times=idx / 900)
    assert np.ptp(np.diff(src.times)) > 0.008  # the intervals range over 6.7-15.6 ms
    out = resample_tracker_signals(src)
    assert not out.gap.any()
    pos_max, pos_mean, rot_max = _errors(out.signals, truth)
    assert pos_max < 2e-5 and rot_max < 0.01, (pos_max, rot_max)
    assert pos_mean < 0.1 * _linear_mean_error(src, out.times, truth)


def _real_clip(bandai_bvh_dir, name):
    from avatarposer.data.retarget import retarget_bvh

    return retarget_bvh(next(bandai_bvh_dir.glob(f"*_{name}.bvh")), fps=30.0)  # the file's own 30 Hz frames


@pytest.mark.parametrize("name", ["walk_normal_001", "wave-both-hands_normal_001"])
def test_real_clip_at_headset_rates_resamples_to_60hz(bandai_bvh_dir, name):
    """Ground truth: the mocap clip as a C2 curve (``motion_at_times``), its trackers sampled at each rate."""
    clip = _real_clip(bandai_bvh_dir, name)
    end = (clip.num_frames - 1) / clip.fps

    def trackers(times):
        sig = TrackerSignals.from_motion(motion_at_times(clip, times))
        sig.times = times
        return sig

    truth = trackers(np.arange(int(end * 60 + 1e-6) + 1) / 60)
    rng = np.random.default_rng(1)
    jittered = np.arange(int(end * 90) + 1) / 90
    jittered[1:-1] += rng.uniform(-0.002, 0.002, len(jittered) - 2)
    for rate, times in ((90, None), (72, None), (120, None), (30, None), ("90 +-2 ms", jittered)):
        src = trackers(times if times is not None else np.arange(int(end * rate + 1e-6) + 1) / rate)
        out = resample_tracker_signals(src)
        assert not out.gap.any() and len(out.times) >= len(truth.times) - 1
        pos_max, pos_mean, rot_max = _errors(out.signals, truth)
        worst = (3e-3, 0.2) if rate == 30 else (5e-4, 0.1)  # [m], [deg]
        assert pos_max < worst[0] and rot_max < worst[1], (rate, pos_max, rot_max)
        if rate != 120:
            assert pos_mean < 0.25 * _linear_mean_error(src, out.times, truth), rate


def _with_dropout(sig: TrackerSignals, start: float, seconds: float) -> TrackerSignals:
    t = sig.frame_times()
    keep = ~((t > start) & (t < start + seconds))
    return TrackerSignals(sig.rotations[keep], sig.positions[keep], sig.joints, sig.fps, times=t[keep])


def test_gaps_over_100ms_are_flagged_and_bridged_linearly(dense_crouch):
    truth = _subsample(dense_crouch, DENSE // 60, DENSE)
    log = _subsample(dense_crouch, DENSE // 90, DENSE)
    long = _with_dropout(log, 1.0, 0.15)  # samples at 1.0 and 1.1556 s: a 156 ms interval
    assert np.diff(long.times).max() == pytest.approx(14 / 90) and 14 / 90 > GAP_SECONDS
    out = resample_tracker_signals(long)
    np.testing.assert_array_equal(np.flatnonzero(out.gap), np.arange(61, 70))  # 1.0167 .. 1.15 s; 1.0 s is a sample
    a, b = np.flatnonzero(long.times == 1.0)[0], np.flatnonzero(long.times == 1.0)[0] + 1
    w = (out.times[out.gap] - long.times[a]) / (long.times[b] - long.times[a])
    bridge = long.positions[a] + w[:, None, None] * (long.positions[b] - long.positions[a])
    np.testing.assert_allclose(out.signals.positions[out.gap], bridge, atol=1e-12)
    outside = (out.times < 0.9) | (out.times > 1.25)  # splines stop at the gap: far from it, still the truth
    assert _errors(TrackerSignals(out.signals.rotations[outside], out.signals.positions[outside], log.joints, 60.0),
                   TrackerSignals(truth.rotations[outside], truth.positions[outside], log.joints, 60.0))[0] < 2e-5

    short = _with_dropout(log, 1.0, 0.05)  # a 56 ms interval: not a gap, the spline runs through
    out = resample_tracker_signals(short)
    assert not out.gap.any() and np.diff(short.times).max() == pytest.approx(5 / 90)
    assert _errors(out.signals, truth)[0] < 2e-4


def test_lost_trackers_are_filled_and_flagged(tmp_path):
    sig = TrackerSignals.from_motion(synthetic_motion("reach", seconds=2.0, fps=90.0, seed=3))
    sig.positions, sig.rotations = sig.positions.copy(), sig.rotations.copy()
    t = sig.frame_times()
    lost = np.zeros((len(t), 3), bool)
    lost[(t > 0.5) & (t < 0.7), 1] = True  # left wrist lost for 200 ms
    lost[(t > 1.2) & (t < 1.23), 2] = True  # right wrist lost for 2 frames
    truth = resample_tracker_signals(sig)
    sig.positions[lost], sig.rotations[lost] = np.nan, np.nan
    sig.missing = lost
    save_tracker_log(sig, tmp_path / "lost.csv")
    out = resample_tracker_signals(load_tracker_log(tmp_path / "lost.csv", allow_missing=True))
    assert np.isfinite(out.signals.positions).all() and out.signals.missing is None
    flagged = out.times[out.gap]
    np.testing.assert_allclose(flagged, np.arange(31, 42) / 60)  # inside (0.5, 0.7) s, the samples on either side
    np.testing.assert_allclose(out.signals.positions[:, [0, 2]], truth.signals.positions[:, [0, 2]], atol=2e-4)
    np.testing.assert_allclose(out.signals.positions[~out.gap], truth.signals.positions[~out.gap], atol=2e-4)
    # head only: fewer than 2 samples of a tracker cannot be interpolated
    sig.missing = np.zeros_like(lost)
    sig.missing[1:, 0] = True
    sig.positions[1:, 0] = np.nan
    with pytest.raises(ValueError, match=r"tracker 0 \(SMPL joint 15\) has 1 valid samples"):
        resample_tracker_signals(sig)


def test_resample_rejects_bad_arguments():
    sig = TrackerSignals.from_motion(synthetic_motion("reach", seconds=0.5))
    for fps in (0.0, -60.0, np.nan):
        with pytest.raises(ValueError, match="fps must be a finite rate > 0"):
            resample_tracker_signals(sig, fps)
    one = TrackerSignals(sig.rotations[:1], sig.positions[:1], sig.joints, 60.0)
    with pytest.raises(ValueError, match="need at least 2 frames, got 1"):
        resample_tracker_signals(one)
    two = TrackerSignals(sig.rotations[:2], sig.positions[:2], sig.joints, 60.0, times=[0.0, 0.05])
    out = resample_tracker_signals(two)  # 2 samples: linear and slerp
    assert len(out.times) == 4  # 0, 1/60, 2/60, 3/60 s
    np.testing.assert_allclose(out.signals.positions[1], sig.positions[0] + (sig.positions[1] - sig.positions[0]) / 3,
                               atol=1e-12)


# ----------------------------------------------------------- motion_at_times ---

def _joint_positions(motion: Motion) -> np.ndarray:
    return motion.forward_kinematics()[0]


def test_motion_at_its_own_frame_times_is_itself():
    motion = synthetic_motion("walk", seconds=1.5, seed=4)
    for start in (0.0, 1234.5):
        out = motion_at_times(motion, start + np.arange(motion.num_frames) / 60.0, start=start)
        assert out.fps == 60.0 and out.num_frames == 90
        np.testing.assert_allclose(Rotation.from_rotvec(out.poses.reshape(-1, 3)).as_matrix(),
                                   Rotation.from_rotvec(motion.poses.reshape(-1, 3)).as_matrix(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(out.trans, motion.trans, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(out.rest_joints, motion.rest_joints)


def test_motion_at_times_clamps_and_takes_the_nominal_rate():
    motion = synthetic_motion("reach", seconds=1.0, seed=4)
    times = np.array([-0.5, 0.0, 0.5, 0.99, 1.0, 3.0])
    out = motion_at_times(motion, times)
    np.testing.assert_allclose(out.trans[[0, 1]], motion.trans[[0, 0]], atol=1e-12)  # before the start: frame 0
    np.testing.assert_allclose(out.trans[[4, 5]], motion.trans[[-1, -1]], atol=1e-12)  # 59/60 s is the last frame
    np.testing.assert_allclose(out.trans[2], motion.trans[30], atol=1e-12)  # 0.5 s is frame 30
    assert out.fps == pytest.approx(1 / np.mean([0.5, 0.5, 0.49]), abs=1e-3)  # the intervals near the median 0.49 s
    jittered = np.arange(200) / 90 + np.random.default_rng(0).uniform(-0.002, 0.002, 200)
    assert abs(motion_at_times(motion, np.sort(jittered)).fps - 90.0) < 0.25
    assert motion_at_times(motion, [0.25]).fps == 60.0  # one timestamp: the motion's rate
    for bad in ([0.0, 0.1, 0.1], [0.0, np.nan], np.zeros((2, 2)), []):
        with pytest.raises(ValueError, match="motion_at_times: times must be"):
            motion_at_times(motion, np.asarray(bad, dtype=float))


def _slerp_and_linear(motion: Motion, times: np.ndarray) -> Motion:
    """The C1 baseline the splines replaced: slerp of every joint rotation and linear ``trans`` between frames."""
    i, w = locate(np.arange(motion.num_frames) / motion.fps, times)
    trans = motion.trans[i] + w[:, None] * (motion.trans[i + 1] - motion.trans[i])
    poses = np.stack([slerp(Rotation.from_rotvec(motion.poses[i, j]), Rotation.from_rotvec(motion.poses[i + 1, j]),
                            w).as_rotvec() for j in range(motion.poses.shape[1])], 1)
    return Motion(poses, trans, motion.rest_joints, 1.0 / np.median(np.diff(times)))


def test_motion_at_times_is_c2_and_beats_slerp():
    dense = synthetic_motion("crouch", seconds=3.0, fps=DENSE, seed=2)
    coarse = Motion(dense.poses[::DENSE // 30], dense.trans[::DENSE // 30], dense.rest_joints, 30.0)
    truth = _joint_positions(Motion(dense.poses[::DENSE // 60], dense.trans[::DENSE // 60], dense.rest_joints, 60.0))
    t60 = np.arange(179) / 60.0
    spline = np.linalg.norm(_joint_positions(motion_at_times(coarse, t60)) - truth[:179], axis=-1)
    slerp = np.linalg.norm(_joint_positions(_slerp_and_linear(coarse, t60)) - truth[:179], axis=-1)
    assert spline.mean() < 0.1 * slerp.mean() and spline.max() < 2e-4, (spline.max(), slerp.max())

    # C2: the peak acceleration of the curve does not grow as the sampling step shrinks
    # (a C1 interpolant, like slerp or linear trans, has kinks whose finite-difference peak grows as 1/h).
    def peak_acceleration(rate):
        t = np.arange(0.5, 2.5, 1 / rate)
        out = motion_at_times(coarse, t)
        acc = np.diff(out.trans, 2, axis=0) * rate ** 2
        rot = Rotation.from_rotvec(out.poses[:, 4])  # the left knee
        omega = (rot[:-1].inv() * rot[1:]).as_rotvec() * rate
        return np.abs(acc).max(), np.abs(np.diff(omega, axis=0) * rate).max()

    coarse_peak, fine_peak = np.array(peak_acceleration(300)), np.array(peak_acceleration(900))
    np.testing.assert_allclose(fine_peak, coarse_peak, rtol=0.1)
    slerp = _slerp_and_linear(coarse, np.arange(0.5, 2.5, 1 / 900))
    slerp_acc = np.abs(np.diff(slerp.trans, 2, axis=0)).max() * 900 ** 2
    assert slerp_acc > 3 * fine_peak[0]  # the check above would catch linear interpolation


def test_60_to_90_to_60_round_trip():
    motion = synthetic_motion("reach", seconds=2.0, seed=5)
    t90 = np.arange(179) / 90.0  # the last at 1.9778 s, within the motion's 119/60 s
    at90 = motion_at_times(motion, t90)
    assert at90.fps == 90.0 and at90.num_frames == 179
    back = motion_at_times(at90, np.arange(119) / 60.0)
    err = np.linalg.norm(_joint_positions(back) - _joint_positions(motion.slice(0, 119)), axis=-1)
    assert err.max() < 1e-4, err.max()
    # the same for tracker signals through resample_tracker_signals
    sig = TrackerSignals.from_motion(motion)
    trip = resample_tracker_signals(resample_tracker_signals(sig, 90.0).signals, 60.0)
    assert len(trip.times) == 119 and _errors(trip.signals, sig)[0] < 1e-4


def test_real_clip_60_to_90_to_60_round_trip(bandai_bvh_dir):
    clip = _real_clip(bandai_bvh_dir, "run_active_001")
    end = (clip.num_frames - 1) / clip.fps
    at60 = motion_at_times(clip, np.arange(int(end * 60 + 1e-6) + 1) / 60)
    at90 = motion_at_times(at60, np.arange(int(end * 90 + 1e-6) + 1) / 90)
    back = motion_at_times(at90, np.arange(at60.num_frames) / 60)
    err = np.linalg.norm(_joint_positions(back) - _joint_positions(at60), axis=-1)
    assert err.max() < 2e-4, err.max()  # a run: 0.04 mm measured


def test_short_motions_use_slerp_and_linear():
    poses = np.zeros((3, 22, 3))
    poses[:, 0] = [[0, 0, 0], [0, 0, 1.0], [0, 0, 1.5]]
    motion = Motion(poses, [[0, 0, 0], [1.0, 0, 0], [1.5, 0, 0]], np.zeros((22, 3)), 10.0)
    out = motion_at_times(motion, [0.05, 0.15])
    np.testing.assert_allclose(out.poses[:, 0], [[0, 0, 0.5], [0, 0, 1.25]], atol=1e-12)
    np.testing.assert_allclose(out.trans[:, 0], [0.5, 1.25], atol=1e-12)
    single = motion_at_times(motion.slice(1, 2), [0.0, 1.0])
    np.testing.assert_allclose(single.poses[:, 0], [[0, 0, 1.0], [0, 0, 1.0]])
