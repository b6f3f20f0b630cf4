"""An SMPL-22 MuJoCo humanoid built with ``mujoco.MjSpec`` from a :class:`~avatarposer.geometry.skeleton.Skeleton`.

Layout (the contract other modules rely on):

* One body per SMPL joint, named ``JOINT_NAMES[k]``. MuJoCo numbers bodies
  depth-first, so the order differs from SMPL's: body ``JOINT_BODIES[k]`` is
  SMPL joint ``k`` and body ``i`` (``i >= 1``) is SMPL joint ``BODY_JOINTS[i - 1]``
  (body 0 is the world). Each body's origin is its SMPL joint, so
  ``data.xpos[JOINT_BODIES]`` are the (22,3) world joint positions in SMPL order
  and ``data.xquat[JOINT_BODIES]`` their global rotations (wxyz). Joints (and so
  ``qpos``/``qvel``) follow the body order too: see :mod:`sim_eval.replay`.
* The pelvis has a free joint (``"root"``); every other body a ball joint named
  after the body, at the body origin, or with ``joint_type="hinge"`` three
  hinges ``<body>_x``, ``<body>_y``, ``<body>_z`` (local x, then y, then z: the
  local rotation is intrinsic XYZ Euler angles).
* The rest frame is the SMPL body frame (+y up, facing +z): ``qpos0`` is the
  T-pose lying along the world axes. An upright T-pose has root quaternion
  ``BODY_TO_WORLD_QUAT``.
* Collision geoms named ``<body>_geom`` (and ``<body>_geom1`` for a second one), sized from the body,
  never from the spacing of the rig's joints: radii are ratios to the stature the limb bones imply
  (:func:`limb_stature`, ``BODY_RATIOS``, Heinz et al. 2003), with ``thin=True`` the thinnest plausible
  ones. Each limb bone is two capsules (``LIMB_RADII``: its proximal half at its proximal joint's radius,
  its distal half at its distal joint's, so the thigh tapers to the knee); the hand one capsule of de
  Leva's hand length; the pelvis, spine1-3 each one capsule across the trunk at their height, as wide
  and deep as the trunk section there (``TRUNK_LEVELS``) and never wider than the space between hanging
  arms; the collars and neck capsules to their child, the head a sphere. The feet (``FOOT_GEOMS``) are
  rounded boxes (convex meshes, every edge rounded): the heel geom in the ankle body from
  ``FOOT_SHAPE["heel"]`` (3 cm, scaled) behind the ankle to the toe joint, the toe geom in the toe body in
  front of it. Their flat soles lie ``calibration.sole_clearance`` below the rest toe joints, the sole
  points of :func:`avatarposer.data.floor.sole_points`, so a clip put on the floor by the floor rule stands on
  its soles. With a body model, the other geoms are convex hulls of the skin vertices of each part.
* Mass and inertia (not from the geoms): total ``mass`` (default ``DEFAULT_MASS_KG``
  scaled by the square of the head-to-toe span) split over the bodies by de
  Leva's segment fractions (``DE_LEVA_SEGMENTS``, ``BODY_SEGMENTS``), centres of
  mass and radii of gyration from the same table.
* Joint ranges: ``JOINT_RANGES_DEG`` per hinge axis (hinge models); a ball
  joint's cone is the largest of them, and the ball knees and elbows carry two
  limited spatial "ligament" tendons (``<body>_side``, ``<body>_hyper``) that
  block bending off the hinge axis and hyperextension.
* Simulation: ``timestep`` 1/480 s, implicitfast integrator, and custom
  numerics ``control_decimation_30hz``/``_60hz`` (physics steps per control step).
* Sites (``SITE_NAMES``): ``head_site``, ``left_wrist_site``,
  ``right_wrist_site`` at those joints; ``left_foot_site``/``right_foot_site``
  at the sole under the toe joints (SMPL ``*_foot``).
* World: ``floor`` plane at z = 0, a camera ``track`` following the centre of
  mass, a directional light.
* Self-collision: MuJoCo skips parent-child pairs; every pair of bodies whose
  geoms touch in a standing pose (``STANDING_POSES``: the T-pose and arms down
  at the sides) is excluded too, found by compiling the model, posing it and
  listing the contacts, so neutral standing has no self-contacts. The fits of
  :func:`body_radii` keep the thighs apart and the trunk clear of hanging arms,
  so no trunk-arm or thigh-thigh pair is ever excluded.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from avatarposer.errors import AvatarPoserError
from avatarposer.geometry.skeleton import (FOOT_JOINTS, JOINT_NAMES, JOINT_RANGES_DEG, NEUTRAL_REST_JOINTS, PARENTS,
                                           SOLE_BELOW_TOE, Skeleton, check_rest_plausible, foot_shape, head_to_toe_span,
                                           joint_ranges_deg, sole_clearance)


def _depth_first(j: int = 0) -> list[int]:
    return [j] + [k for c, p in enumerate(PARENTS) if p == j for k in _depth_first(c)]


BODY_JOINTS: tuple[int, ...] = tuple(_depth_first())  # SMPL joint of MuJoCo body i + 1
JOINT_BODIES: tuple[int, ...] = tuple(BODY_JOINTS.index(k) + 1 for k in range(len(JOINT_NAMES)))  # body of joint k
BODY_NAMES: tuple[str, ...] = tuple(JOINT_NAMES[k] for k in BODY_JOINTS)  # names of bodies 1..22
ROOT_JOINT = "root"
SITE_NAMES: tuple[str, ...] = ("head_site", "left_wrist_site", "right_wrist_site", "left_foot_site", "right_foot_site")
SITE_JOINTS: tuple[int, ...] = (15, 20, 21, 10, 11)  # SMPL joint whose body carries each site
FOOT_GEOMS: tuple[str, ...] = ("left_ankle_geom", "right_ankle_geom", "left_foot_geom", "right_foot_geom")
FLOOR_GEOM = "floor"
TRACKING_CAMERA = "track"
BODY_TO_WORLD_QUAT = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0])  # wxyz of BODY_TO_WORLD

# Limb and trunk sizes as ratios to stature, (typical, thinnest plausible), from Heinz, Peterson, Johnson &
# Kerk (2003), "Exploring relationships in body dimensions", J. Statistics Education 11(2): girths and
# skeletal breadths of 507 physically active adults (247 men, 260 women, stature 1.47-1.98 m). Each ratio is
# the measurement over the subject's stature; "typical" is its mean over all 507, "thinnest" its 1st
# percentile. Radii [x stature]: a girth's is girth / 2 pi; a joint's is half the breadth across it
# (knee, ankle, elbow, wrist: the source sums both sides, so a quarter of its figure), the limb's width
# where two limbs, or a limb and the trunk, meet. Trunk: half breadth and half depth of three sections
# (``TRUNK_LEVELS``): the chest (chest breadth and depth at the nipples), the waist (the chest's scaled by
# waist over chest girth: 0.825 typical, 0.779 thinnest) and the pelvis (half the biiliac breadth; depth:
# the chest's scaled by hip over chest girth, 1.04 and 1.08).
BODY_RATIOS: dict[str, tuple[float, float]] = {
    "thigh": (0.0530, 0.0433),         # thigh girth below the gluteal fold: top of the thigh
    "knee": (0.0275, 0.0245),          # knee (femoral bicondylar) breadth
    "ankle": (0.0202, 0.0170),         # ankle (bimalleolar) breadth
    "upper_arm": (0.0289, 0.0227),     # biceps girth (flexed): top of the upper arm
    "elbow": (0.0195, 0.0163),         # elbow (humeral biepicondylar) breadth
    "wrist": (0.0154, 0.0132),         # wrist (bistyloid) breadth: the hand's radius too
    "chest_breadth": (0.0817, 0.0695), "chest_depth": (0.0561, 0.0442),
    "waist_breadth": (0.0674, 0.0541), "waist_depth": (0.0463, 0.0344),
    "pelvis_breadth": (0.0814, 0.0664), "pelvis_depth": (0.0583, 0.0476),
}
# Not in that source: the neck and head of the neutral SMPL skeleton, as ratios to its stature (1.626 m
# from the head-to-toe span; neck radius 5 cm, head sphere 10 cm), the same in both builds.
_NECK_RATIO, _HEAD_RATIO = 0.0307, 0.0615
# Trunk sections by height, as the fraction of the way from the hip joints' level to the neck joint: de
# Leva's (1996) landmarks on his reference subject (hip joints to omphalion 14.57 cm, to xiphoid 36.12 cm,
# to suprasternale, about the neck joint, 53.19 cm). Between two levels the section is interpolated.
TRUNK_LEVELS: tuple[tuple[float, str], ...] = ((0.0, "pelvis"), (14.57 / 53.19, "waist"), (36.12 / 53.19, "chest"))
# Every limb bone is two capsules along it, the proximal half with its proximal end's radius, the distal half
# with its distal end's (so a thigh tapers to the knee and no capsule's rounded end is wider than the joint
# it sits on): body -> (proximal ratio, distal ratio) of BODY_RATIOS.
LIMB_RADII: dict[str, tuple[str, str]] = {"hip": ("thigh", "knee"), "knee": ("knee", "ankle"),
                                          "shoulder": ("upper_arm", "elbow"), "elbow": ("elbow", "wrist")}
# [m] the gap a standing body keeps between parts that are not joined: the two thighs at the hips and the
# trunk under hanging arms (a trunk section is never wider than the shoulder joints' half spacing less the
# upper arm's radius and this), so the rest and standing poses have no contact there.
STANDING_GAP = 0.01
# Feet: ``avatarposer.geometry.skeleton.FOOT_SHAPE`` (``foot_shape``: scaled to the body), shared with the floor contact.
# The sole depth under the toe joint is SOLE_BELOW_TOE (``skeleton.sole_clearance``), shared with the floor rule.

# Joint ranges: ``avatarposer.geometry.skeleton.JOINT_RANGES_DEG`` (one table; the importers' range checks read it too).
# Ball knees and elbows: flexion axis (SMPL frame, flexion is a positive rotation about it), the largest
# rotation off that axis [deg] (abduction and twist together) and the hyperextension [deg] their
# ligament tendons allow.
_HINGE_LIGAMENTS = {"left_knee": ((1.0, 0.0, 0.0), 20.0, 5.0), "right_knee": ((1.0, 0.0, 0.0), 20.0, 5.0),
                    "left_elbow": ((0.0, -1.0, 0.0), 45.0, 10.0), "right_elbow": ((0.0, 1.0, 0.0), 45.0, 10.0)}
_LIGAMENT_RADIUS = 0.04  # [m] ligament site distance from the joint, neutral skeleton

# de Leva (1996), "Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters", J. Biomech. 29(9),
# Table 4, male: mass [% body mass], length [cm] (of his 174.1 cm reference subject) and radii of gyration
# [% of the length] about the sagittal (antero-posterior), transverse (medio-lateral) and longitudinal
# axes. Landmarks: head vertex-C7; upper trunk (UPT) suprasternale-xiphoid, middle trunk (MPT)
# xiphoid-omphalion, lower trunk (LPT) omphalion-hip joint centres; limbs joint centre to joint centre;
# hand wrist-3rd metacarpale; foot heel-toe tip.
DE_LEVA_SEGMENTS: dict[str, tuple[float, float, float, float, float]] = {
    # name:        mass %, length cm, r_sag %, r_trv %, r_lon %
    "head":        (6.94, 24.29, 30.3, 31.5, 26.1),
    "upper_trunk": (15.96, 17.07, 71.6, 45.4, 65.9),
    "mid_trunk":   (16.33, 21.55, 48.2, 38.3, 46.8),
    "lower_trunk": (11.17, 14.57, 61.5, 55.1, 58.7),
    "upper_arm":   (2.71, 28.17, 28.5, 26.9, 15.8),
    "forearm":     (1.62, 26.89, 27.6, 26.5, 12.1),
    "hand":        (0.61, 8.62, 62.8, 51.3, 40.1),
    "thigh":       (14.16, 42.22, 32.9, 32.9, 14.9),
    "shank":       (4.33, 43.40, 25.5, 24.9, 10.3),
    "foot":        (1.37, 25.81, 25.7, 24.5, 12.4),
}
# de Leva's limb centres of mass [% of the length from the proximal joint; the hand from the wrist]. The
# other bodies put theirs at the middle of their span (spine, neck, collars), the head sphere's centre and
# the foot geoms' centres.
_LIMB_COM_PERCENT = {"upper_arm": 57.72, "forearm": 45.74, "hand": 79.00, "thigh": 40.95, "shank": 44.59}
DE_LEVA_STATURE_M = 1.741
# Share of each de Leva segment in each SMPL body (left and middle bodies; right ones mirror). The trunk
# is cut where the SMPL spine joints lie between de Leva's landmarks on the neutral skeleton (omphalion
# just above the pelvis joint, xiphoid near spine2): the pelvis body holds everything below spine1.
BODY_SEGMENTS: dict[str, tuple[tuple[str, float], ...]] = {
    "pelvis": (("lower_trunk", 1.0), ("mid_trunk", 0.4)),
    "spine1": (("mid_trunk", 0.6), ("upper_trunk", 0.1)),
    "spine2": (("upper_trunk", 0.25),),
    "spine3": (("upper_trunk", 0.45),),
    "left_collar": (("upper_trunk", 0.1),),
    "neck": (("head", 0.2),),
    "head": (("head", 0.8),),
    "left_shoulder": (("upper_arm", 1.0),),
    "left_elbow": (("forearm", 1.0),),
    "left_wrist": (("hand", 1.0),),
    "left_hip": (("thigh", 1.0),),
    "left_knee": (("shank", 1.0),),
    "left_ankle": (("foot", 0.8),),
    "left_foot": (("foot", 0.2),),
}
JOINT_DAMPING = 1.0  # [N m s/rad] passive damping of every joint (hinge servos add their kd to it)
JOINT_ARMATURE = 0.01  # [kg m^2] rotor inertia of every joint dof
DEFAULT_MASS_KG = 70.0  # body mass of the neutral skeleton; others scale with the head-to-toe span squared

DEFAULT_TIMESTEP = 1.0 / 480.0  # [s]: stable for PD control of the lightest bodies (hands, toes)
CONTROL_RATES_HZ: tuple[int, ...] = (30, 60)  # decimations written as numerics control_decimation_<rate>hz

# Standing poses whose touching body pairs are excluded from self-collision: joint -> rotation vector [rad].
STANDING_POSES: dict[str, dict[str, tuple[float, float, float]]] = {
    "t_pose": {},
    "arms_down": {"left_shoulder": (0.0, 0.0, -np.pi / 2), "right_shoulder": (0.0, 0.0, np.pi / 2)},
}
_HEAD_CENTRE = np.array([0.0, 0.09, 0.02])  # [m] head sphere centre from the head joint


@dataclasses.dataclass(frozen=True)
class ActuatorGains:
    """PD gains of the optional position actuators (hinge models only).

    The damping is the hinge's own (``damping``, passive, ``JOINT_DAMPING + kd``), not the actuator's
    ``kv``: MuJoCo clamps an actuator's whole force, its damping included, to ``forcerange``, so a
    saturated servo on a light body loses its damping and oscillates at the timestep's Nyquist rate
    (measured in the tracker: an ankle servo at its limit flipped between -60 and +13 rad/s every step,
    and the foot hammered the floor at 9 body weights). Joint damping is never clamped and the
    implicit integrators treat it exactly. Unsaturated, the two are the same PD law.

    Attributes:
        kp: position gain [N m / rad].
        kd: velocity gain [N m s / rad], added to the hinge's damping.
        force_limit: actuator torque limit [N m] (the position term only).
    """

    kp: float = 300.0
    kd: float = 30.0
    force_limit: float = 300.0


def _children(j: int) -> list[int]:
    return [c for c, p in enumerate(PARENTS) if p == j]


def _size_scale(skeleton: Skeleton) -> float:
    """Head-to-toe joint span of ``skeleton`` over the neutral one's: scales radii and feet."""
    return head_to_toe_span(skeleton.rest_joints) / head_to_toe_span(NEUTRAL_REST_JOINTS)


