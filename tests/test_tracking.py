"""The MPPI tracking controller: stands, walks a real clip, falls when it must, residual force, stitching, CLI."""
from __future__ import annotations

import dataclasses
import json
import tracemalloc

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import mjcf
from avatarposer.cli import main
from avatarposer.data.motion import Motion, MotionFileError
from avatarposer.geometry.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS
from sim_eval import mpc, tracking
from sim_eval.metrics import geom_lowest_points
from sim_eval.replay import motion_to_qpos, replay_kinematics

FAST = tracking.TrackingConfig(mppi=mpc.MPPIConfig(num_samples=8, horizon=0.25))
REPORT_KEYS = {"duration_seconds": float, "tracked_seconds": float, "fell": bool, "mpjpe_cm": float,
               "residual_force_bw": float, "cpu_seconds": float, "success": bool, "root_error_cm": float,
               "root_height_error_cm": float, "root_height_within_2cm_share": float, "target": dict}


def _standing(seconds=1.0, fps=30.0, lift=0.0) -> Motion:
    """Upright T-pose with the arms lowered, soles on the floor (plus ``lift`` [m]), held still."""
    n = int(seconds * fps) + 1
    poses = np.zeros((n, 22, 3))
    poses[:, 0] = Rotation.from_matrix(BODY_TO_WORLD).as_rotvec()
    poses[:, 16, 2], poses[:, 17, 2] = -1.2, 1.2  # shoulders: arms down
    motion = Motion(poses, np.zeros((n, 3)), NEUTRAL_REST_JOINTS, fps, "test:stand")
    model = mjcf.compile_humanoid(motion.skeleton)
    pose = replay_kinematics(model, motion_to_qpos(motion)[:1])
    lowest = geom_lowest_points(model, pose.geom_xpos, pose.geom_xmat)[..., 2].min()
    motion.trans[:, 2] = lift - lowest
    return motion


@pytest.fixture(scope="module")
def real_walk(bandai_bvh_dir) -> Motion:
    from avatarposer.data.retarget import retarget_bvh

    return retarget_bvh(next(bandai_bvh_dir.glob("*_walk_normal_001.bvh")))


@pytest.mark.slow
def test_holds_a_standing_pose_and_reports():
    result = tracking.track_motion(_standing(), config=FAST)
    assert not result.fell and result.fall_frame is None
    assert result.tracked_seconds == pytest.approx(1.0) and result.fps == tracking.FRAME_HZ
    assert result.mpjpe_cm.shape == (61,) and result.mean_mpjpe_cm < 2.0
    assert result.qpos.shape == (61, 70) and result.simulated_motion().num_frames == 61
    report = result.report()
    for key, kind in REPORT_KEYS.items():
        assert isinstance(report[key], kind), key
    assert report["residual_force_bw"] == 0.0 and not result.residual_force_n.any()
    assert report["cpu_seconds"] > 0 and json.loads(json.dumps(report)) == report
    # The floor contact (CONTACT_SOLREF, 10 ms) holds the standing soles 0.5 mm deep; MuJoCo's default 20 ms, 1.2 mm.
    model = mjcf.compile_humanoid(_standing().skeleton, joint_type="hinge")
    feet = [model.geom(name).id for name in mjcf.humanoid.FOOT_GEOMS]
    pose = replay_kinematics(model, result.qpos[30:])
    assert -geom_lowest_points(model, pose.geom_xpos, pose.geom_xmat, feet)[..., 2].min() < 0.0009


def test_torque_feedforward_holds_a_crouch_up():
    """Plain servos (no planner) on a knees-bent stance sag under the body's weight; the support torques
    (inverse dynamics with the ground carrying the root force) hold it at the target height."""
    import mujoco

    crouch = _standing(seconds=1.0, fps=60.0)
    crouch.poses[:, 4, 0] = crouch.poses[:, 5, 0] = 0.5  # knees
    crouch.poses[:, 1, 0] = crouch.poses[:, 2, 0] = -0.25  # hips
    crouch.poses[:, 7, 0] = crouch.poses[:, 8, 0] = -0.25  # ankles
    model = mjcf.compile_humanoid(crouch.skeleton)
    pose = replay_kinematics(model, motion_to_qpos(crouch)[:1])
    crouch.trans[:, 2] -= geom_lowest_points(model, pose.geom_xpos, pose.geom_xmat)[..., 2].min()
    drop = {}
    for feedforward in (False, True):
        plant = tracking.build_plant(crouch, tracking.TrackingConfig(), residual_force=False)
        ref = tracking._Reference(crouch, plant, 0.1, 10, torque_feedforward=feedforward)
        block = ref.block(0)  # the whole clip: it is shorter than a chunk
        data = mujoco.MjData(plant)
        data.qpos[:] = block.qpos[0]
        for step in range(ref.num_frames * ref.steps_per_frame - 20):
            data.ctrl[:] = block.ctrl[step + 1]
            mujoco.mj_step(plant, data)
        drop[feedforward] = block.joints[0, 0, 2] - data.xpos[1, 2]
    assert drop[False] > 0.003 and abs(drop[True]) < 0.35 * drop[False]  # 4.3 mm and 0.9 mm (0.5 of it the contact)
    torques = tracking.support_torques(plant, block.qpos, 60.0)
    assert torques.shape == (ref.num_frames, plant.nv - 6) and np.isfinite(torques).all()


