import numpy as np
import pytest

from avatarposer.geometry import skeleton as S
from avatarposer.geometry.skeleton import (LEFT_WRIST, NEUTRAL_REST_JOINTS, PARENTS, RIGHT_WRIST, SOLE_BELOW_TOE,
                                           STANDING_HEAD_RATIO, Skeleton, SkeletonError, rest_head_height,
                                           scale_skeleton, sole_clearance)


def test_tree_is_topologically_ordered_and_matches_names():
    assert len(S.JOINT_NAMES) == len(S.PARENTS) == S.NUM_JOINTS == 22
    assert S.PARENTS[0] == -1 and all(0 <= p < j for j, p in enumerate(S.PARENTS) if j)
    named = {S.JOINT_NAMES[j]: S.JOINT_NAMES[p] for j, p in enumerate(S.PARENTS) if j}
    assert named["left_wrist"] == "left_elbow" and named["head"] == "neck" and named["right_foot"] == "right_ankle"
    assert named["left_collar"] == named["right_collar"] == named["neck"] == "spine3"


def test_joint_sets():
    assert S.TRACKED_JOINTS == (S.HEAD, S.LEFT_WRIST, S.RIGHT_WRIST) == (15, 20, 21)
    assert S.TRACKED_JOINTS_WITH_PELVIS == (15, 20, 21, 0)
    upper, lower = set(S.UPPER_BODY_JOINTS), set(S.LOWER_BODY_JOINTS)
    assert not upper & lower and upper | lower == set(range(22))
    assert set(S.FOOT_JOINTS) <= lower and set(S.HAND_JOINTS) <= upper
    assert [S.JOINT_NAMES[j] for j in S.LEFT_ARM] == ["left_shoulder", "left_elbow", "left_wrist"]
    assert [S.JOINT_NAMES[j] for j in S.RIGHT_ARM] == ["right_shoulder", "right_elbow", "right_wrist"]
    assert S.joint_index("right_knee") == 5
    with pytest.raises(ValueError, match="unknown SMPL joint name 'knee'; valid names: pelvis, left_hip"):
        S.joint_index("knee")


def test_neutral_rest_pose_follows_the_body_frame():
    rest = S.NEUTRAL_REST_JOINTS
    left = [S.joint_index(n) for n in S.JOINT_NAMES if n.startswith("left_")]
    right = [S.joint_index(n.replace("left_", "right_")) for n in S.JOINT_NAMES if n.startswith("left_")]
    assert (rest[left, 0] > 0).all() and (rest[right, 0] < 0).all()  # +x is the body's left
    assert rest[S.HEAD, 1] > rest[0, 1] > rest[7, 1]  # +y up
    assert rest[10, 2] > rest[7, 2]  # toes ahead of the ankle: the body faces +z
    skel = S.Skeleton.neutral()
    assert 1.55 < skel.height < 1.85 and skel.name == "neutral"
    np.testing.assert_allclose(skel.offsets[1:] + rest[list(S.PARENTS[1:])], rest[1:])
    assert skel.bone_lengths[0] == 0 and 0.35 < skel.bone_lengths[4] < 0.42  # thigh [m]
    assert skel.parents == S.PARENTS


def test_body_to_world_turns_y_up_into_z_up():
    b = S.BODY_TO_WORLD
    np.testing.assert_allclose(b @ b.T, np.eye(3))
    assert np.linalg.det(b) == pytest.approx(1.0)
    np.testing.assert_allclose(b @ [0, 1, 0], [0, 0, 1])  # body up -> world up
    np.testing.assert_allclose(b @ [1, 0, 0], [1, 0, 0])  # body left stays +x


def test_skeleton_validation():
    with pytest.raises(ValueError, match=r"Skeleton 'x': rest_joints must have shape \(22, 3\), got \(24, 3\)"):
        S.Skeleton(np.zeros((24, 3)), "x")
    bad = S.NEUTRAL_REST_JOINTS.copy()
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        S.Skeleton(bad, "x")
    skel = S.Skeleton(S.NEUTRAL_REST_JOINTS.tolist(), "list")
    assert skel.rest_joints.dtype == np.float64
    with pytest.raises(S.SkeletonError, match=r"Skeleton 'cm': rest joint 0 \(pelvis\) .* is beyond 10 m"):
        S.Skeleton(S.NEUTRAL_REST_JOINTS * 100, "cm")
    with pytest.raises(S.SkeletonError, match=r"rest_joints must hold real numbers \[m\], got dtype <U"):
        S.Skeleton(S.NEUTRAL_REST_JOINTS.astype(str), "text")