def limb_stature(skeleton: Skeleton) -> float:
    """[m] the stature the limb bones imply: ``DE_LEVA_STATURE_M`` times their mean length over de Leva's.

    The bones are thigh, shank, upper arm and forearm (joint centre to joint centre, both sides averaged),
    which every rig places alike; the head, neck and spine joints, which rigs place differently, do not count.
    """
    rest = skeleton.rest_joints
    bones = {"thigh": ((1, 4), (2, 5)), "shank": ((4, 7), (5, 8)), "upper_arm": ((16, 18), (17, 19)),
             "forearm": ((18, 20), (19, 21))}
    ours = sum(np.mean([np.linalg.norm(rest[a] - rest[b]) for a, b in pairs]) for pairs in bones.values())
    theirs = sum(DE_LEVA_SEGMENTS[seg][1] / 100.0 for seg in bones)
    return float(DE_LEVA_STATURE_M * ours / theirs)


def body_radii(skeleton: Skeleton, thin: bool = False) -> dict[str, float]:
    """[m] ``BODY_RATIOS`` (typical, or with ``thin`` the thinnest plausible) times :func:`limb_stature`.

    Two fits to the skeleton, both upper bounds (``STANDING_GAP`` between): the thigh's top is no wider than
    half the hip joints' spacing, and a trunk section no wider than the shoulder joints' half spacing less
    the upper arm's radius (``"trunk_half_breadth"``), so standing the thighs clear each other and hanging
    arms clear the trunk.
    """
    stature = limb_stature(skeleton)
    radii = {k: v[int(thin)] * stature for k, v in BODY_RATIOS.items()}
    rest = skeleton.rest_joints
    hips = 0.5 * abs(rest[1, 0] - rest[2, 0])
    shoulders = 0.5 * abs(rest[16, 0] - rest[17, 0])
    radii["thigh"] = min(radii["thigh"], hips - STANDING_GAP / 2)
    radii["trunk_half_breadth"] = shoulders - radii["upper_arm"] - STANDING_GAP
    radii["neck"], radii["head"] = _NECK_RATIO * stature, _HEAD_RATIO * stature
    return radii


