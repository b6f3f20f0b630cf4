"""Tests of mjcf.humanoid: layout, masses, feet, joint limits, timestep, self-contacts, actuators, mesh geoms,
XML, the ``mjcf`` command, geometry from the body on four rigs (Bandai, Character-Creator-like, acRNN,
DeepMimic) and the thin humanoid of the self-penetration capture floor."""
import argparse

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import mjcf
from avatarposer.data.body_model import BodyModel
from avatarposer.data.floor import foot_end_points, sole_points
from avatarposer.data.motion import Motion
from avatarposer.geometry.skeleton import BODY_TO_WORLD, JOINT_NAMES, NEUTRAL_REST_JOINTS, PARENTS, Skeleton, foot_shape
from avatarposer.cli import mjcf as cli
from mjcf.humanoid import (CONTROL_RATES_HZ, DE_LEVA_SEGMENTS, DEFAULT_MASS_KG, STANDING_POSES, body_mass_fractions,
                           joint_ranges_deg, pose_qpos)


@pytest.fixture(scope="module")
def model():
    return mjcf.compile_humanoid()


def test_layout_and_index_maps(model):
    assert (model.nbody, model.nq, model.nv) == (23, 91, 69)
    assert [model.body(i).name for i in range(1, 23)] == list(mjcf.BODY_NAMES)
    for k, name in enumerate(JOINT_NAMES):
        body = mjcf.JOINT_BODIES[k]
        assert model.body(body).name == name and mjcf.BODY_JOINTS[body - 1] == k
        parent = model.body_parentid[body]
        assert parent == (0 if PARENTS[k] < 0 else mjcf.JOINT_BODIES[PARENTS[k]])
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE and model.joint(0).name == mjcf.ROOT_JOINT
    assert all(model.jnt_type[1:] == mujoco.mjtJoint.mjJNT_BALL)
    for name in mjcf.SITE_NAMES:
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name) >= 0
    for name in (*mjcf.FOOT_GEOMS, mjcf.FLOOR_GEOM):
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0
    assert model.camera(mjcf.TRACKING_CAMERA).mode == mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM
    # bodies sit at the rest joints: qpos0 is the T-pose in the body frame
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(data.xpos[list(mjcf.JOINT_BODIES)], NEUTRAL_REST_JOINTS, atol=1e-12)
    np.testing.assert_allclose(data.site_xpos[model.site("head_site").id], NEUTRAL_REST_JOINTS[15], atol=1e-12)


def test_mass_is_an_adults_and_scales_with_size(model):
    mass = model.body_subtreemass[1]
    assert mass == pytest.approx(DEFAULT_MASS_KG)
    assert mjcf.body_weight(model) == pytest.approx(mass * 9.81)
    big = mjcf.compile_humanoid(Skeleton(NEUTRAL_REST_JOINTS * 1.1, "tall"))
    assert big.body_subtreemass[1] / mass == pytest.approx(1.1 ** 2, rel=1e-6)
    assert mjcf.compile_humanoid(mass=50.0).body_subtreemass[1] == pytest.approx(50.0)


# de Leva's segments as sums of SMPL bodies (left side; the right side mirrors it)
_SEGMENT_BODIES = {"trunk": ("pelvis", "spine1", "spine2", "spine3", "left_collar", "right_collar"),
                   "head": ("neck", "head"), "upper_arm": ("left_shoulder",), "forearm": ("left_elbow",),
                   "hand": ("left_wrist",), "thigh": ("left_hip",), "shank": ("left_knee",),
                   "foot": ("left_ankle", "left_foot")}