def test_a_saturated_servo_stays_damped():
    """A servo target 0.6 rad away saturates the ankle servo (kp 1880 N m/rad at 0.27 rad is its 500 N m).
    With the damping inside the actuator, MuJoCo clamps it with the force: here the ankle was still at
    the 500 N m limit after 0.5 s, and in the tracker the foot flipped between -60 and +13 rad/s every
    step. As the hinge's damping, it settles smoothly."""
    import mujoco

    standing = _standing(fps=60.0)
    plant = tracking.build_plant(standing, tracking.TrackingConfig(), residual_force=False)
    plant.opt.gravity[:] = 0.0  # no floor load: the foot swings free
    data = mujoco.MjData(plant)
    data.qpos[:] = motion_to_qpos(standing, "hinge")[0]
    data.qpos[2] += 0.5
    ankle = plant.actuator("left_ankle_x")
    dof = plant.jnt_dofadr[ankle.trnid[0]]
    data.ctrl[:] = data.qpos[plant.jnt_qposadr[plant.actuator_trnid[:, 0]]]
    data.ctrl[ankle.id] += 0.6
    speed = []
    for _ in range(240):
        mujoco.mj_step(plant, data)
        speed.append(data.qvel[dof])
    assert abs(data.actuator_force[ankle.id]) < 20.0  # it got there
    flips = np.diff(np.sign(np.diff(speed))) != 0
    assert flips.mean() < 0.1 and np.abs(speed).max() < 10.0


@pytest.mark.slow
def test_floating_body_falls_without_residual_force_and_is_held_with_it():
    floating = _standing(lift=1.0)
    result = tracking.track_motion(floating, config=FAST)
    assert result.fell and 10 < result.fall_frame < 30  # below half the target height after ~0.35 s of free fall
    assert result.tracked_seconds == pytest.approx(result.fall_frame / 60.0)
    assert "fell at frame" in result.summary()
    held = tracking.track_motion(floating, residual_force=True, config=FAST)
    assert not held.fell
    assert held.report()["residual_force_bw"] == pytest.approx(1.0, rel=0.15)  # it carries the body's weight


@pytest.mark.slow
@pytest.mark.shared
def test_tracks_a_real_walk_segment_without_residual_force(real_walk):
    segment = real_walk.slice(0, 91)  # 1.5 s; plain servos fall at about 1.2 s
    result = tracking.track_motion(segment, config=FAST)
    assert not result.fell
    assert result.mean_mpjpe_cm < 10.0  # 8.0 cm with this small planner (8 rollouts, 0.25 s)
    assert result.report()["residual_force_bw"] == 0.0


@pytest.mark.shared
@pytest.mark.slow
def test_a_walk_lifted_3_cm_is_tracked_but_not_a_success(real_walk):
    """A hovering target (the predicted CMU walk floated 2.6 cm) is followed by a humanoid standing on the
    floor, its pelvis lower: the root-height criterion says so, and the report shows the target floats."""
    segment = real_walk.slice(0, 61)
    lifted = dataclasses.replace(segment, trans=segment.trans + [0.0, 0.0, 0.03])
    on_floor, hovering = (tracking.track_motion(m, config=FAST) for m in (segment, lifted))
    assert not hovering.fell and not on_floor.fell
    assert hovering.target["floating_mean_cm"] > 2.0 > on_floor.target["floating_mean_cm"]
    assert hovering.report()["root_height_error_cm"] < -1.5  # the pelvis sat lower than the target's
    assert hovering.root_height_within_fraction < 0.5 < on_floor.root_height_within_fraction
    assert not hovering.success and "not a success" in hovering.summary() and "floats" in hovering.summary()


# The default planner's quality bar on 2.5 s of a real walk (5 cm) is benchmarks/bench_tracking.py's.