def _trunk_section(radii: dict[str, float], t: float) -> tuple[float, float]:
    """(half breadth, half depth) [m] of the trunk at fraction ``t`` of the hips-to-neck height (``TRUNK_LEVELS``)."""
    levels = [lv for lv, _ in TRUNK_LEVELS]
    names = [n for _, n in TRUNK_LEVELS]
    breadth = np.interp(t, levels, [radii[f"{n}_breadth"] for n in names])
    depth = np.interp(t, levels, [radii[f"{n}_depth"] for n in names])
    return float(min(breadth, radii["trunk_half_breadth"])), float(depth)


def _capsule(a: np.ndarray, b: np.ndarray, r: float) -> dict:
    return {"type": mujoco.mjtGeom.mjGEOM_CAPSULE, "size": [r, 0, 0], "fromto": np.concatenate([a, b])}


def _limb_geoms(skeleton: Skeleton, thin: bool = False) -> dict[int, list[dict]]:
    """Geoms of each joint's body in its body frame: type, size, pos/fromto (primitives) or box and vertices (feet).

    Sizes from :func:`body_radii` (``thin``: the thinnest plausible body). Limbs: two capsules per bone
    (``LIMB_RADII``); the hand one capsule of de Leva's hand length along the forearm. Trunk: the pelvis (at the
    hips) and spine1-3 (midway to their child; spine3's child is the neck) are each one capsule across the
    body (left-right, or front-back where the section is deeper than wide) at that height, sized by
    :func:`_trunk_section` there, whatever the spacing of the rig's spine joints; the collars capsules to the
    shoulders, the neck a capsule to the head.
    """
    off, rest = skeleton.offsets, skeleton.rest_joints
    s = _size_scale(skeleton)
    radii = body_radii(skeleton, thin)
    hip_level = rest[[1, 2], 1].mean()
    trunk_height = max(rest[12, 1] - hip_level, 1e-6)
    geoms: dict[int, list[dict]] = {}
    for j, name in enumerate(JOINT_NAMES):
        if name.endswith(("_ankle", "_foot")):
            continue
        kids = _children(j)
        part = name.split("_", 1)[-1]
        if name in ("pelvis", "spine1", "spine2", "spine3"):  # a trunk section at the body's mid height
            mid = 0.5 * (rest[1] + rest[2]) if name == "pelvis" else 0.5 * (rest[j] + rest[kids[0]])
            mid[0] = rest[0, 0]  # on the midline
            centre = mid - rest[j]
            half_breadth, half_depth = _trunk_section(radii, (mid[1] - hip_level) / trunk_height)
            r = max(min(half_breadth, half_depth), 1e-3)
            axis = np.array([max(half_breadth - r, 0.0), 0.0, 0.0]) if half_breadth >= half_depth else \
                np.array([0.0, 0.0, half_depth - r])
            geoms[j] = [_capsule(centre - axis, centre + axis, r)]
        elif name == "head":
            geoms[j] = [{"type": mujoco.mjtGeom.mjGEOM_SPHERE, "size": [radii["head"], 0, 0], "pos": _HEAD_CENTRE * s}]
        elif name == "neck":
            geoms[j] = [_capsule(np.zeros(3), off[kids[0]], radii["neck"])]
        elif name.endswith("_collar"):
            geoms[j] = [_capsule(np.zeros(3), off[kids[0]], radii["upper_arm"])]
        elif name.endswith("_wrist"):  # hand along the forearm direction
            d = off[j] / np.linalg.norm(off[j])
            length = DE_LEVA_SEGMENTS["hand"][1] / 100.0 * limb_stature(skeleton) / DE_LEVA_STATURE_M
            geoms[j] = [_capsule(np.zeros(3), d * length, radii["wrist"])]
        else:  # a limb bone: proximal and distal halves
            proximal, distal = (radii[k] for k in LIMB_RADII[part])
            end = off[kids[0]]
            geoms[j] = [_capsule(np.zeros(3), 0.5 * end, proximal), _capsule(0.5 * end, end, distal)]
    width = BODY_RATIOS["ankle"][1] / BODY_RATIOS["ankle"][0] if thin else 1.0
    for ankle, toe in ((7, 10), (8, 11)):
        heel, front = _foot_boxes(skeleton, ankle, toe, width)
        for j, (lo, hi), radius in ((ankle, heel, "heel_radius"), (toe, front, "toe_radius")):
            geoms[j] = [{"type": mujoco.mjtGeom.mjGEOM_MESH, "box": (lo, hi),
                         "vertices": _rounded_box_vertices(lo, hi, foot_shape(skeleton.rest_joints)[radius] * width)}]
    return geoms