def test_mass_fractions_follow_de_leva(model):
    mass = model.body_subtreemass[1]
    share = {name: model.body(name).mass[0] / mass for name in JOINT_NAMES}
    assert share == pytest.approx(body_mass_fractions(), abs=1e-9)
    expected = {k: v[0] / 100 for k, v in DE_LEVA_SEGMENTS.items()}
    expected["trunk"] = sum(expected.pop(k) for k in ("upper_trunk", "mid_trunk", "lower_trunk"))
    for segment, bodies in _SEGMENT_BODIES.items():
        assert sum(share[b] for b in bodies) == pytest.approx(expected[segment], abs=0.002), segment
    assert share["pelvis"] > 0.15 and share["left_ankle"] + share["left_foot"] < 0.015
    assert share["left_hip"] == pytest.approx(share["right_hip"])
    # inertia: the thigh's about its own axis is small, the trunk's largest about the antero-posterior axis
    thigh = model.body("left_hip").inertia
    assert thigh.min() < 0.3 * thigh.max()
    np.testing.assert_allclose(model.body_ipos[model.body("left_shoulder").id],
                               0.5772 * (NEUTRAL_REST_JOINTS[18] - NEUTRAL_REST_JOINTS[16]), atol=1e-9)


def _foot_vertices(m: mujoco.MjModel, data: mujoco.MjData, geom: str) -> np.ndarray:
    """(N,3) world vertices of a mesh foot geom."""
    g = m.geom(geom).id
    mesh = m.geom_dataid[g]
    verts = m.mesh_vert[m.mesh_vertadr[mesh]:m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
    return data.geom_xpos[g] + verts @ data.geom_xmat[g].reshape(3, 3).T


@pytest.mark.parametrize("scale", [0.88, 1.0, 1.12])
def test_feet_have_a_short_rounded_heel_and_soles_on_the_floor_rule(scale):
    rest = NEUTRAL_REST_JOINTS * scale
    m = mjcf.compile_humanoid(Skeleton(rest, "scaled"))
    data = mujoco.MjData(m)
    mujoco.mj_kinematics(m, data)  # qpos0: the T-pose in the body frame, bodies at the rest joints
    for side, (ankle, toe) in (("left", (7, 10)), ("right", (8, 11))):
        heel = _foot_vertices(m, data, f"{side}_ankle_geom")
        assert rest[ankle, 2] - heel[:, 2].min() == pytest.approx(0.03 * scale, abs=1e-6)  # 3 cm behind the ankle
        sole = rest[toe, 1] - 0.03 * scale
        assert heel[:, 1].min() == pytest.approx(sole, abs=1e-6)
        assert _foot_vertices(m, data, f"{side}_foot_geom")[:, 1].min() == pytest.approx(sole, abs=1e-6)
        # rounded: no vertex at the box's back-bottom corner edge
        corner = np.hypot(heel[:, 1] - sole, heel[:, 2] - (rest[ankle, 2] - 0.03 * scale))
        assert corner.min() > 0.005 * scale
    # upright rest pose: the floor rule's sole points are the lowest points of the four foot geoms
    pos = rest @ BODY_TO_WORLD.T
    rot = np.broadcast_to(BODY_TO_WORLD, (22, 3, 3))
    points = sole_points(pos[None], rot[None], rest)[0]  # left ankle, right ankle, left toe, right toe
    data.qpos[:3] = pos[0] - [0, 0, points[:, 2].min()]
    data.qpos[3:7] = mjcf.BODY_TO_WORLD_QUAT
    mujoco.mj_kinematics(m, data)
    for point, geom in zip(points, ("left_ankle_geom", "right_ankle_geom", "left_foot_geom", "right_foot_geom")):
        lowest = _foot_vertices(m, data, geom)[:, 2].min()
        assert lowest == pytest.approx(point[2] - points[:, 2].min(), abs=1e-6)
        assert -1e-6 < lowest < 0.001  # every sole on the floor (the feet differ by 0.7 mm)


def test_timestep_integrator_and_control_decimation(model):
    assert model.opt.timestep == pytest.approx(1 / 480)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert [model.numeric(f"control_decimation_{r}hz").data[0] for r in CONTROL_RATES_HZ] == [16.0, 8.0]
    reloaded = mujoco.MjModel.from_xml_string(mjcf.humanoid_xml())
    # the XML keeps 6 digits (0.00208333 s); the decimation numerics carry the exact step counts
    assert reloaded.opt.timestep == pytest.approx(1 / 480, rel=1e-5)
    assert reloaded.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert reloaded.numeric("control_decimation_30hz").data[0] == 16
    assert mjcf.compile_humanoid(timestep=1 / 600).numeric("control_decimation_60hz").data[0] == 10
    with pytest.raises(ValueError, match="timestep must divide 1/30, 1/60 s into whole steps, got 0.0025"):
        mjcf.build_humanoid(timestep=1 / 400)


@pytest.mark.parametrize("scale", [0.88, 1.0, 1.12])
@pytest.mark.parametrize("joint_type", ["ball", "hinge"])
def test_standing_poses_have_no_self_contacts(scale, joint_type):
    m = mjcf.compile_humanoid(Skeleton(NEUTRAL_REST_JOINTS * scale, "scaled"), joint_type=joint_type)
    floor = m.geom(mjcf.FLOOR_GEOM).id
    m.geom_contype[floor] = m.geom_conaffinity[floor] = 0
    data = mujoco.MjData(m)
    for pose in STANDING_POSES.values():
        data.qpos[:] = pose_qpos(m, pose)
        data.qpos[3:7] = mjcf.BODY_TO_WORLD_QUAT
        mujoco.mj_kinematics(m, data)
        mujoco.mj_collision(m, data)
        assert data.ncon == 0
    # the arms-down pose has the hands at the sides, and the trunk fits between the hanging arms: no
    # arm-trunk pair had to be excluded (they were, with the old fixed radii: the upper arms sat in the chest)
    mujoco.mj_kinematics(m, data)
    assert data.xpos[m.body("left_wrist").id, 2] < data.xpos[m.body("left_shoulder").id, 2] - 0.4 * scale
    assert not [pair for pair in _excluded(m) if _trunk_limb(*pair)]


def test_crossed_arm_has_self_contacts(model):
    m = mjcf.compile_humanoid()
    floor = m.geom(mjcf.FLOOR_GEOM).id
    m.geom_contype[floor] = m.geom_conaffinity[floor] = 0
    data = mujoco.MjData(m)
    data.qpos[3:7] = mjcf.BODY_TO_WORLD_QUAT
    # swing the left upper arm 100 deg forward-inward and bend the elbow: forearm into the chest
    adr = m.jnt_qposadr[m.joint("left_shoulder").id]
    data.qpos[adr:adr + 4] = Rotation.from_euler("y", -100, degrees=True).as_quat(scalar_first=True)
    adr = m.jnt_qposadr[m.joint("left_elbow").id]
    data.qpos[adr:adr + 4] = Rotation.from_euler("y", -120, degrees=True).as_quat(scalar_first=True)
    mujoco.mj_kinematics(m, data)
    mujoco.mj_collision(m, data)
    assert data.ncon > 0


def test_joint_ranges_and_geom_types(model):
    knee = model.joint("left_knee")
    assert model.jnt_limited[knee.id] and knee.range[1] == pytest.approx(np.radians(150))
    for name in mjcf.FOOT_GEOMS:
        assert model.geom(name).type == mujoco.mjtGeom.mjGEOM_MESH
    assert model.geom("head_geom").type == mujoco.mjtGeom.mjGEOM_SPHERE
    hinge = mjcf.compile_humanoid(joint_type="hinge")
    np.testing.assert_allclose(np.degrees(hinge.joint("left_knee_x").range), [-5, 150])
    np.testing.assert_allclose(np.degrees(hinge.joint("left_knee_z").range), [-10, 10])
    np.testing.assert_allclose(np.degrees(hinge.joint("right_elbow_y").range), [-10, 150])
    np.testing.assert_allclose(joint_ranges_deg("right_hip"), [[-125, 30], [-45, 45], [-50, 30]])
    assert hinge.ntendon == 0 and model.ntendon == 8  # ball knees and elbows: side and hyperextension ligaments


def _bend_under_torque(joint_type: str, joint: str, axis: int, torque: float) -> np.ndarray:
    """[deg] local rotation vector of ``joint`` after 1 s of ``torque`` [N m] about its local ``axis``, no gravity."""
    m = mjcf.compile_humanoid(joint_type=joint_type)
    m.opt.gravity[:] = 0.0
    data = mujoco.MjData(m)
    if joint_type == "ball":
        dof = m.jnt_dofadr[m.joint(joint).id] + axis
    else:
        dof = m.jnt_dofadr[m.joint(f"{joint}_{'xyz'[axis]}").id]
    for _ in range(480):
        data.qfrc_applied[dof] = torque
        mujoco.mj_step(m, data)
    if joint_type == "ball":
        adr = m.jnt_qposadr[m.joint(joint).id]
        return np.degrees(Rotation.from_quat(data.qpos[adr:adr + 4], scalar_first=True).as_rotvec())
    angles = [data.qpos[m.jnt_qposadr[m.joint(f"{joint}_{a}").id]] for a in "xyz"]
    return np.degrees(Rotation.from_euler("XYZ", angles).as_rotvec())


@pytest.mark.parametrize("joint_type", ["ball", "hinge"])
def test_knee_and_elbow_bend_like_hinges(joint_type):
    for torque in (60.0, -60.0):  # sideways (varus/valgus): held near the limit, far from 90 deg
        assert abs(_bend_under_torque(joint_type, "left_knee", 2, torque)[2]) < 25.0
    assert _bend_under_torque(joint_type, "left_knee", 0, 60.0)[0] > 140.0  # flexion is free up to 150 deg
    assert np.linalg.norm(_bend_under_torque(joint_type, "left_knee", 0, -60.0)) < 30.0  # no hyperextension
    assert _bend_under_torque(joint_type, "left_elbow", 1, -20.0)[1] < -140.0  # left elbow flexes about -y
    assert abs(_bend_under_torque(joint_type, "left_elbow", 2, 20.0)[2]) < 50.0


def test_hinge_model_with_position_actuators():
    m = mjcf.compile_humanoid(joint_type="hinge", actuators=True, gains=mjcf.ActuatorGains(kp=123.0, kd=4.0))
    assert (m.nq, m.nu) == (70, 63)
    act = m.actuator("left_knee_x")
    assert act.gainprm[0] == 123.0 and act.biasprm[1] == -123.0 and act.biasprm[2] == 0.0
    assert m.dof_damping[m.joint("left_knee_x").dofadr[0]] == mjcf.humanoid.JOINT_DAMPING + 4.0  # kd on the hinge
    assert m.actuator_trnid[act.id][0] == m.joint("left_knee_x").id


def test_ball_model_with_motors():
    m = mjcf.compile_humanoid(actuators=True)
    assert m.nu == 63
    act = m.actuator("left_elbow_z")
    np.testing.assert_array_equal(act.gear, [0, 0, 1, 0, 0, 0])
    assert act.biastype == mujoco.mjtBias.mjBIAS_NONE


def test_xml_round_trip(model):
    reloaded = mujoco.MjModel.from_xml_string(mjcf.humanoid_xml())
    assert reloaded.nbody == model.nbody and reloaded.nexclude == model.nexclude
    assert reloaded.body_subtreemass[1] == pytest.approx(model.body_subtreemass[1], rel=1e-6)


def test_bad_arguments():
    with pytest.raises(ValueError, match="joint_type must be 'ball' or 'hinge'"):
        mjcf.build_humanoid(joint_type="slide")
    with pytest.raises(ValueError, match=r"mass must be positive \[kg\], got 0"):
        mjcf.build_humanoid(mass=0)


def _toy_body_model() -> BodyModel:
    """A body model whose skin is a cloud of points around each bone, skinned one-hot to it."""
    rng = np.random.default_rng(0)
    verts, owner = [], []
    for j in range(22):
        kids = [c for c, p in enumerate(PARENTS) if p == j] or [j]
        end = NEUTRAL_REST_JOINTS[kids[0]]
        t = rng.uniform(0, 1, (40, 1))
        verts.append(NEUTRAL_REST_JOINTS[j] + t * (end - NEUTRAL_REST_JOINTS[j]) + rng.normal(0, 0.03, (40, 3)))
        owner += [j] * 40
    verts = np.concatenate(verts)
    weights = np.eye(22)[owner]
    regressor = np.linalg.lstsq(verts.T, NEUTRAL_REST_JOINTS.T, rcond=None)[0].T
    return BodyModel(verts, np.zeros((len(verts), 3, 2)), regressor, np.array(PARENTS), weights, None, "toy")


def test_skin_hull_geoms_keep_rounded_feet():
    body = _toy_body_model()
    m = mjcf.compile_humanoid(body_model=body)
    assert m.geom("left_knee_geom").type == mujoco.mjtGeom.mjGEOM_MESH
    assert m.mesh(m.geom_dataid[m.geom("left_ankle_geom").id]).name == "left_ankle_sole"
    assert m.body_subtreemass[1] == pytest.approx(DEFAULT_MASS_KG, rel=0.05)


def _args(**kw):
    base = dict(skeleton="neutral", betas=None, joint_type="ball", actuators=False, kp=300.0, kd=30.0,
                primitives=False, mass=None)
    base.update(kw)
    return argparse.Namespace(**base)


def test_cli_writes_models(tmp_path, capsys):
    out = tmp_path / "h.xml"
    assert cli.run_command(_args(out=out)) == 0
    assert mujoco.MjModel.from_xml_path(str(out)).nbody == 23
    motion = Motion(np.zeros((2, 22, 3)), np.zeros((2, 3)), NEUTRAL_REST_JOINTS * 0.9, 30.0, "small")
    motion.save(tmp_path / "m.npz")
    out2 = tmp_path / "small.xml"
    assert cli.run_command(_args(skeleton=str(tmp_path / "m.npz"), joint_type="hinge", actuators=True, out=out2)) == 0
    m2 = mujoco.MjModel.from_xml_path(str(out2))
    assert m2.nu == 63 and m2.body_subtreemass[1] < mujoco.MjModel.from_xml_path(str(out)).body_subtreemass[1]
    assert "63 actuators" in capsys.readouterr().out
    assert cli.run_command(_args(mass=80.0, out=out)) == 0
    assert mujoco.MjModel.from_xml_path(str(out)).body_subtreemass[1] == pytest.approx(80.0)
    assert "mass 80.0 kg" in capsys.readouterr().out


def test_cli_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such skeleton source"):
        cli.run_command(_args(skeleton=str(tmp_path / "missing.npz"), out=tmp_path / "x.xml"))
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="neither a motion file"):
        cli.run_command(_args(skeleton=str(tmp_path / "other.npz"), out=tmp_path / "x.xml"))
    with pytest.raises(ValueError, match="--betas needs"):
        cli.run_command(_args(betas=[0.5], out=tmp_path / "x.xml"))
    assert not (tmp_path / "x.xml").exists()


