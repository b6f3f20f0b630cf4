// Pure maths of the WebXR page (no DOM, no three.js): protocol v1 messages and the avatar's joints.
// Axes are WebXR's (right-handed, +y up, -z forward, metres); quaternions are {x, y, z, w} / [x, y, z, w].

export const NUM_JOINTS = 22;
// SMPL joint parents (avatarposer/geometry/skeleton.py PARENTS), joint order SMPL 0-21.
export const PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19];
export const HEAD = 15;
export const NECK = 12;
export const LOST = Object.freeze({ lost: true });

// A finite number, or an array of `n` finite numbers (nested `depth` levels of length n, m...).
function finiteArray(value, ...shape) {
  if (shape.length === 0) return typeof value === 'number' && Number.isFinite(value);
  if (!Array.isArray(value) || value.length !== shape[0]) return false;
  return value.every((v) => finiteArray(v, ...shape.slice(1)));
}

// An XRRigidTransform (or an XRPose's transform) -> the protocol's {position, rotation}.
export function wirePose(transform) {
  const p = transform.position, q = transform.orientation;
  const values = [p.x, p.y, p.z, q.x, q.y, q.z, q.w];
  if (!values.every(Number.isFinite)) return LOST;
  return { position: { x: p.x, y: p.y, z: p.z }, rotation: { x: q.x, y: q.y, z: q.z, w: q.w } };
}

// An XRPose (or null) -> wire pose; a missing or emulated (not really tracked) pose is lost.
export function trackerPose(pose) {
  if (!pose || pose.emulatedPosition) return LOST;
  return wirePose(pose.transform);
}

// The `frame` message: time [s] from the XR frame's time [ms].
export function frameMessage(seq, timeMs, head, left, right) {
  return { type: 'frame', seq, time: timeMs / 1000, head, left_wrist: left, right_wrist: right };
}

export function helloMessage(rate) {
  const r = Number.isFinite(rate) && rate > 0 && rate <= 1000 ? rate : 72;
  return { type: 'hello', convention: 'webxr', rate: r, version: 1 };
}

// A server message (text) -> a checked object, or {type: 'invalid', why}. Nothing from the server is
// trusted: arrays are checked for shape and finite numbers before they are used.
export function parseServerMessage(text) {
  let msg;
  try {
    msg = JSON.parse(text);
  } catch (e) {
    return { type: 'invalid', why: 'the server sent text that is not JSON' };
  }
  if (msg === null || typeof msg !== 'object' || Array.isArray(msg)) return { type: 'invalid', why: 'not an object' };
  if (msg.type === 'ready') {
    if (!finiteArray(msg.rest_joints, NUM_JOINTS, 3)) return { type: 'invalid', why: 'ready without 22 rest joints' };
    return msg;
  }
  if (msg.type === 'pose') {
    const hasBones = finiteArray(msg.bone_rotations, NUM_JOINTS, 4) && finiteArray(msg.root_position, 3);
    const hasPoses = finiteArray(msg.poses, NUM_JOINTS * 3) && finiteArray(msg.trans, 3);
    if (!hasBones && !hasPoses) return { type: 'invalid', why: 'pose without bone_rotations or poses' };
    return msg;
  }
  if (msg.type === 'error') return { type: 'error', message: String(msg.message ?? ''), seq: msg.seq };
  return { type: 'invalid', why: 'unknown message type' };
}

// Rotate vector v (3) by the unit quaternion q = [x, y, z, w].
export function rotate(q, v) {
  const [x, y, z, w] = q;
  const tx = 2 * (y * v[2] - z * v[1]), ty = 2 * (z * v[0] - x * v[2]), tz = 2 * (x * v[1] - y * v[0]);
  return [v[0] + w * tx + (y * tz - z * ty), v[1] + w * ty + (z * tx - x * tz), v[2] + w * tz + (x * ty - y * tx)];
}

function normalised(q) {
  const n = Math.hypot(q[0], q[1], q[2], q[3]);
  return n > 0 ? [q[0] / n, q[1] / n, q[2] / n, q[3] / n] : [0, 0, 0, 1];
}

// Joint positions (22 x [x, y, z], WebXR axes) from a device-convention pose reply:
// joint j = joint parent + bone_rotation[parent] * B * (rest[j] - rest[parent]), joint 0 = root_position,
// with B = diag(-1, 1, -1) the SMPL body frame (x left, y up, z forward) of a T-pose facing -z.
export function jointsFromBones(boneRotations, rootPosition, restJoints) {
  const out = [rootPosition.slice(0, 3)];
  const q = boneRotations.map(normalised);
  for (let j = 1; j < NUM_JOINTS; j++) {
    const p = PARENTS[j];
    const d = [-(restJoints[j][0] - restJoints[p][0]), restJoints[j][1] - restJoints[p][1],
      -(restJoints[j][2] - restJoints[p][2])];
    const r = rotate(q[p], d);
    out.push([out[p][0] + r[0], out[p][1] + r[1], out[p][2] + r[2]]);
  }
  return out;
}