def _foot_boxes(skeleton: Skeleton, ankle: int, toe: int, width: float = 1.0
                ) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """((lo, hi) of the heel geom in the ankle frame, (lo, hi) of the toe geom in the toe frame) [m].

    The heel geom reaches from ``FOOT_SHAPE["heel"]`` behind the ankle to the toe joint, from the sole up to the
    ankle; the toe geom from the toe joint forward, from the sole up. Both soles are
    ``sole_clearance`` below the rest toe joint, where :func:`avatarposer.data.floor.sole_points` puts them.
    ``width`` scales the half width (the thinnest plausible body's feet).
    """
    rest = skeleton.rest_joints
    f = foot_shape(rest)
    f["half_width"] *= width
    sole = sole_clearance(rest)
    dx = rest[toe][0] - rest[ankle][0]
    heel = (np.array([dx - f["half_width"], rest[toe][1] - sole - rest[ankle][1], -f["heel"]]),
            np.array([dx + f["half_width"], 0.0, rest[toe][2] - rest[ankle][2]]))
    front = (np.array([-f["half_width"], -sole, 0.0]),
             np.array([f["half_width"], 2 * f["toe_half_height"] - sole, f["toe_length"]]))
    return heel, front


def _rounded_box_vertices(lo: np.ndarray, hi: np.ndarray, radius: float) -> np.ndarray:
    """(N,3) points whose convex hull is the box ``lo``..``hi`` with every edge and corner rounded by ``radius``.

    Spheres of ``radius`` (sampled on 7 latitudes, poles included, so the flat faces are exact) at the
    8 corners of the box shrunk by ``radius``; only the points on their hull are returned.
    """
    lat = np.radians(np.arange(-90, 91, 30))[:, None]
    lon = np.radians(np.arange(0, 360, 30))[None, :]
    sphere = np.stack([np.cos(lat) * np.cos(lon), np.sin(lat) + 0 * lon, np.cos(lat) * np.sin(lon)], -1)
    sphere = np.unique(np.round(sphere.reshape(-1, 3), 12), axis=0)
    inner_lo, inner_hi = lo + radius, hi - radius
    corners = np.array([[(inner_lo, inner_hi)[(k >> i) & 1][i] for i in range(3)] for k in range(8)])
    points = (corners[:, None, :] + radius * sphere[None]).reshape(-1, 3)
    return points[ConvexHull(points).vertices]