@pytest.mark.parametrize("rest, message", [
    (np.zeros((22, 3)), "rest skeleton is degenerate"),  # was a QhullError from the feet's hulls
    (NEUTRAL_REST_JOINTS * [1.0, -1.0, 1.0], "rest skeleton is not upright"),  # was a MuJoCo error naming no file
    (NEUTRAL_REST_JOINTS * 6, r"rest skeleton is 9\.08 m tall, outside 0\.5-2\.6 m"),  # was an 8.3 m, 2.1 t humanoid
])
def test_a_skeleton_that_is_no_body_is_refused_before_mujoco(rest, message):
    from avatarposer.geometry.skeleton import SkeletonError

    with pytest.raises(SkeletonError, match=r"^odd\.npz: " + message):
        mjcf.build_humanoid(Skeleton(rest, "odd.npz"))


def test_a_stated_scale_builds_a_giant():
    giant = mjcf.compile_humanoid(Skeleton(NEUTRAL_REST_JOINTS * 3, "giant"), scale=3)
    assert giant.body_subtreemass[1] == pytest.approx(9 * DEFAULT_MASS_KG)  # the mass scales with the size squared


# ------------------------------------------------------------------ geometry from the body, on every rig ---
TRUNK_BODIES = frozenset({"pelvis", "spine1", "spine2", "spine3", "neck", "head", "left_collar", "right_collar"})
ACRNN_ARCHIVE = "cmu-acrnn-bvh.tar.xz"
DEEPMIMIC_ARCHIVE = "deepmimic-motions.tar.xz"