def _blocks(ref: "tracking._Reference") -> dict[str, np.ndarray]:
    """Every target of ``ref``, block by block as the tracker takes them, joined (the last block's lookahead too)."""
    parts, frame, spf = {}, 0, ref.steps_per_frame
    while frame < ref.num_frames:
        block = ref.block(frame)
        own = min(block.stop, ref.num_frames) - frame
        last = block.stop >= ref.num_frames
        for key, rows in (("qpos", own), ("qvel", own), ("joints", None if last else own),
                          ("root_quat", None if last else own), ("ctrl", None if last else own * spf),
                          ("step_qvel", None if last else own * spf), ("mocap", None if last else own * spf)):
            parts.setdefault(key, []).append(getattr(block, key)[:rows])
        frame = block.stop
    return {key: np.concatenate(value) for key, value in parts.items()}


def test_targets_in_chunks_equal_the_whole_motion():
    """Blocks of 7 frames give the targets of one block: out-of-range elbows refitted continuously across the
    chunks (the refit of a jump compares with the frame before, in the previous chunk), support torques."""
    from avatarposer.data.synthetic import synthetic_motion

    walk = synthetic_motion("walk", seconds=1.0)
    poses = walk.poses.copy()
    poses[:, 18] = Rotation.from_euler("xyz", np.linspace([0, 1.5, 0], [2.5, 1.6, -2.5], walk.num_frames)).as_rotvec()
    poses[30:, 19] = Rotation.random(walk.num_frames - 30, random_state=0).as_rotvec()
    motion = Motion(poses, walk.trans, walk.rest_joints, walk.fps, "bent elbows")
    plant = tracking.build_plant(motion, tracking.TrackingConfig(), residual_force=False)
    whole = tracking._Reference(motion, plant, 0.1, 130, torque_feedforward=True)
    assert whole._refit.sum() >= 2
    want = _blocks(whole)
    assert len(want["qpos"]) == motion.num_frames and len(want["joints"]) == motion.num_frames + 130 // 8 + 2
    assert (want["joints"][motion.num_frames:] == want["joints"][motion.num_frames - 1]).all()  # held at the end
    got = _blocks(tracking._Reference(motion, plant, 0.1, 130, torque_feedforward=True, chunk_frames=7))
    for key, value in want.items():
        np.testing.assert_array_equal(got[key][:len(value)], value, err_msg=key)
    lo, hi = plant.jnt_range[1:, 0], plant.jnt_range[1:, 1]
    assert ((want["qpos"][:, 7:] >= lo - 1e-9) & (want["qpos"][:, 7:] <= hi + 1e-9)).all()


def test_tracking_in_chunks_tracks_the_same():
    floating = _standing(lift=1.0, fps=60.0)
    config = tracking.TrackingConfig(mppi=mpc.MPPIConfig(num_samples=4, horizon=0.1))
    whole = tracking.track_motion(floating, residual_force=True, config=config)
    chunked = tracking.track_motion(floating, residual_force=True, config=config, chunk_frames=4)
    np.testing.assert_array_equal(chunked.qpos, whole.qpos)
    np.testing.assert_array_equal(chunked.residual_force_n, whole.residual_force_n)
    assert len(whole.qpos) == floating.num_frames


def test_reference_memory_is_flat_in_the_motion_length():
    """The targets of a 3,000- and a 12,000-frame motion, set up and taken at the start and the end in blocks
    of 100 frames, peak at the same traced memory (computed for the whole motion up front: 20 KB a frame)."""
    peaks = []
    plant = tracking.build_plant(_standing(fps=60.0), tracking.TrackingConfig(), residual_force=False)
    for frames in (3_000, 12_000):
        motion = _standing(seconds=(frames - 1) / 60.0, fps=60.0)
        tracemalloc.start()
        ref = tracking._Reference(motion, plant, 0.1, 248, torque_feedforward=False, chunk_frames=100)
        ref.block(0)
        ref.block(frames - 1)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert (peaks[1] - peaks[0]) / 9_000 < 100, [p / 1e6 for p in peaks]


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="kd_ratio"):
        tracking.TrackingConfig(kd_ratio=0.0)
    with pytest.raises(ValueError, match="num_samples"):
        mpc.MPPIConfig(num_samples=1)
    with pytest.raises(ValueError, match="decay"):
        mpc.MPPIConfig(decay=1.5)
    one_frame = _standing().slice(0, 1)
    with pytest.raises(MotionFileError, match="at least 2"):
        tracking.track_motion(one_frame, config=FAST)


