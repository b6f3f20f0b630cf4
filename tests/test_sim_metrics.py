"""Tests of sim_eval.metrics on constructed motions with known answers, and of the ``sim-eval`` command."""
import argparse
import dataclasses
import json
import tracemalloc

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import mjcf
from avatarposer.evaluate.metrics import JERK_UNIT, position_metrics
from avatarposer.data.motion import Motion, MotionFileError
from avatarposer.geometry.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS
from avatarposer.data.synthetic import synthetic_motion
from avatarposer.cli import sim_eval as cli
from sim_eval.metrics import (DYNAMIC_KEYS, KINEMATIC_KEYS, evaluate_plausibility, geom_lowest_heights,
                              geom_lowest_points, humanoid_for, plausibility_metrics)
from sim_eval.replay import motion_to_qpos, replay_kinematics
from sim_eval.thresholds import Thresholds

FPS = 60.0
G = 9.81


def _standing(frames: int = 60) -> Motion:
    """Upright T-pose, still, its lowest point exactly on the floor."""
    poses = np.zeros((frames, 22, 3))
    poses[:, 0] = Rotation.from_matrix(BODY_TO_WORLD).as_rotvec()
    motion = Motion(poses, np.zeros((frames, 3)), NEUTRAL_REST_JOINTS, FPS)
    model = humanoid_for(motion)
    traj = replay_kinematics(model, motion_to_qpos(motion.slice(0, 2)))
    lowest = geom_lowest_points(model, traj.geom_xpos, traj.geom_xmat)[0, 1:, 2].min()
    return dataclasses.replace(motion, trans=motion.trans - [0, 0, lowest])


def _shifted(motion: Motion, offset) -> Motion:
    return dataclasses.replace(motion, trans=motion.trans + np.asarray(offset))


def test_lowest_points_match_dense_surface_samples():
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(pos=[0, 0, 1])
    body.add_freejoint()
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.05, 0.2, 0])
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.1, 0.2, 0.05], pos=[0.3, 0, 0])
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.07, 0, 0], pos=[0, 0.4, 0])
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=[0.1, 0.05, 0.2], pos=[0, -0.4, 0])
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.06, 0.15, 0], pos=[-0.4, 0, 0])
    model = spec.compile()
    data = mujoco.MjData(model)
    quats = Rotation.random(50, random_state=3).as_quat(scalar_first=True)
    xpos, xmat = np.empty((50, 5, 3)), np.empty((50, 5, 3, 3))
    for i, q in enumerate(quats):
        data.qpos[3:7] = q
        mujoco.mj_kinematics(model, data)
        xpos[i], xmat[i] = data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3)
    low = geom_lowest_points(model, xpos, xmat)
    # dense samples of each surface in its local frame
    u = Rotation.random(20000, random_state=4).apply([1.0, 0, 0])
    cap = u * 0.05 + np.outer(np.sign(u[:, 2]), [0, 0, 0.2])
    box = np.clip(u * 10, -1, 1) * [0.1, 0.2, 0.05]
    sph = u * 0.07
    ell = u * [0.1, 0.05, 0.2]
    ang, h = np.random.default_rng(5).uniform(0, 2 * np.pi, 20000), np.random.default_rng(6).uniform(-0.15, 0.15, 20000)
    cyl = np.concatenate([np.stack([0.06 * np.cos(ang), 0.06 * np.sin(ang), h], 1),
                          np.stack([0.06 * np.cos(ang), 0.06 * np.sin(ang), np.sign(h) * 0.15], 1)])
    for g, pts in enumerate((cap, box, sph, ell, cyl)):
        z = (xpos[:, g, None, 2] + np.einsum("tj,vj->tv", xmat[:, g, 2, :], pts)).min(1)
        assert np.all(low[:, g, 2] <= z + 1e-9) and np.all(z - low[:, g, 2] < 3e-3), g
    assert np.all(low[:, :, 2] < xpos[:, :, 2])
    np.testing.assert_allclose(geom_lowest_heights(model, xpos, xmat), low[..., 2], atol=1e-12)
    np.testing.assert_allclose(geom_lowest_points(model, xpos, xmat, [3, 1]), low[:, [3, 1]])