def _trunk_limb(a: str, b: str) -> bool:
    return (a in TRUNK_BODIES) != (b in TRUNK_BODIES)


def _excluded(m: mujoco.MjModel) -> set[tuple[str, str]]:
    return {tuple(sorted((m.body(s >> 16).name, m.body(s & 0xFFFF).name))) for s in m.exclude_signature}


def _trunk_limb_contacts(m: mujoco.MjModel, qpos: np.ndarray, min_depth: float) -> dict[tuple[str, str], float]:
    """Deepest contact [m] of each trunk-limb body pair over (T, nq) ``qpos`` (mj_collision, floor off)."""
    m.geom_contype[m.geom(mjcf.FLOOR_GEOM).id] = m.geom_conaffinity[m.geom(mjcf.FLOOR_GEOM).id] = 0
    data = mujoco.MjData(m)
    out: dict[tuple[str, str], float] = {}
    for q in qpos:
        data.qpos[:] = q
        mujoco.mj_kinematics(m, data)
        mujoco.mj_collision(m, data)
        for c in data.contact[:data.ncon]:
            pair = tuple(sorted(m.body(m.geom_bodyid[g]).name for g in (c.geom1, c.geom2)))
            if _trunk_limb(*pair) and -c.dist > min_depth:
                out[pair] = max(out.get(pair, 0.0), -c.dist)
    return out