def _stature(skeleton: Skeleton) -> float:
    """[m] standing height (sole to vertex), the neutral skeleton's scaled by the head-to-toe span."""
    return _size_scale(skeleton) * (Skeleton.neutral().height + SOLE_BELOW_TOE)


def _mirror(name: str) -> str:
    return name.replace("right_", "left_")


def body_mass_fractions() -> dict[str, float]:
    """Fraction of the body mass in each body (``JOINT_NAMES`` order) from ``DE_LEVA_SEGMENTS`` and ``BODY_SEGMENTS``."""
    return {name: sum(DE_LEVA_SEGMENTS[seg][0] * share for seg, share in BODY_SEGMENTS[_mirror(name)]) / 100.0
            for name in JOINT_NAMES}


def _inertials(skeleton: Skeleton, mass: float, geoms: dict[int, dict]) -> dict[int, tuple]:
    """(mass [kg], centre of mass (3,) [m], full inertia (6,) [kg m^2]) of each joint's body in its frame.

    Masses from :func:`body_mass_fractions`; inertia ``share * m_seg * (r * L)^2`` summed over the body's
    segments, with ``L`` the bone length for arms and legs, the geom length for the feet and de Leva's
    length scaled to the stature for the others; the longitudinal axis is the bone (limbs), the
    heel-to-toe line (feet) or y (trunk, head).
    """
    off = skeleton.offsets
    stature = _stature(skeleton) / DE_LEVA_STATURE_M
    fractions = body_mass_fractions()
    out = {}
    for j, name in enumerate(JOINT_NAMES):
        kids = _children(j)
        segs = BODY_SEGMENTS[_mirror(name)]
        main = segs[0][0]
        if main in ("upper_arm", "forearm", "thigh", "shank"):
            bone = off[kids[0]]
            length = float(np.linalg.norm(bone))
            axis = bone / length
            com = bone * _LIMB_COM_PERCENT[main] / 100.0
        elif main == "hand":
            axis = off[j] / np.linalg.norm(off[j])
            length = DE_LEVA_SEGMENTS["hand"][1] / 100.0 * stature
            com = axis * length * _LIMB_COM_PERCENT["hand"] / 100.0
        elif main == "foot":
            lo, hi = geoms[j][0]["box"]
            axis, length = np.array([0.0, 0.0, 1.0]), float(hi[2] - lo[2])
            com = (lo + hi) / 2
        else:
            axis, length = np.array([0.0, 1.0, 0.0]), None
            if name == "head":
                com = _HEAD_CENTRE * _size_scale(skeleton)
            elif name == "pelvis":  # midway between the hip joints' midpoint and spine1
                com = 0.5 * (0.5 * (off[1] + off[2]) + off[3])
            else:
                com = 0.5 * off[kids[0]] if kids else np.zeros(3)
        inertia = np.zeros((3, 3))
        for seg, share in segs:
            m_seg, l_cm, r_sag, r_trv, r_lon = DE_LEVA_SEGMENTS[seg]
            seg_length = length if length is not None and seg == main else l_cm / 100.0 * stature
            m = mass * m_seg / 100.0 * share
            if axis[1] == 1.0:  # trunk and head: sagittal about z, transverse about x, longitudinal about y
                inertia += m * seg_length ** 2 * np.diag([r_trv, r_lon, r_sag]) ** 2 / 1e4
            else:
                perp = (r_sag ** 2 + r_trv ** 2) / 2 / 1e4
                inertia += m * seg_length ** 2 * (perp * (np.eye(3) - np.outer(axis, axis))
                                                  + r_lon ** 2 / 1e4 * np.outer(axis, axis))
        full = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
        out[j] = (mass * fractions[name], np.asarray(com, dtype=float), full)
    return out