function axisAngleMatrix(a) {
  const t = Math.hypot(a[0], a[1], a[2]);
  if (t < 1e-12) return [1, 0, 0, 0, 1, 0, 0, 0, 1];
  const x = a[0] / t, y = a[1] / t, z = a[2] / t, c = Math.cos(t), s = Math.sin(t), k = 1 - c;
  return [c + x * x * k, x * y * k - z * s, x * z * k + y * s,
    y * x * k + z * s, c + y * y * k, y * z * k - x * s,
    z * x * k - y * s, z * y * k + x * s, c + z * z * k];
}

function matMul(a, b) {
  const o = new Array(9);
  for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) {
    o[3 * i + j] = a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j];
  }
  return o;
}

function matVec(a, v) {
  return [a[0] * v[0] + a[1] * v[1] + a[2] * v[2], a[3] * v[0] + a[4] * v[1] + a[5] * v[2],
    a[6] * v[0] + a[7] * v[1] + a[8] * v[2]];
}

// Joint positions (WebXR axes) from `poses` (66 axis-angle, local to the parent; joint 0 body -> project
// world) and `trans` (project world, z up): forward kinematics, then world (x, y, z) -> xr (x, z, -y).
export function jointsFromPoses(poses, trans, restJoints) {
  const world = [], global = [];
  for (let j = 0; j < NUM_JOINTS; j++) {
    const local = axisAngleMatrix(poses.slice(3 * j, 3 * j + 3));
    const p = PARENTS[j];
    if (p < 0) {
      global.push(local);
      world.push([restJoints[0][0] + trans[0], restJoints[0][1] + trans[1], restJoints[0][2] + trans[2]]);
    } else {
      global.push(matMul(global[p], local));
      const d = matVec(global[p], [restJoints[j][0] - restJoints[p][0], restJoints[j][1] - restJoints[p][1],
        restJoints[j][2] - restJoints[p][2]]);
      world.push([world[p][0] + d[0], world[p][1] + d[1], world[p][2] + d[2]]);
    }
  }
  return world.map(([x, y, z]) => [x, z, -y]);
}

// The joints of a checked pose reply with the rest joints in force.
export function jointsOf(msg, restJoints) {
  if (msg.bone_rotations && msg.root_position) return jointsFromBones(msg.bone_rotations, msg.root_position, restJoints);
  return jointsFromPoses(msg.poses, msg.trans, restJoints);
}

// Column-major 4x4 (three.js Matrix4.fromArray order) reflecting through the vertical plane with unit
// horizontal normal n = [nx, 0, nz] through point c: x' = x - 2 n (n . (x - c)).
export function reflectionMatrix(n, c) {
  const [nx, , nz] = n;
  const d = nx * c[0] + nz * c[2];
  return [1 - 2 * nx * nx, 0, -2 * nx * nz, 0,
    0, 1, 0, 0,
    -2 * nx * nz, 0, 1 - 2 * nz * nz, 0,
    2 * d * nx, 0, 2 * d * nz, 1];
}

// The horizontal forward (unit [x, 0, z]) of a head orientation q = [x, y, z, w] (its -z axis), or -z.
export function headingOf(q) {
  const f = rotate(normalised(q), [0, 0, -1]);
  const n = Math.hypot(f[0], f[2]);
  return n > 1e-6 ? [f[0] / n, 0, f[2] / n] : [0, 0, -1];
}

// The calibration summary of a `ready` as [label, text] rows (every value shown as text).
export function calibrationRows(calibration) {
  if (calibration === null || calibration === undefined) return [['avatar', 'the network\'s training body (not calibrated yet)']];
  if (typeof calibration !== 'object' || Array.isArray(calibration)) return [['avatar', String(calibration)]];
  const fmt = (key, value) => {
    if (typeof value === 'number' && Number.isFinite(value)) {
      return ['floor_z', 'head_height', 'height', 'arm_span'].includes(key) ? `${value.toFixed(3)} m` : value.toFixed(3);
    }
    return value === null || value === undefined ? '-' : String(value);
  };
  return Object.keys(calibration).slice(0, 16).map((key) => [String(key).slice(0, 40), fmt(key, calibration[key]).slice(0, 200)]);
}