def _extract(shared_dir, archive: str, suffix: str, folder) -> "Path":
    import tarfile
    from pathlib import Path

    with tarfile.open(shared_dir / "data" / archive, "r:xz") as tar:
        for member in tar:
            if member.name.endswith(suffix):
                member.name = Path(member.name).name
                tar.extract(member, folder, filter="data")
                return Path(folder) / member.name
    raise FileNotFoundError(f"{suffix} not in {archive}")


def _cc_like(rest: np.ndarray) -> np.ndarray:
    """A Character-Creator-like skeleton: ``rest`` with its three spine joints where a CC rig's Waist, Spine01
    and Spine02 sit (the waist at the hip, then evenly up the trunk), so spine2's bone is 15 cm, not 3."""
    out = rest.copy()
    for j, f in ((3, 0.05), (6, 0.38), (9, 0.72)):  # fraction of the way from the pelvis joint to the neck
        out[j] = rest[0] + f * (rest[12] - rest[0])
    return out


@pytest.fixture(scope="module")
def rigs(bandai_bvh_dir, shared_dir, tmp_path_factory) -> dict[str, tuple[Motion | None, str]]:
    """name -> (a clean walk on that rig's skeleton, or None with the reason it is missing).

    Bandai: a real walk at 30 fps. Character-Creator-like: the same walk on ``_cc_like`` of its skeleton.
    acRNN (Daz rig): the acRNN skeleton, imported with no flags, under the Bandai walk's rotations (its
    clips are dances). DeepMimic: humanoid3d's own walk.
    """
    from avatarposer.data.dataset import load_motion_file

    folder = tmp_path_factory.mktemp("rigs")
    walk = load_motion_file(bandai_bvh_dir / "dataset-2_walk_normal_001.bvh", 30)
    out: dict[str, tuple[Motion | None, str]] = {"bandai": (walk, ""),
                                                 "cc_like": (_on_skeleton(walk, _cc_like(walk.rest_joints)), "")}
    try:
        acrnn = load_motion_file(_extract(shared_dir, ACRNN_ARCHIVE, "/standard.bvh", folder), 30)
        out["acrnn"] = (_on_skeleton(walk, acrnn.rest_joints), "")
    except Exception as e:  # noqa: BLE001 - the reader is being written in parallel: skip with its message
        out["acrnn"] = (None, f"acRNN (Daz) standard.bvh does not import with no flags yet: {str(e)[:200]}")
    try:
        path = _extract(shared_dir, DEEPMIMIC_ARCHIVE, "motions/humanoid3d_walk.txt", folder)
        out["deepmimic"] = (load_motion_file(path, 30), "")
    except Exception as e:  # noqa: BLE001
        out["deepmimic"] = (None, f"the DeepMimic walk does not import yet: {str(e)[:200]}")
    return out