def test_clip_text_and_input_errors_cap_messages():
    assert S.clip_text("short") == "short"
    long = "start " + "x" * 10**6 + " end"
    clipped = S.clip_text(long)
    assert len(clipped) <= S.MAX_MESSAGE_CHARS + 40 and clipped.startswith("start x") and clipped.endswith("x end")
    head, rest = clipped.split(" ...[")
    count, tail = rest.split(" characters left out]... ")
    assert len(head) + int(count) + len(tail) == len(long)  # what is cut is counted
    err = S.SkeletonError("file.npz: " + "9" * 10**6)  # every reader's error class derives from InputError
    assert isinstance(err, ValueError) and len(str(err)) < 500 and str(err).startswith("file.npz: 999")


def _upside_down(rest):
    return rest * [1.0, -1.0, 1.0]


@pytest.mark.parametrize("rest, message", [
    (np.zeros((22, 3)), r"^x\.npz: rest skeleton is degenerate: all 22 rest joints lie within 0 mm of one point"),
    (_upside_down(S.NEUTRAL_REST_JOINTS), r"^x\.npz: rest skeleton is not upright: .* head joint \(y = -0\.353 m\)"),
    (S.NEUTRAL_REST_JOINTS[:, [0, 2, 1]], "not upright"),  # z up
    (S.NEUTRAL_REST_JOINTS * 6, r"rest skeleton is 9\.08 m tall, outside 0\.5-2\.6 m; .*scale stated"),
    (S.NEUTRAL_REST_JOINTS * 0.2, r"rest skeleton is 0\.399 m tall, outside 0\.5-2\.6 m"),
    (S.NEUTRAL_REST_JOINTS + np.r_[np.zeros((20, 3)), [[1.0, 0, 0], [0, 0, 0]]],
     r"rest bone left_elbow -> left_wrist is 1\.249 m long, outside 0\.001-1 m \(1 bone\(s\) out of range\)"),
    (np.r_[S.NEUTRAL_REST_JOINTS[:6], S.NEUTRAL_REST_JOINTS[[3]], S.NEUTRAL_REST_JOINTS[7:]],
     r"rest bone spine1 -> spine2 is 0 m long"),
    (S.NEUTRAL_REST_JOINTS * 100, r"Skeleton 'x\.npz': rest joint 0 \(pelvis\) .* is beyond 10 m"),
])
def test_implausible_rest_skeletons_are_refused(rest, message):
    with pytest.raises(S.SkeletonError, match=message):
        S.check_rest_plausible(rest, "x.npz")


def test_plausible_rest_skeletons_and_a_stated_scale():
    np.testing.assert_array_equal(S.check_rest_plausible(S.NEUTRAL_REST_JOINTS.tolist(), "x"), S.NEUTRAL_REST_JOINTS)
    for factor in (0.35, 1.6):  # a small child, a 2.55 m giant
        S.check_rest_plausible(S.NEUTRAL_REST_JOINTS * factor, "x")
    giant = S.NEUTRAL_REST_JOINTS * 6
    assert S.check_rest_plausible(giant, "giant", scale=6).shape == (22, 3)  # the user says it is 6x a person
    with pytest.raises(S.SkeletonError, match=r"giant: rest skeleton is 9\.08 m tall, outside 1-5\.2 m "
                                              r"\(at the stated scale x2\)"):
        S.check_rest_plausible(giant, "giant", scale=2)
    with pytest.raises(S.SkeletonError, match=r"not upright"):  # no scale makes an upside-down body upright
        S.check_rest_plausible(_upside_down(giant), "giant", scale=6)
    for scale in (0, -1, float("nan"), float("inf"), True, "6"):
        with pytest.raises(S.SkeletonError, match="scale must be a positive number"):
            S.check_rest_plausible(giant, "giant", scale=scale)

    class MyError(ValueError):
        pass

    with pytest.raises(MyError, match="^mine: rest skeleton is degenerate"):
        S.check_rest_plausible(np.ones((22, 3)), "mine", error=MyError)