def _part_hulls(body_model, betas) -> dict[int, np.ndarray]:
    """Convex-hull vertices (in each body's frame) of the skin vertices most weighted to each SMPL-22 joint."""
    import trimesh

    verts = body_model.vertices(betas)
    joints = body_model.skeleton(betas).rest_joints
    part = body_model.skin_weights_22().argmax(1)
    hulls = {}
    for j in range(len(JOINT_NAMES)):
        pts = verts[part == j]
        if len(pts) >= 4:
            hulls[j] = np.asarray(trimesh.convex.convex_hull(pts - joints[j]).vertices)
    return hulls


def build_humanoid(skeleton: Skeleton | None = None, *, joint_type: str = "ball", actuators: bool = False,
                   gains: ActuatorGains = ActuatorGains(), body_model=None, betas=None,
                   mass: float | None = None, timestep: float = DEFAULT_TIMESTEP, scale: float = 1.0,
                   thin: bool = False) -> mujoco.MjSpec:
    """An ``MjSpec`` of the SMPL-22 humanoid (see the module docstring for names and frames).

    Args:
        skeleton: rest joints [m], SMPL body frame; the neutral skeleton if None.
        joint_type: "ball" (one 3-dof ball per joint) or "hinge" (x-y-z hinge triples).
        actuators: add one position actuator per hinge with ``gains`` (hinge models),
            or three torque motors per ball joint (ball models; the controller does the PD).
        gains: PD gains and torque limit of the actuators.
        body_model: an ``avatarposer.data.body_model.BodyModel``; if given, geoms are convex
            hulls of its skin (feet stay rounded boxes) and the skeleton comes from it and ``betas``.
        betas: shape coefficients for ``body_model``.
        mass: total body mass [kg]; default ``DEFAULT_MASS_KG`` times the squared head-to-toe span
            over the neutral skeleton's.
        timestep: physics step [s]; every rate in ``CONTROL_RATES_HZ`` must be a whole number of steps.
        scale: the body's size over a person's, as the user states it (1: a person). The skeleton must be
            a plausible body at that size (``skeleton.check_rest_plausible``: upright, bones and height in
            range), else :class:`~avatarposer.geometry.skeleton.SkeletonError` naming the skeleton, before MuJoCo runs.
        thin: every capsule and foot at its thinnest plausible size (``BODY_RATIOS``' second column), with the
            typical body's masses and excluded pairs: the humanoid that measures a motion's capture floor of
            self-penetration (:func:`sim_eval.metrics.evaluate_plausibility`). Ignored with ``body_model``.
    """
    if joint_type not in ("ball", "hinge"):
        raise AvatarPoserError(f"joint_type must be 'ball' or 'hinge', got {joint_type!r}")
    if mass is not None and not mass > 0:
        raise AvatarPoserError(f"mass must be positive [kg], got {mass}")
    steps = {rate: 1.0 / (rate * timestep) for rate in CONTROL_RATES_HZ} if timestep > 0 else {}
    if not steps or any(abs(n - round(n)) > 1e-6 for n in steps.values()):
        raise AvatarPoserError(f"timestep must divide 1/{', 1/'.join(map(str, CONTROL_RATES_HZ))} s into whole steps, "
                               f"got {timestep}; e.g. {DEFAULT_TIMESTEP:.6g} (1/480 s)")
    if body_model is not None:
        skeleton = body_model.skeleton(betas)
    skeleton = skeleton or Skeleton.neutral()
    check_rest_plausible(skeleton.rest_joints, skeleton.name, scale)  # a degenerate one breaks Qhull, upside-down MuJoCo
    mass = DEFAULT_MASS_KG * _size_scale(skeleton) ** 2 if mass is None else float(mass)
    spec = mujoco.MjSpec()
    spec.modelname = "smpl22_humanoid"
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.compiler.degree = False
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 720
    for rate, n in steps.items():
        spec.add_numeric(name=f"control_decimation_{rate}hz", data=[float(round(n))])
    _add_world(spec)

    geoms = _limb_geoms(skeleton, thin)
    inertials = _inertials(skeleton, mass, _limb_geoms(skeleton) if thin else geoms)
    hulls = _part_hulls(body_model, betas) if body_model is not None else {}
    bodies = []
    off = skeleton.offsets
    for j, name in enumerate(JOINT_NAMES):
        parent = spec.worldbody if j == 0 else bodies[PARENTS[j]]
        body = parent.add_body(name=name, pos=off[j])
        bodies.append(body)
        body.explicitinertial = True
        body.mass, body.ipos, body.fullinertia = inertials[j]
        if j == 0:
            body.add_freejoint(name=ROOT_JOINT)
        elif joint_type == "ball":
            cone = np.abs(joint_ranges_deg(name)).max()
            body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_BALL, limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                           range=[0.0, np.radians(cone)], damping=JOINT_DAMPING, armature=JOINT_ARMATURE)
        else:
            for k, axis in enumerate("xyz"):
                body.add_joint(name=f"{name}_{axis}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=np.eye(3)[k],
                               limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                               range=np.radians(joint_ranges_deg(name)[k]), damping=JOINT_DAMPING,
                               armature=JOINT_ARMATURE)
        common = {"rgba": [0.8, 0.6, 0.4, 1.0], "friction": [1.0, 0.005, 0.0001], "condim": 3}
        if j in hulls and j not in FOOT_JOINTS:
            spec.add_mesh(name=f"{name}_hull", uservert=hulls[j].ravel().tolist())
            body.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{name}_hull", **common)
            continue
        for k, g in enumerate(geoms[j]):
            gname = f"{name}_geom" if k == 0 else f"{name}_geom{k}"
            if "vertices" in g:
                spec.add_mesh(name=f"{name}_sole", uservert=g["vertices"].ravel().tolist())
                body.add_geom(name=gname, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{name}_sole", **common)
            elif "fromto" in g:
                body.add_geom(name=gname, type=g["type"], size=g["size"], fromto=g["fromto"], **common)
            else:
                body.add_geom(name=gname, type=g["type"], size=g["size"], pos=g["pos"], **common)
    for site, j in zip(SITE_NAMES, SITE_JOINTS):
        pos = np.zeros(3)
        if site.endswith("foot_site"):
            pos[1] = -sole_clearance(skeleton.rest_joints)
        bodies[j].add_site(name=site, pos=pos, size=[0.02, 0, 0], rgba=[0.2, 0.8, 0.2, 1.0])
    if joint_type == "ball":
        _add_ligaments(spec, bodies, skeleton)
    _add_camera(bodies[0])
    if actuators:
        _add_actuators(spec, joint_type, gains)
    if thin and body_model is None:  # the typical body's excluded pairs, so the two count the same pairs
        typical = build_humanoid(skeleton, joint_type=joint_type, timestep=timestep, scale=scale)
        for e in typical.excludes:
            spec.add_exclude(bodyname1=e.bodyname1, bodyname2=e.bodyname2)
    else:
        _exclude_standing_contacts(spec)
    return spec


def _add_ligaments(spec: mujoco.MjSpec, bodies: list, skeleton: Skeleton) -> None:
    """Limited spatial tendons that make the ball knees and elbows hinge-like (see ``_HINGE_LIGAMENTS``).

    ``<joint>_side`` joins two points on the flexion axis, one on each body, that coincide at rest: a
    rotation about that axis keeps them together, any other rotation by ``angle`` parts them by
    ``2 r sin(angle / 2)``, capped at the allowed off-axis angle. ``<joint>_hyper`` joins a point on the
    extension side of the parent, ``r`` from the joint and tilted toward the parent bone by 45 deg, to
    its mirror image on the child: flexion lengthens it, hyperextension shortens it, bounded from below.
    """
    r = _LIGAMENT_RADIUS * _size_scale(skeleton)
    off = skeleton.offsets
    for name, (axis, off_axis_deg, hyper_deg) in _HINGE_LIGAMENTS.items():
        j = JOINT_NAMES.index(name)
        axis = np.asarray(axis)
        bone = off[_children(j)[0]]
        d = bone / np.linalg.norm(bone)
        extension = -np.cross(axis, d)  # the child bone's end moves along cross(axis, d) in flexion
        beta = np.pi / 4
        points = {"side": (r * axis, r * axis),
                  "hyper": (r * (np.cos(beta) * extension - np.sin(beta) * d),
                            r * (np.cos(beta) * extension + np.sin(beta) * d))}
        ranges = {"side": [0.0, 2 * r * np.sin(np.radians(off_axis_deg) / 2)],
                  "hyper": [2 * r * np.sin((2 * beta - np.radians(hyper_deg)) / 2), 3 * r]}
        for kind, (p_parent, p_child) in points.items():
            sites = (f"{name}_{kind}_parent", f"{name}_{kind}_child")
            bodies[PARENTS[j]].add_site(name=sites[0], pos=off[j] + p_parent, size=[0.005, 0, 0], group=4)
            bodies[j].add_site(name=sites[1], pos=p_child, size=[0.005, 0, 0], group=4)
            tendon = spec.add_tendon(name=f"{name}_{kind}", limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                                     range=ranges[kind], group=4)
            for site in sites:
                tendon.wrap_site(site)


def _add_world(spec: mujoco.MjSpec) -> None:
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.25, 0.3, 0.35], rgb2=[0.35, 0.4, 0.45], width=512, height=512)
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[0.6, 0.7, 0.8], rgb2=[0.1, 0.1, 0.15], width=256, height=256)
    mat = spec.add_material(name="grid", texrepeat=[1, 1], texuniform=True, reflectance=0.1)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    spec.worldbody.add_geom(name=FLOOR_GEOM, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], material="grid",
                            friction=[1.0, 0.005, 0.0001], condim=3)
    spec.worldbody.add_light(name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[0, 0, 5],
                             dir=[0.3, 0.3, -1.0], diffuse=[0.8, 0.8, 0.8], castshadow=True)