def _on_skeleton(walk: Motion, rest: np.ndarray) -> Motion:
    """``walk``'s joint rotations on the skeleton ``rest``, its root moved so the feet start on the floor."""
    from avatarposer.data.floor import place_on_floor

    return place_on_floor(Motion(walk.poses, walk.trans, rest, walk.fps, walk.source))


def _rig(rigs, name: str) -> Motion:
    motion, reason = rigs[name]
    if motion is None:
        pytest.skip(reason)
    return motion


@pytest.mark.shared
@pytest.mark.parametrize("rig", ["bandai", "cc_like", "acrnn", "deepmimic"])
def test_no_trunk_limb_overlap_at_rest_standing_or_walking(rigs, rig):
    from sim_eval.replay import poses_to_qpos

    motion = _rig(rigs, rig)
    m = mjcf.compile_humanoid(motion.skeleton)
    assert not [pair for pair in _excluded(m) if _trunk_limb(*pair)]  # nothing hidden by an exclusion
    standing = np.stack([pose_qpos(m, pose) for pose in STANDING_POSES.values()])  # the rest T-pose, arms down
    assert _trunk_limb_contacts(m, standing, 0.0) == {}
    qpos = poses_to_qpos(motion.poses, motion.trans, motion.rest_joints, "ball")
    walking = _trunk_limb_contacts(m, qpos, 0.005)  # deeper than the metrics' 5 mm skin tolerance
    assert walking == {}, (rig, walking)
    # the geometry has the body's proportions: every radius from limb_stature, none from the spine's spacing
    radii = mjcf.humanoid.body_radii(motion.skeleton)
    stature = mjcf.humanoid.limb_stature(motion.skeleton)
    assert 1.45 < stature < 1.8
    for name in ("pelvis", "spine1", "spine2", "spine3"):
        r = m.geom_size[m.geom(f"{name}_geom").id, 0]
        assert r <= max(radii["pelvis_depth"], radii["chest_depth"]) + 1e-9, name
        assert r <= max(radii["trunk_half_breadth"], 1e-3) + 1e-9, name