def test_lowest_points_of_skin_hull_meshes():
    from test_humanoid import _toy_body_model

    model = mjcf.compile_humanoid(body_model=_toy_body_model())
    motion = Motion(Rotation.random(30 * 22, random_state=1).as_rotvec().reshape(30, 22, 3), np.zeros((30, 3)),
                    _model_rest(model), FPS)
    traj = replay_kinematics(model, motion_to_qpos(motion))
    low = geom_lowest_points(model, traj.geom_xpos, traj.geom_xmat)
    np.testing.assert_allclose(geom_lowest_heights(model, traj.geom_xpos, traj.geom_xmat), low[..., 2], atol=1e-12)
    knee = model.geom("left_knee_geom").id
    verts = model.mesh_vert[model.mesh_vertadr[model.geom_dataid[knee]]:][:model.mesh_vertnum[model.geom_dataid[knee]]]
    world = traj.geom_xpos[:, knee, None] + np.einsum("tij,vj->tvi", traj.geom_xmat[:, knee], verts)
    np.testing.assert_allclose(low[:, knee, 2], world[..., 2].min(1), atol=1e-12)


def _model_rest(model) -> np.ndarray:
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    return data.xpos[list(mjcf.JOINT_BODIES)].copy()


def test_still_standing_pose_scores_zero():
    report = evaluate_plausibility(_standing())
    s = report.scalars
    assert list(s) == [*KINEMATIC_KEYS, *DYNAMIC_KEYS]
    for key in ("foot_skate_speed_cm_s", "foot_skate_ratio", "penetration_mean_cm", "penetration_max_cm",
                "floating_mean_cm", "jitter_m_s3", "self_contacts_per_frame"):
        assert s[key] == pytest.approx(0.0, abs=1e-9), key
    assert s["residual_force_bw"] < 1e-6 and s["residual_torque_m"] < 1e-6
    assert s["contact_force_bw"] == pytest.approx(1.0, rel=1e-6)  # the floor carries the whole weight
    assert np.abs(report.curves["ground_height"]).max() < 1e-12
    assert np.isnan(report.curves["residual_force"][[0, -1]]).all()


@pytest.mark.parametrize("speed", [0.3, 1.0])
def test_foot_sliding_at_a_known_speed(speed):
    motion = _standing(30)
    t = np.arange(30) / FPS
    sliding = _shifted(motion, np.stack([speed * t, np.zeros(30), np.zeros(30)], 1))
    s = plausibility_metrics(sliding, dynamics=False)
    assert s["foot_skate_speed_cm_s"] == pytest.approx(100 * speed, rel=1e-6)
    assert s["foot_skate_median_cm_s"] == pytest.approx(100 * speed, rel=1e-6)
    assert s["foot_skate_ratio"] == (1.0 if speed > Thresholds().skate_speed else 0.0)
    assert s["foot_contact_ratio"] == 1.0
    lifted = plausibility_metrics(_shifted(sliding, [0, 0, 0.1]), dynamics=False)
    assert lifted["foot_skate_speed_cm_s"] == 0.0  # moving in the air is not skating


@pytest.mark.parametrize("sink, contact", [(0.05, True), (0.15, False)])
def test_a_sole_moving_vertically_is_not_in_contact(sink, contact):
    """Sliding 0.3 m/s inside the 5 mm band while sinking at ``sink`` m/s: contact only under contact_speed."""
    t = np.arange(6) / FPS
    motion = _shifted(_standing(6), np.stack([0.3 * t, 0 * t, 0.0045 - sink * t], 1))
    s = plausibility_metrics(motion, dynamics=False)
    assert s["foot_contact_ratio"] == (1.0 if contact else 0.0)
    assert s["foot_skate_speed_cm_s"] == pytest.approx(30.0 if contact else 0.0, rel=1e-6)