def _add_camera(pelvis) -> None:
    """A camera 3.5 m in front (world -y) of the centre of mass, following it, looking at the body."""
    # qpos0 has identity root orientation, so the pelvis frame equals the world frame here.
    cam = pelvis.add_camera(name=TRACKING_CAMERA, mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM, pos=[0.0, -3.5, 0.4])
    cam.quat = Rotation.from_euler("x", 85, degrees=True).as_quat(scalar_first=True)
    cam.fovy = 50.0


def _add_actuators(spec: mujoco.MjSpec, joint_type: str, gains: ActuatorGains) -> None:
    for name in JOINT_NAMES[1:]:
        if joint_type == "hinge":
            for axis in "xyz":
                act = spec.add_actuator(name=f"{name}_{axis}", target=f"{name}_{axis}",
                                        trntype=mujoco.mjtTrn.mjTRN_JOINT)
                act.set_to_position(kp=gains.kp)
                spec.joint(f"{name}_{axis}").damping = [JOINT_DAMPING + gains.kd, 0.0, 0.0]  # never clamped
                act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
                act.forcerange = [-gains.force_limit, gains.force_limit]
        else:
            for k, axis in enumerate("xyz"):
                gear = np.zeros(6)
                gear[k] = 1.0
                act = spec.add_actuator(name=f"{name}_{axis}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                                        gear=gear)
                act.set_to_motor()
                act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
                act.ctrlrange = [-gains.force_limit, gains.force_limit]


def _exclude_standing_contacts(spec: mujoco.MjSpec) -> None:
    """Exclude every body pair whose geoms touch in one of ``STANDING_POSES`` (no floor), found with ``mj_collision``."""
    model = spec.compile()
    model.geom_contype[model.geom(FLOOR_GEOM).id] = 0
    model.geom_conaffinity[model.geom(FLOOR_GEOM).id] = 0
    data = mujoco.MjData(model)
    pairs = set()
    for pose in STANDING_POSES.values():
        data.qpos[:] = pose_qpos(model, pose)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_collision(model, data)
        for c in data.contact[:data.ncon]:
            pairs.add(tuple(sorted((model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]))))
    for b1, b2 in sorted(pairs):
        spec.add_exclude(bodyname1=model.body(b1).name, bodyname2=model.body(b2).name)


