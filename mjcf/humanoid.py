"""An SMPL-22 MuJoCo humanoid built with ``mujoco.MjSpec`` from a :class:`~avatarposer.skeleton.Skeleton`.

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
* One collision geom per body, named ``<body>_geom``: capsules for limbs and
  torso along the bones, radii scaled by the head-to-toe span, a sphere head,
  boxes for the feet (``left_ankle_geom``/``left_foot_geom`` etc., listed in
  ``FOOT_GEOMS``). With a body model, the other geoms are convex hulls of the
  skin vertices of each part. Masses follow from ``density`` (71 kg neutral).
* Sites (``SITE_NAMES``): ``head_site``, ``left_wrist_site``,
  ``right_wrist_site`` at those joints; ``left_foot_site``/``right_foot_site``
  at the sole under the toe joints (SMPL ``*_foot``).
* World: ``floor`` plane at z = 0, a camera ``track`` following the centre of
  mass, a directional light.
* Self-collision: MuJoCo skips parent-child pairs; pairs of body geoms that
  already overlap in the rest pose (e.g. spine segments, chest and upper arms)
  are excluded too, so a T-pose has no self-contacts.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from avatarposer.skeleton import FOOT_JOINTS, JOINT_NAMES, NEUTRAL_REST_JOINTS, PARENTS, SOLE_BELOW_TOE, Skeleton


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

# Capsule/sphere radii [m] of the neutral skeleton, scaled by the head-to-toe span for other subjects.
_RADIUS = {
    "pelvis": 0.085, "left_hip": 0.065, "right_hip": 0.065, "spine1": 0.095, "left_knee": 0.05,
    "right_knee": 0.05, "spine2": 0.1, "spine3": 0.115, "neck": 0.05, "left_collar": 0.05,
    "right_collar": 0.05, "head": 0.1, "left_shoulder": 0.045, "right_shoulder": 0.045,
    "left_elbow": 0.037, "right_elbow": 0.037, "left_wrist": 0.035, "right_wrist": 0.035,
}
# Foot boxes of the neutral skeleton [m]: half width (x), sole depth under the toe joint,
# heel behind the ankle (-z), toe length in front of the toe joint (+z), toe half height.
_FOOT = {"half_width": 0.048, "sole_below_toe": SOLE_BELOW_TOE, "heel": 0.07, "toe_length": 0.06,
         "toe_half_height": 0.025}
# Ball joint range [deg] (largest rotation angle from the rest pose); hinges use +- this per axis.
_RANGE_DEG = {
    "left_hip": 140, "right_hip": 140, "spine1": 60, "left_knee": 160, "right_knee": 160, "spine2": 45,
    "left_ankle": 70, "right_ankle": 70, "spine3": 45, "left_foot": 60, "right_foot": 60, "neck": 60,
    "left_collar": 40, "right_collar": 40, "head": 70, "left_shoulder": 170, "right_shoulder": 170,
    "left_elbow": 165, "right_elbow": 165, "left_wrist": 100, "right_wrist": 100,
}
_HAND_LENGTH = 0.09  # [m] wrist to the centre of the palm-and-finger capsule's far end
_HEAD_CENTRE = np.array([0.0, 0.09, 0.02])  # [m] head sphere centre from the head joint


@dataclasses.dataclass(frozen=True)
class ActuatorGains:
    """PD gains of the optional position actuators (hinge models only).

    Attributes:
        kp: position gain [N m / rad].
        kd: velocity gain [N m s / rad].
        force_limit: actuator torque limit [N m].
    """

    kp: float = 300.0
    kd: float = 30.0
    force_limit: float = 300.0


def _children(j: int) -> list[int]:
    return [c for c, p in enumerate(PARENTS) if p == j]


def _size_scale(skeleton: Skeleton) -> float:
    """Head-to-toe joint span of ``skeleton`` over the neutral one's: scales radii and feet."""
    def span(rest):
        return rest[15, 1] - rest[[10, 11], 1].min()
    return float(span(skeleton.rest_joints) / span(NEUTRAL_REST_JOINTS))