def test_a_foot_brushing_past_the_floor_is_not_a_contact():
    """In the air but for 3 frames on the floor at 3 m/s (a swing foot's pass): shorter than contact_window."""
    frames = 40
    t = np.arange(frames) / FPS
    z = np.where(np.abs(np.arange(frames) - 20) <= 1, 0.0, 0.1)
    s = plausibility_metrics(_shifted(_standing(frames), np.stack([3.0 * t, 0 * t, z], 1)), dynamics=False)
    assert 3 < Thresholds().contact_window * FPS
    assert s["foot_contact_ratio"] == 0.0 and s["foot_skate_speed_cm_s"] == 0.0
    longer = np.where(np.abs(np.arange(frames) - 20) <= 6, 0.0, 0.1)  # 13 frames on the floor: a skid
    skid = plausibility_metrics(_shifted(_standing(frames), np.stack([3.0 * t, 0 * t, longer], 1)), dynamics=False)
    assert skid["foot_skate_speed_cm_s"] == pytest.approx(300.0, rel=1e-6) and skid["foot_skate_ratio"] > 0


def test_skating_is_the_slip_over_a_contact_window():
    """Still, 4 frame pairs sliding at 1 m/s, still: every window covering the slide reads its share, the median 0."""
    frames = 61
    x = np.clip(np.arange(frames) - 20, 0, 4) / FPS
    s = plausibility_metrics(_shifted(_standing(frames), np.stack([x, 0 * x, 0 * x], 1)), dynamics=False)
    w = round(Thresholds().contact_window * FPS)
    assert s["foot_skate_median_cm_s"] == pytest.approx(0.0, abs=1e-9)
    # each sliding pair lies in w windows of w / FPS seconds: the mean is the displacement * FPS over the windows
    assert s["foot_skate_speed_cm_s"] == pytest.approx(100 * x[-1] * FPS / (frames - w), rel=1e-6)
    noisy = _shifted(_standing(frames), np.random.default_rng(0).normal(0, 0.001, (frames, 3)) * [1, 1, 0])
    per_pair = plausibility_metrics(noisy, thresholds=Thresholds(contact_window=0.0), dynamics=False)
    windowed = plausibility_metrics(noisy, dynamics=False)
    assert windowed["foot_skate_speed_cm_s"] < 0.5 * per_pair["foot_skate_speed_cm_s"]  # 1 mm noise averages out


def test_hinge_model_gives_the_same_metrics():
    motion = _shifted(_standing(10), [0, 0, -0.02])
    hinge = plausibility_metrics(motion, mjcf.compile_humanoid(joint_type="hinge"))
    ball = plausibility_metrics(motion)
    assert hinge == pytest.approx(ball, abs=1e-9)


def test_penetration_and_floating_depths():
    s = plausibility_metrics(_shifted(_standing(10), [0, 0, -0.03]), dynamics=False)
    assert s["penetration_mean_cm"] == pytest.approx(3.0) and s["penetration_max_cm"] == pytest.approx(3.0)
    assert s["penetration_ratio"] == 1.0 and s["floating_ratio"] == 0.0
    s = plausibility_metrics(_shifted(_standing(10), [0, 0, 0.003]), dynamics=False)  # within the 5 mm tolerance
    assert s["penetration_ratio"] == 0.0 and s["floating_ratio"] == 0.0 and s["floating_mean_cm"] == 0.0
    s = plausibility_metrics(_shifted(_standing(10), [0, 0, 0.10]), dynamics=False)
    assert s["floating_mean_cm"] == pytest.approx(10.0) and s["floating_ratio"] == 1.0


def test_jitter_of_a_cubic_translation():
    motion = _standing(40)
    t = np.arange(40) / FPS
    a = 2.0  # x = a t^3 -> jerk 6a for every joint
    s = plausibility_metrics(_shifted(motion, np.stack([a * t ** 3, 0 * t, 0 * t], 1)), dynamics=False)
    assert s["jitter_m_s3"] == pytest.approx(6 * a, rel=1e-6)