def pose_qpos(model: mujoco.MjModel, pose: dict[str, tuple[float, float, float]]) -> np.ndarray:
    """(nq,) ``qpos0`` of ``model`` with joint name -> local rotation vector [rad] ``pose`` set (ball or hinge joints)."""
    qpos = model.qpos0.copy()
    for name, rotvec in pose.items():
        rot = Rotation.from_rotvec(rotvec)
        ball = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if ball >= 0:
            adr = model.jnt_qposadr[ball]
            qpos[adr:adr + 4] = rot.as_quat(scalar_first=True)
        else:
            for axis, angle in zip("xyz", rot.as_euler("XYZ")):
                qpos[model.jnt_qposadr[model.joint(f"{name}_{axis}").id]] = angle
    return qpos


def humanoid_xml(skeleton: Skeleton | None = None, **kwargs) -> str:
    """MJCF XML text of :func:`build_humanoid` (same arguments)."""
    spec = build_humanoid(skeleton, **kwargs)
    spec.compile()
    return spec.to_xml()


def compile_humanoid(skeleton: Skeleton | None = None, **kwargs) -> mujoco.MjModel:
    """Compiled ``MjModel`` of :func:`build_humanoid` (same arguments)."""
    return build_humanoid(skeleton, **kwargs).compile()


def body_weight(model: mujoco.MjModel) -> float:
    """Total mass times gravity [N] of the humanoid in ``model``."""
    return float(model.body_subtreemass[1] * np.linalg.norm(model.opt.gravity))