def test_root_speed_names_the_frames_that_exceed_it():
    t = np.arange(120) / 90.0
    walk = np.stack([1.4 * t, 0 * t, 0.9 + 0.02 * np.sin(10 * t)], 1)
    S.check_root_speed(walk, 90.0, "walk")
    S.check_root_speed(walk[:1], 90.0, "one frame")
    sprint = np.stack([29.0 * t, 0 * t, 0 * t], 1)
    S.check_root_speed(sprint, 90.0, "sprint")  # under 30 m/s
    teleport = walk.copy()
    teleport[40:] += [5.0, 0.0, 0.0]
    with pytest.raises(S.SkeletonError, match=r"^clip\.bvh: the root moves faster than 30 m/s: up to 45\d\.\d m/s, "
                                              r"into frame\(s\) 40 \(at 90 fps\)"):
        S.check_root_speed(teleport, 90.0, "clip.bvh")
    jitter = walk.copy()
    jitter[10::2] += [0.0, 1.0, 0.0]
    with pytest.raises(S.SkeletonError, match=r"into frame\(s\) 10, 11, 12, 13, 14, 15, 16, 17 and 102 more"):
        S.check_root_speed(jitter, 90.0, "jitter")
    S.check_root_speed(teleport, 90.0, "giant", scale=20)  # a stated body 20x a person's may move 600 m/s


def test_joint_range_excess_is_the_angle_to_the_nearest_allowed_rotation():
    from scipy.spatial.transform import Rotation

    local = np.broadcast_to(np.eye(3), (5, 22, 3, 3)).copy()
    knee, elbow, spine2 = (S.JOINT_NAMES.index(n) for n in ("left_knee", "left_elbow", "spine2"))
    local[0, knee] = Rotation.from_euler("x", 170, degrees=True).as_matrix()  # 20 beyond 150 of flexion
    local[1, knee] = Rotation.from_euler("z", 25, degrees=True).as_matrix()  # 15 beyond +-10
    local[2, elbow] = Rotation.from_euler("y", -95, degrees=True).as_matrix()  # gimbal lock, inside
    local[3, elbow] = Rotation.from_rotvec(np.radians([-7.0, -87.0, 4.0])).as_matrix()  # near it: 1.2 out
    local[4, spine2] = Rotation.from_euler("x", -35, degrees=True).as_matrix()  # 15 beyond -20
    local[:, 0] = Rotation.from_euler("x", 120, degrees=True).as_matrix()  # the root is not checked
    excess = S.joint_range_excess_deg(local)
    assert excess.shape == (5, 22) and (excess[:, 0] == 0).all()
    np.testing.assert_allclose(excess[[0, 1, 2, 4], [knee, knee, elbow, spine2]], [20, 15, 0, 15], atol=1e-6)
    assert 1.0 < excess[3, elbow] < 1.4  # scipy's minimiser over the Euler box says 1.20
    assert np.delete(excess, [knee, elbow, spine2], axis=1).max() == 0
    np.testing.assert_allclose(S.joint_ranges_deg("right_hip"), [[-125, 30], [-45, 45], [-50, 30]])