def test_mppi_weights_and_knots():
    w = mpc.mppi_weights(np.array([1.0, 2.0, np.nan, 1.0]), 0.1)
    assert w.sum() == pytest.approx(1.0) and w[2] == 0 and w[0] == pytest.approx(w[3]) and w[1] < 1e-3
    knots = np.array([[0.0], [1.0], [3.0]])
    at = np.array([0.0, 0.25, 0.5, 0.75, 2.0])
    np.testing.assert_allclose(mpc.interpolate_knots(knots, np.array([0.0, 0.5, 1.0]), at)[:, 0],
                               [0.0, 0.5, 1.0, 2.0, 3.0])
    planner = mpc.MPPIPlanner(mpc.MPPIConfig(num_samples=4, num_knots=3, horizon=1.0, decay=0.5), 1,
                              np.ones(1), np.random.default_rng(0))
    planner.knots = knots.copy()
    planner.shift(0.5)  # the plan moves half a horizon earlier and decays
    np.testing.assert_allclose(planner.knots[:, 0], [0.5, 1.5, 1.5])
    samples = planner.samples()
    assert samples.shape == (4, 3, 1) and np.array_equal(samples[0], planner.knots)


def test_stitched_walk_is_continuous_and_aligned():
    a = _standing(seconds=1.0)
    a.trans[:, 1] = -np.linspace(0.0, 1.0, a.num_frames)  # walks 1 m along -y (its facing)
    b = _standing(seconds=1.0)
    b.poses[:, 0] = (Rotation.from_euler("z", 90, degrees=True) * Rotation.from_rotvec(b.poses[:, 0])).as_rotvec()
    b.trans[:, 0] = 5.0 + np.linspace(0.0, 1.0, b.num_frames)  # faces +x, walks along +x
    s = tracking.stitch_motions([a, b], blend_seconds=0.2, search_seconds=0.0)
    n = 6
    assert s.num_frames == a.num_frames + b.num_frames - n
    joints, _ = s.forward_kinematics()
    assert np.linalg.norm(np.diff(joints[:, 0], axis=0), axis=1).max() < 0.1  # no jump at the seam
    # After the seam the second clip walks on along the first's heading (-y), from where the first was.
    np.testing.assert_allclose(joints[-1, 0, :2] - joints[0, 0, :2], [0.0, -(a.num_frames - n) / 30 - 1.0],
                               atol=1e-6)
    with pytest.raises(ValueError, match="skeleton"):
        tracking.stitch_motions([a, Motion(b.poses, b.trans, b.rest_joints * 1.1, b.fps)])
    with pytest.raises(ValueError, match="longer than"):
        tracking.stitch_motions([a, b.slice(0, 3)], blend_seconds=0.2)


def test_stitch_without_a_blend_cuts_inside_both_clips():
    """``--blend 0`` with a search once indexed one frame past the end of the first clip."""
    from avatarposer.data.synthetic import synthetic_motion

    a, b = synthetic_motion("walk", seconds=1.0, seed=0), synthetic_motion("walk", seconds=1.0, seed=1)
    cut, begin = tracking._transition(a, b, 0, 20)
    assert 1 <= cut <= a.num_frames and 0 <= begin < b.num_frames
    stitched = tracking.stitch_motions([a, b], blend_seconds=0.0, search_seconds=20 / a.fps)
    assert stitched.num_frames == cut + b.num_frames - begin


@pytest.mark.shared
def test_stitch_cuts_where_the_gait_phases_match(real_walk):
    """A real walk, then the same walk 0.4 s into its cycle: the seam matches the gait phase."""
    fps = real_walk.fps
    walk = real_walk.slice(0, int(5 * fps))
    b = walk.slice(int(0.4 * fps), walk.num_frames)
    n = int(round(0.2 * fps))
    s = tracking.stitch_motions([walk, b], blend_seconds=n / fps, search_seconds=1.0)
    joints, _ = s.forward_kinematics()
    cut, begin = tracking._transition(walk, b, n, int(round(fps)))
    feat_a, feat_b = tracking._pose_features(walk), tracking._pose_features(b)
    matched = np.abs(feat_a[cut:cut + n] - feat_b[begin:begin + n]).max()
    naive = np.abs(feat_a[-n:] - feat_b[:n]).max()
    assert matched < 0.25 * naive, (matched, naive)  # the same phase, not the ends of the clips
    assert s.num_frames == cut + n + (b.num_frames - begin) - n
    assert np.linalg.norm(np.diff(joints[:, 0], axis=0), axis=1).max() < 0.1  # no jump at the seam