def test_jitter_is_evals_jitter_in_m_s3():
    motion = _standing(30)
    rng = np.random.default_rng(0)
    shaky = dataclasses.replace(motion, poses=motion.poses + 0.02 * rng.normal(size=motion.poses.shape))
    s = plausibility_metrics(shaky, dynamics=False)
    report = evaluate_plausibility(shaky, dynamics=False)
    eval_jitter = position_metrics(shaky.forward_kinematics()[0], motion.forward_kinematics()[0], FPS)["jitter"]
    assert s["jitter_m_s3"] == pytest.approx(eval_jitter * JERK_UNIT, rel=1e-6)  # eval reports 10^2 m/s^3
    assert s["jitter_m_s3"] == pytest.approx(report.curves["jerk"].mean(), rel=1e-12) and len(report.curves["jerk"]) == 27


def test_self_penetration_of_an_arm_through_the_chest():
    motion = _standing(4)
    poses = motion.poses.copy()
    poses[2:, 16] = Rotation.from_euler("y", -100, degrees=True).as_rotvec()  # left upper arm across the front
    poses[2:, 18] = Rotation.from_euler("y", -120, degrees=True).as_rotvec()  # forearm into the chest
    report = evaluate_plausibility(dataclasses.replace(motion, poses=poses), dynamics=False)
    np.testing.assert_array_equal(report.curves["self_contacts"][:2], 0)
    assert (report.curves["self_contacts"][2:] > 0).all()
    assert report.scalars["self_contact_ratio"] == 0.5
    assert report.scalars["self_penetration_mean_cm"] > 0.5


def test_free_fall_needs_no_force_and_hovering_needs_the_weight():
    t = np.arange(60) / FPS
    falling = _shifted(_standing(60), np.stack([0 * t, 0 * t, 10.0 - 0.5 * G * t ** 2], 1))
    s = plausibility_metrics(falling)
    assert s["residual_force_bw"] < 1e-6 and s["residual_torque_m"] < 1e-6 and s["contact_force_bw"] == 0.0
    assert s["flight_ratio"] == 1.0 and s["floating_mean_cm"] == 0.0  # ballistic: flight, not floating
    hovering = plausibility_metrics(_shifted(_standing(20), [0, 0, 1.0]))
    assert hovering["residual_force_bw"] == pytest.approx(1.0, rel=1e-6)
    assert hovering["residual_force_max_bw"] == pytest.approx(1.0, rel=1e-6)
    weight = mjcf.body_weight(humanoid_for(_standing(2)))
    assert hovering["residual_force_n"] == pytest.approx(weight, rel=1e-6)
    assert hovering["flight_ratio"] == 0.0 and hovering["floating_mean_cm"] == pytest.approx(100.0)


def test_residual_window_averages_capture_noise_in_flight():
    """A free fall with +-1 mm frame-to-frame noise at 30 fps: per frame it needs about 0.5 g, over 0.1 s little."""
    t = np.arange(30) / 30.0
    noise = 0.001 * (-1.0) ** np.arange(30)
    falling = _shifted(_standing(30), np.stack([0 * t, 0 * t, 10.0 - 0.5 * G * t ** 2 + noise], 1))
    falling = dataclasses.replace(falling, fps=30.0)
    per_frame = plausibility_metrics(falling, thresholds=Thresholds(residual_window=0.0))["residual_force_bw"]
    windowed = plausibility_metrics(falling)["residual_force_bw"]
    assert per_frame == pytest.approx(4 * 0.001 * 30 ** 2 / G, rel=1e-3)  # a second difference of 4 mm / h^2
    assert windowed < 0.4 * per_frame  # 3 frames: +1 -1 +1 of it