@pytest.mark.shared
def test_trunk_radii_do_not_follow_the_rigs_spine_spacing(rigs):
    """The issue's Character Creator skeleton gave spine2 a 10.9 cm capsule 14.8 cm long: radii came from its
    joint spacing. Now the same body on the Bandai and the CC-like spine has the same section sizes."""
    bandai, cc = _rig(rigs, "bandai"), _rig(rigs, "cc_like")
    assert np.linalg.norm(cc.rest_joints[9] - cc.rest_joints[6]) > 0.1 > np.linalg.norm(
        bandai.rest_joints[9] - bandai.rest_joints[6])
    assert mjcf.humanoid.body_radii(cc.skeleton) == mjcf.humanoid.body_radii(bandai.skeleton)
    m = mjcf.compile_humanoid(cc.skeleton)
    assert m.geom_size[m.geom("spine2_geom").id, 0] < 0.09


def test_thighs_taper_to_the_knee_and_no_rounded_end_bulges_at_a_joint(model):
    for side in ("left", "right"):
        thigh, thigh_knee = (model.geom_size[model.geom(f"{side}_hip_{g}").id, 0] for g in ("geom", "geom1"))
        shin_knee, shin_ankle = (model.geom_size[model.geom(f"{side}_knee_{g}").id, 0] for g in ("geom", "geom1"))
        assert thigh > 1.3 * thigh_knee and thigh_knee == pytest.approx(shin_knee)  # the knee's breadth
        assert shin_ankle < shin_knee
        upper_arm, elbow = (model.geom_size[model.geom(f"{side}_shoulder_{g}").id, 0] for g in ("geom", "geom1"))
        assert upper_arm > elbow == pytest.approx(model.geom_size[model.geom(f"{side}_elbow_geom").id, 0])
    # the neutral body's radii are the source's mean adult's, at its limb stature (1.60 m)
    radii = mjcf.humanoid.body_radii(Skeleton.neutral())
    assert radii["knee"] == pytest.approx(0.0275 * 1.599, abs=2e-4) and 0.04 < radii["upper_arm"] < 0.05