@pytest.mark.shared
def test_stitch_keeps_the_stance_foot_planted_through_the_seam(bandai_walk_pair_dir):
    """Two real walks: aligned on their planted feet, the seam skates no more than the clips do."""
    from avatarposer.data.retarget import retarget_bvh
    from sim_eval.metrics import evaluate_plausibility

    a, b = (retarget_bvh(next(bandai_walk_pair_dir.glob(f"*_walk_normal_{k}.bvh"))) for k in ("004", "005"))
    n = int(round(0.5 * a.fps))
    cut, _ = tracking._transition(a, b, n, int(round(a.fps)))
    stitched = tracking.stitch_motions([a, b], blend_seconds=n / a.fps, search_seconds=1.0)
    seam = evaluate_plausibility(stitched.slice(cut - n, cut + 2 * n), dynamics=False).curves["foot_slide"]
    # Aligned on the pelvis at the blend's start instead, the planted foot slid 3.1 cm/s on average here.
    assert 100 * seam.mean() < 1.5, seam
    skate = [evaluate_plausibility(m, dynamics=False).scalars["foot_skate_speed_cm_s"] for m in (stitched, a)]
    assert skate[0] < 1.1 * skate[1], skate  # 1.21 against 0.99 cm/s with the pelvis alignment


def test_track_command_writes_report_and_motion(tmp_path, capsys):
    path = _standing(seconds=0.5).save(tmp_path / "stand.npz")
    report, sim = tmp_path / "r.json", tmp_path / "sim.npz"
    assert main(["track", str(path), str(path), "--blend", "0.1", "--seconds", "0.4", "--json", str(report),
                 "--out", str(sim), "--samples", "4", "--horizon", "0.2", "--torque-feedforward"]) == 0
    assert "tracked all 0.40 s" in capsys.readouterr().out
    values = json.loads(report.read_text())
    assert set(REPORT_KEYS) <= set(values) and values["fell"] is False and values["residual_force_bw"] == 0.0
    assert Motion.load(sim).num_frames == 25
    assert main(["track", str(path), "--json", str(tmp_path / "r.txt")]) == 2
    assert "must end in .json" in capsys.readouterr().err


@pytest.mark.slow
def test_export_track_prints_the_result(tmp_path, capsys):
    path = _standing(seconds=0.3).save(tmp_path / "stand.npz")
    assert main(["export", str(path), "--track", "--residual-force"]) == 0
    out = capsys.readouterr().out
    assert "with residual force" in out and "tracked all 0.30 s" in out


def test_trackability_row_follows_the_one_success_rule():
    result = tracking.track_motion(_standing(seconds=0.3), config=FAST)
    row = result.trackability()
    assert row["track_success"] == 1.0 and row["track_fell"] == 0.0 and np.isnan(row["track_fall_seconds"])
    assert row["track_seconds"] == pytest.approx(0.3) and row["track_mpjpe_cm"] == pytest.approx(result.mean_mpjpe_cm)
    assert result.report()["wall_seconds_per_simulated_second"] > 0
    fell = dataclasses.replace(result, fell=True, fall_frame=6)
    assert fell.trackability()["track_success"] == 0.0 and fell.trackability()["track_fall_seconds"] == 0.3
    worse = dataclasses.replace(result, mpjpe_cm=result.mpjpe_cm + tracking.SUCCESS_MPJPE_CM)
    assert not worse.success and worse.trackability()["track_success"] == 0.0


def test_eval_track_reports_prediction_and_ground_truth_per_clip(tmp_path, capsys):
    """``eval --physics --track``: each clip's prediction and its ground truth tracked, per clip and overall."""
    import torch

    from avatarposer.learn.networks import build_model
    from avatarposer.learn.checkpoint import save_weights

    torch.manual_seed(0)
    ckpt = save_weights(build_model("default", embed_dim=16, num_layers=1, num_heads=2), tmp_path / "tiny.pt")
    path = _standing(seconds=0.3).save(tmp_path / "stand.npz")
    out = tmp_path / "r.json"
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(path), "--physics", "--track", "--track-samples",
                 "4", "--track-horizon", "0.2", "--json", str(out)]) == 0
    assert "Trackability per clip" in capsys.readouterr().out
    result = json.loads(out.read_text())
    gt, pred = result["tracking"]["stand (ground truth)"], result["tracking"]["stand (tiny)"]
    assert gt["track_success"] == 1.0 and gt["track_mpjpe_cm"] < 2.0  # a standing capture is trackable
    assert pred["track_success"] == 0.0  # the untrained model's pose floats far from anything standable
    assert result["summary"]["Ground truth"]["track_success"] == 1.0
    assert result["ground_truth_sequences"][0]["track_seconds"] == pytest.approx(gt["track_seconds"])
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(path), "--track"]) == 2
    assert "--track needs --physics" in capsys.readouterr().err