def test_nearest_in_range_is_inside_at_the_excess_and_keeps_what_is_inside():
    """``nearest_in_range``: a rotation inside its range comes back unchanged; one outside comes back inside
    (no excess left), at the angle ``joint_range_excess_deg`` reports, and no farther than the input's Euler
    angles clipped to the box (the naive projection)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    local = Rotation.random(40 * 22, random_state=4).as_matrix().reshape(40, 22, 3, 3)
    local[:20] = np.eye(3) @ Rotation.from_rotvec(rng.normal(0, 0.1, (20 * 22, 3))).as_matrix().reshape(20, 22, 3, 3)
    nearest, excess = S.nearest_in_range(local)
    np.testing.assert_allclose(excess, S.joint_range_excess_deg(local), atol=1e-9)
    inside = excess == 0
    assert inside[:20].mean() > 0.8 and (~inside[20:]).mean() > 0.5  # both kinds are tested
    np.testing.assert_array_equal(nearest[inside], local[inside])
    np.testing.assert_allclose(S.joint_range_excess_deg(nearest), 0.0, atol=1e-4)  # (arccos near 1)
    angle = np.degrees(Rotation.from_matrix(np.swapaxes(nearest, -1, -2) @ local).magnitude())
    np.testing.assert_allclose(angle.reshape(40, 22), excess, atol=1e-4)
    for j in range(1, 22):  # the clipped Euler angles: allowed, and never nearer
        ranges = np.radians(S.joint_ranges_deg(S.JOINT_NAMES[j]))
        clipped = np.clip(Rotation.from_matrix(local[20:, j]).as_euler("XYZ"), ranges[:, 0], ranges[:, 1])
        naive = Rotation.from_euler("XYZ", clipped).as_matrix()
        naive_angle = np.degrees(Rotation.from_matrix(np.swapaxes(naive, -1, -2) @ local[20:, j]).magnitude())
        assert (excess[20:, j] <= naive_angle + 1e-6).all(), S.JOINT_NAMES[j]


def test_nearest_in_range_of_some_joints_is_their_columns_of_the_whole():
    from scipy.spatial.transform import Rotation

    local = Rotation.random(30 * 22, random_state=5).as_matrix().reshape(30, 22, 3, 3)
    whole_nearest, whole_excess = S.nearest_in_range(local)
    nearest, excess = S.nearest_in_range(local, joints=(16, 20))
    np.testing.assert_array_equal(excess[:, [16, 20]], whole_excess[:, [16, 20]])
    np.testing.assert_array_equal(nearest[:, [16, 20]], whole_nearest[:, [16, 20]])
    assert (np.delete(excess, [16, 20], axis=1) == 0).all() and (excess[:, [16, 20]] > 0).any()
    np.testing.assert_array_equal(np.delete(nearest, [16, 20], axis=1), np.delete(local, [16, 20], axis=1))
    with pytest.raises(S.SkeletonError, match="joints must be SMPL-22 joints 1-21"):
        S.joint_range_excess_deg(local, joints=(0, 3))


# ------------------------------------------------------------ body measures ---

def test_sole_and_head_height_of_the_neutral_skeleton():
    assert sole_clearance(NEUTRAL_REST_JOINTS) == pytest.approx(SOLE_BELOW_TOE)
    # head joint 0.3526 m, toe joint -1.1437 m, sole 3 cm under the toe
    assert rest_head_height(NEUTRAL_REST_JOINTS) == pytest.approx(0.352572 + 1.143690 + 0.03)
    assert sole_clearance(1.2 * NEUTRAL_REST_JOINTS) == pytest.approx(1.2 * SOLE_BELOW_TOE)


@pytest.mark.parametrize("head_height", [1.30, 1.55, 1.75])
def test_scale_skeleton_is_uniform_and_meets_the_standing_head_height(head_height):
    rest = scale_skeleton(NEUTRAL_REST_JOINTS, head_height)
    assert STANDING_HEAD_RATIO * rest_head_height(rest) == pytest.approx(head_height, abs=1e-9)
    ratio = Skeleton(rest).bone_lengths[1:] / Skeleton.neutral().bone_lengths[1:]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)
    assert ratio[0] != pytest.approx(1.0)


def test_scale_skeleton_arm_span_scales_only_the_arm_chains():
    uniform = scale_skeleton(NEUTRAL_REST_JOINTS, 1.5)
    span = 1.08 * np.linalg.norm(uniform[LEFT_WRIST] - uniform[RIGHT_WRIST])
    rest = scale_skeleton(NEUTRAL_REST_JOINTS, 1.5, arm_span=span)
    assert np.linalg.norm(rest[LEFT_WRIST] - rest[RIGHT_WRIST]) == pytest.approx(span, abs=1e-9)
    arm = [16, 17, 18, 19, 20, 21]
    others = [j for j in range(22) if j not in arm]
    np.testing.assert_array_equal(rest[others], uniform[others])
    lengths, base = Skeleton(rest).bone_lengths[arm], Skeleton(uniform).bone_lengths[arm]
    np.testing.assert_allclose(lengths / base, (lengths / base)[0], rtol=1e-12)  # one factor for all six bones
    assert (lengths / base)[0] > 1.08  # the collars do not grow, so the arms grow more than the span
    # bone directions are kept
    for j in arm:
        d0 = uniform[j] - uniform[PARENTS[j]]
        d1 = rest[j] - rest[PARENTS[j]]
        np.testing.assert_allclose(d1 / np.linalg.norm(d1), d0 / np.linalg.norm(d0), atol=1e-12)


@pytest.mark.parametrize("args, message", [
    ((np.zeros((21, 3)), 1.5), "must be a finite (22, 3) array"),
    ((NEUTRAL_REST_JOINTS, 0.0), "head_height must be a positive"),
    ((NEUTRAL_REST_JOINTS, float("nan")), "head_height must be a positive"),
    ((NEUTRAL_REST_JOINTS, 1.5, -1.0), "arm_span must be a positive"),
    ((NEUTRAL_REST_JOINTS, 1.5, 3.5), "arm span 3.500 m is implausible"),
    ((NEUTRAL_REST_JOINTS, 1.5, 0.3), "arm span 0.300 m is implausible"),
])
def test_scale_skeleton_rejects_bad_input(args, message):
    with pytest.raises(SkeletonError, match=message.replace("(", r"\(").replace(")", r"\)")):
        scale_skeleton(*args)