def test_ground_support_explains_the_force_first_then_the_torque():
    """One point under the pelvis: it can carry the weight but no torque about the vertical or sideways."""
    from sim_eval.metrics import ground_support

    weight = 700.0
    for torque in ([0.0, 0.0, 5.0], [3.0, 0.0, 0.0]):
        wrench = np.array([[0.0, 0.0, weight, *torque]])
        residual, normal = ground_support(wrench, np.array([[0.0, 0, 1.0]]), np.eye(3)[None],
                                          np.zeros((1, 1, 3)), 0.02, 1.0)
        np.testing.assert_allclose(residual[0, :3], 0.0, atol=1e-6)  # a joint fit would tilt the force instead
        np.testing.assert_allclose(residual[0, 3:], torque, atol=1e-6)
        assert normal[0] == pytest.approx(weight)
    residual, _ = ground_support(np.array([[0.0, 0, 1, 0, 0, 0]]), np.zeros((1, 3)), np.eye(3)[None],
                                 np.array([[[0.0, 0, 0.5]]]), 0.02, 1.0, heights=np.zeros((1, 1)))
    np.testing.assert_allclose(residual, 0.0, atol=1e-9)  # ``heights`` decides which points may push


def test_root_wrench_torque_uses_the_free_joint_frame():
    """A body standing on one toe corner tilted: the ground's torque must agree with mj_jac."""
    from sim_eval.metrics import ground_support

    model = humanoid_for(_standing(2))
    data = mujoco.MjData(model)
    data.qpos[:3] = [0.1, 0.2, 1.0]
    data.qpos[3:7] = Rotation.from_euler("xyz", [30, -20, 50], degrees=True).as_quat(scalar_first=True)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    point, force = np.array([0.3, -0.1, 0.0]), np.array([5.0, -3.0, 40.0])
    jacp = np.zeros((3, model.nv))
    mujoco.mj_jac(model, data, jacp, None, point, 1)
    wrench = jacp[:, :6].T @ force  # generalised root force of the contact force
    residual, normal = ground_support(wrench[None], data.xpos[1][None], data.xmat[1].reshape(1, 3, 3),
                                      point[None, None], 0.02, 1.0)
    assert np.abs(residual).max() < 1e-6 * np.abs(wrench).max() and normal[0] == pytest.approx(40.0, rel=1e-6)


def test_thresholds_reject_negative_values():
    with pytest.raises(ValueError, match="Thresholds.skate_speed must be a finite number >= 0"):
        Thresholds(skate_speed=-1.0)


def test_cli_table_json_and_plots(tmp_path, capsys):
    pred, ref = tmp_path / "pred.npz", tmp_path / "ref.npz"
    _shifted(_standing(30), [0, 0, 0.1]).save(pred)
    _standing(30).save(ref)
    defaults = {f.name: f.default for f in dataclasses.fields(Thresholds)}
    args = argparse.Namespace(motions=[pred], reference=[ref], json=tmp_path / "out" / "m.json",
                              plot=tmp_path / "plots", no_dynamics=False, **defaults)
    assert cli.run_command(args) == 0
    out = capsys.readouterr().out
    assert "floating_mean_cm" in out and "reference" in out
    doc = json.loads((tmp_path / "out" / "m.json").read_text())
    assert doc["summary"]["prediction"]["floating_mean_cm"] == pytest.approx(10.0, rel=1e-4)
    assert doc["summary"]["reference"]["floating_mean_cm"] == 0.0
    assert doc["thresholds"] == defaults
    png = (tmp_path / "plots" / "000_pred.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no such motion file"):
        cli.run_command(argparse.Namespace(**{**vars(args), "motions": [tmp_path / "x.npz"]}))
    _standing(2).slice(0, 1).save(tmp_path / "one.npz")
    with pytest.raises(MotionFileError, match=r"one\.npz: 1 frame\(s\); MuJoCo replay .* at least 2"):
        cli.run_command(argparse.Namespace(**{**vars(args), "reference": [tmp_path / "one.npz"]}))


def _busy_walk() -> Motion:
    """3 s of synthetic walk with 0.01 rad of noise on the neck and arms, 2 cm sunk for 40 frames, 10 cm up for 30
    and an arm through the chest for 20: skating, penetration, floating, flight, self-contacts and residuals."""
    walk = synthetic_motion("walk", seconds=3.0)
    poses = walk.poses.copy()
    poses[:, 12:] += 0.01 * np.random.default_rng(0).normal(size=poses[:, 12:].shape)
    poses[100:120, 16] = Rotation.from_euler("y", -100, degrees=True).as_rotvec()
    poses[100:120, 18] = Rotation.from_euler("y", -120, degrees=True).as_rotvec()
    trans = walk.trans.copy()
    trans[20:60, 2] -= 0.02
    trans[130:160, 2] += 0.1
    return Motion(poses, trans, walk.rest_joints, walk.fps, "busy walk")