def _limb_geoms(skeleton: Skeleton) -> dict[int, dict]:
    """Primitive geom (type, size, pos/fromto) of each joint's body in its body frame."""
    rest, off = skeleton.rest_joints, skeleton.offsets
    s = _size_scale(skeleton)
    geoms: dict[int, dict] = {}
    for j, name in enumerate(JOINT_NAMES):
        if name.endswith(("_ankle", "_foot")):
            continue
        r = _RADIUS[name] * s
        kids = _children(j)
        if name == "pelvis":  # hip to hip
            fromto = np.concatenate([off[1], off[2]])
        elif name == "spine3":  # across the chest, midway to the neck
            mid = 0.5 * off[12]
            half = 0.5 * abs(off[13][0] - off[14][0])
            fromto = np.concatenate([mid + [half, 0, 0], mid - [half, 0, 0]])
        elif name == "head":
            geoms[j] = {"type": mujoco.mjtGeom.mjGEOM_SPHERE, "size": [r, 0, 0], "pos": _HEAD_CENTRE * s}
            continue
        elif name.endswith("_wrist"):  # hand along the forearm direction
            d = off[j] / np.linalg.norm(off[j])
            fromto = np.concatenate([np.zeros(3), d * _HAND_LENGTH * s])
        else:
            fromto = np.concatenate([np.zeros(3), off[kids[0]]])
        geoms[j] = {"type": mujoco.mjtGeom.mjGEOM_CAPSULE, "size": [r, 0, 0], "fromto": fromto}
    for ankle, toe in ((7, 10), (8, 11)):
        f = {k: v * s for k, v in _FOOT.items()}
        sole_y = rest[toe][1] - f["sole_below_toe"]
        # Heel box in the ankle body: from behind the ankle to the toe joint, sole to ankle height.
        lo = np.array([rest[toe][0] - rest[ankle][0] - f["half_width"], sole_y - rest[ankle][1], -f["heel"]])
        hi = np.array([rest[toe][0] - rest[ankle][0] + f["half_width"], 0.0, rest[toe][2] - rest[ankle][2]])
        geoms[ankle] = {"type": mujoco.mjtGeom.mjGEOM_BOX, "size": (hi - lo) / 2, "pos": (hi + lo) / 2}
        # Toe box in the toe body: in front of the toe joint, down to the sole.
        lo = np.array([-f["half_width"], -f["sole_below_toe"], 0.0])
        hi = np.array([f["half_width"], 2 * f["toe_half_height"] - f["sole_below_toe"], f["toe_length"]])
        geoms[toe] = {"type": mujoco.mjtGeom.mjGEOM_BOX, "size": (hi - lo) / 2, "pos": (hi + lo) / 2}
    return geoms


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
                   density: float = 1000.0) -> mujoco.MjSpec:
    """An ``MjSpec`` of the SMPL-22 humanoid (see the module docstring for names and frames).

    Args:
        skeleton: rest joints [m], SMPL body frame; the neutral skeleton if None.
        joint_type: "ball" (one 3-dof ball per joint) or "hinge" (x-y-z hinge triples).
        actuators: add one position actuator per hinge with ``gains`` (hinge models),
            or three torque motors per ball joint (ball models; the controller does the PD).
        gains: PD gains and torque limit of the actuators.
        body_model: an ``avatarposer.body_model.BodyModel``; if given, geoms are convex
            hulls of its skin (feet stay boxes) and the skeleton comes from it and ``betas``.
        betas: shape coefficients for ``body_model``.
        density: body density [kg/m^3] for the geom masses.
    """
    if joint_type not in ("ball", "hinge"):
        raise ValueError(f"joint_type must be 'ball' or 'hinge', got {joint_type!r}")
    if not density > 0:
        raise ValueError(f"density must be positive, got {density}")
    if body_model is not None:
        skeleton = body_model.skeleton(betas)
    skeleton = skeleton or Skeleton.neutral()
    spec = mujoco.MjSpec()
    spec.modelname = "smpl22_humanoid"
    spec.option.timestep = 1.0 / 60.0
    spec.compiler.degree = False
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 720
    _add_world(spec)

    geoms = _limb_geoms(skeleton)
    hulls = _part_hulls(body_model, betas) if body_model is not None else {}
    bodies = []
    off = skeleton.offsets
    for j, name in enumerate(JOINT_NAMES):
        parent = spec.worldbody if j == 0 else bodies[PARENTS[j]]
        body = parent.add_body(name=name, pos=off[j])
        bodies.append(body)
        if j == 0:
            body.add_freejoint(name=ROOT_JOINT)
        elif joint_type == "ball":
            body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_BALL, limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                           range=[0.0, np.radians(_RANGE_DEG[name])], damping=1.0, armature=0.01)
        else:
            for k, axis in enumerate("xyz"):
                body.add_joint(name=f"{name}_{axis}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=np.eye(3)[k],
                               limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                               range=np.radians(_RANGE_DEG[name]) * np.array([-1.0, 1.0]), damping=1.0, armature=0.01)
        g = geoms[j]
        common = {"name": f"{name}_geom", "density": density, "rgba": [0.8, 0.6, 0.4, 1.0],
                  "friction": [1.0, 0.005, 0.0001], "condim": 3}
        if j in hulls and j not in FOOT_JOINTS:
            spec.add_mesh(name=f"{name}_hull", uservert=hulls[j].ravel().tolist())
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{name}_hull", **common)
        elif "fromto" in g:
            body.add_geom(type=g["type"], size=g["size"], fromto=g["fromto"], **common)
        else:
            body.add_geom(type=g["type"], size=g["size"], pos=g["pos"], **common)
    for site, j in zip(SITE_NAMES, SITE_JOINTS):
        pos = np.zeros(3)
        if site.endswith("foot_site"):
            pos[1] = -_FOOT["sole_below_toe"] * _size_scale(skeleton)
        bodies[j].add_site(name=site, pos=pos, size=[0.02, 0, 0], rgba=[0.2, 0.8, 0.2, 1.0])
    _add_camera(bodies[0])
    if actuators:
        _add_actuators(spec, joint_type, gains)
    _exclude_rest_contacts(spec)
    return spec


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
                act.set_to_position(kp=gains.kp, kv=gains.kd)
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


def _exclude_rest_contacts(spec: mujoco.MjSpec) -> None:
    """Exclude body pairs whose geoms overlap in the rest pose (no floor)."""
    model = spec.compile()
    model.geom_contype[model.geom(FLOOR_GEOM).id] = 0
    model.geom_conaffinity[model.geom(FLOOR_GEOM).id] = 0
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_collision(model, data)
    pairs = set()
    for c in data.contact[:data.ncon]:
        b1, b2 = sorted((model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]))
        pairs.add((b1, b2))
    for b1, b2 in sorted(pairs):
        spec.add_exclude(bodyname1=model.body(b1).name, bodyname2=model.body(b2).name)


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