def test_thin_humanoid_is_thinner_everywhere_with_the_same_masses_and_exclusions(model):
    thin = mjcf.compile_humanoid(thin=True)
    assert thin.ngeom == model.ngeom and _excluded(thin) == _excluded(model)
    np.testing.assert_allclose(thin.body_mass, model.body_mass)
    capsules = model.geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE
    assert (thin.geom_size[capsules, 0] <= model.geom_size[capsules, 0] + 1e-12).all()
    assert (thin.geom_size[capsules, 0] < 0.95 * model.geom_size[capsules, 0]).sum() >= 20
    def width(m: mujoco.MjModel, geom: str) -> float:  # [m] of a foot across (x) in the rest pose
        data = mujoco.MjData(m)
        mujoco.mj_kinematics(m, data)
        return float(np.ptp(_foot_vertices(m, data, geom)[:, 0]))

    for g in mjcf.FOOT_GEOMS:
        assert width(thin, g) < 0.9 * width(model, g)


@pytest.mark.shared
def test_capture_floor_says_whose_self_penetration_it_is(rigs):
    """Legs crossed through each other in the capture still collide with the thinnest limbs (the floor); a
    humanoid made fatter than the body only adds to the excess above it."""
    from sim_eval.metrics import evaluate_plausibility

    walk = _rig(rigs, "bandai")
    poses = walk.poses[:60].copy()
    poses[:, 1, 2] -= 0.35  # left hip adducted 20 deg: the knees pass through each other
    poses[:, 2, 2] += 0.35
    crossed = Motion(poses, walk.trans[:60], walk.rest_joints, walk.fps, "crossed")
    s = evaluate_plausibility(crossed, dynamics=False, curves=False).scalars
    assert s["self_penetration_floor_cm"] > 0.5  # the capture's own doing
    assert 0 <= s["self_penetration_excess_cm"] < s["self_penetration_frame_cm"]
    assert s["self_penetration_excess_cm"] == pytest.approx(s["self_penetration_frame_cm"]
                                                            - s["self_penetration_floor_cm"])
    clean = evaluate_plausibility(walk, dynamics=False, curves=False).scalars
    assert clean["self_penetration_frame_cm"] <= 0.2 and clean["self_penetration_excess_cm"] <= 0.2


def test_foot_end_points_are_where_the_pitched_foot_geoms_reach_lowest():
    """A toe pitched 40 deg down reaches below the point under its toe joint, at its tip; a foot pitched 30 deg
    heel-down at the back of its heel: ``floor.foot_end_points`` are those lowest points of the geoms' rounded
    edges (to the mesh's sampling of the rounding), the floor contact's extra sole points."""
    from sim_eval.replay import motion_to_qpos

    rest = NEUTRAL_REST_JOINTS
    m = mjcf.compile_humanoid(Skeleton(rest, "neutral"))
    data = mujoco.MjData(m)
    poses = np.zeros((2, 22, 3))
    poses[:, 0] = Rotation.from_matrix(BODY_TO_WORLD).as_rotvec()
    poses[:, 10] = [np.radians(40), 0, 0]  # left toe down
    poses[:, 8] = [np.radians(-30), 0, 0]  # right foot heel down (toe up)
    motion = Motion(poses, np.zeros((2, 3)), rest, 30.0)
    data.qpos[:] = motion_to_qpos(motion)[0]
    mujoco.mj_kinematics(m, data)
    pos, rot = motion.forward_kinematics()
    ends = foot_end_points(pos, rot, rest)[0]  # left heel, right heel, left toe, right toe
    shape = foot_shape(rest)
    toe_low = _foot_vertices(m, data, "left_foot_geom")[:, 2].min()
    heel_low = _foot_vertices(m, data, "right_ankle_geom")[:, 2].min()
    for end, low, r in ((ends[2], toe_low, shape["toe_radius"]), (ends[1], heel_low, shape["heel_radius"])):
        assert low - r * (1 - np.cos(np.radians(15))) < end[2] < low + 1e-6  # the mesh's sphere is sampled in 30 deg
    points = sole_points(pos, rot, rest)[0]
    assert points[2, 2] - ends[2, 2] > 0.02 and points[1, 2] - ends[1, 2] > 0.002  # lower than the joints' points