def _assert_same_report(chunked, whole):
    assert list(chunked.scalars) == list(whole.scalars) and list(chunked.curves) == list(whole.curves)
    for key, value in whole.scalars.items():
        assert chunked.scalars[key] == pytest.approx(value, rel=1e-9, abs=1e-12, nan_ok=True), key
    for key, curve in whole.curves.items():
        np.testing.assert_allclose(chunked.curves[key], curve, rtol=1e-9, atol=1e-12, err_msg=key)


@pytest.mark.parametrize("chunk", [1, 7, 50])
def test_chunked_metrics_equal_the_whole_clip(chunk):
    """Chunks of 1, 7 and 50 frames (each with the overlap of its contact, jerk and residual windows) give the
    numbers of one 180-frame chunk; the whole-clip run is the old, unchunked computation."""
    motion = _busy_walk()
    whole = evaluate_plausibility(motion, chunk_frames=motion.num_frames)
    for key in ("foot_skate_speed_cm_s", "penetration_mean_cm", "floating_mean_cm", "flight_ratio", "jitter_m_s3",
                "self_contacts_per_frame", "residual_force_bw", "contact_force_bw"):
        assert whole.scalars[key] > 0, key
    _assert_same_report(evaluate_plausibility(motion, chunk_frames=chunk), whole)
    assert len(whole.curves["jerk"]) == motion.num_frames - 3
    windows = motion.num_frames - round(Thresholds().contact_window * FPS)
    assert len(whole.curves["foot_slide"]) == windows
    scalars = plausibility_metrics(motion)  # no curves, the same scalars
    assert scalars == pytest.approx(whole.scalars, rel=1e-12, nan_ok=True)


@pytest.mark.shared
def test_chunked_metrics_equal_the_whole_clip_on_real_mocap(bandai_bvh_dir):
    from avatarposer.data.retarget import retarget_bvh

    motion = retarget_bvh(next(bandai_bvh_dir.glob("*_run_active_001.bvh")))
    whole = evaluate_plausibility(motion, chunk_frames=motion.num_frames)
    _assert_same_report(evaluate_plausibility(motion, chunk_frames=13), whole)


def _long_walk(frames: int) -> Motion:
    walk = synthetic_motion("walk", seconds=20.0)
    reps = -(-frames // walk.num_frames)
    return Motion(np.tile(walk.poses, (reps, 1, 1))[:frames], np.tile(walk.trans, (reps, 1))[:frames],
                  walk.rest_joints, walk.fps, "tiled walk")


@pytest.mark.slow
@pytest.mark.parametrize("dynamics, frames, chunk", [(False, (5_000, 20_000), 1_000), (True, (1_000, 4_000), 250)])
def test_memory_is_flat_in_the_clip_length(dynamics, frames, chunk):
    """Peak traced memory of the scalar metrics of a clip and of one 4x as long, in the same chunks: the same to
    well under 100 bytes a frame (the whole-clip replay took 13 KB a frame, kinematics only)."""
    peaks = []
    plausibility_metrics(_long_walk(100), dynamics=dynamics)  # the model is compiled and cached
    for n in frames:
        motion = _long_walk(n)
        tracemalloc.start()
        evaluate_plausibility(motion, dynamics=dynamics, curves=False, chunk_frames=chunk)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    grown = (peaks[1] - peaks[0]) / (frames[1] - frames[0])
    assert grown < 100, f"peak grew {grown:.0f} bytes per frame ({peaks[0] / 1e6:.1f} -> {peaks[1] / 1e6:.1f} MB)"
    assert peaks[1] < 20 * chunk * 1e3  # under 20 KB per frame of a chunk
