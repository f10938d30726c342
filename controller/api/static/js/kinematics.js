// Rotary delta kinematics for the 3D view, the same geometry as controller/kinematics
// (DESIGN.md §2): motor i at azimuth 120*i deg on a circle of radius R, its axis tangent
// to it; q_i = 0 with the upper arm horizontal and pointing radially outward, positive
// turning it downward (knee-out branch); the platform stays parallel to the base and its
// joints sit on a circle of radius r; q3 is the tool yaw about +z. Units: mm, degrees.

export const DEFAULT_GEOMETRY = Object.freeze({
  base_radius: 300, // R
  platform_radius: 78, // r
  upper_arm: 800, // L
  forearm: 2000, // l
  tool_length: 100, // TCP (chuck tip) below the platform joint plane, mm
});

const DEG = Math.PI / 180;

/** Unit vector of motor i's radial direction (azimuth 120*i deg). */
export function motorDirection(i) {
  const a = 120 * i * DEG;
  return [Math.cos(a), Math.sin(a), 0];
}

/** Shoulder (motor axis) point of arm i, mm. */
export function shoulder(geom, i) {
  const u = motorDirection(i);
  return [geom.base_radius * u[0], geom.base_radius * u[1], 0];
}

/** Elbow point of arm i at joint angle q_deg, mm. */
export function elbow(geom, i, qDeg) {
  const u = motorDirection(i);
  const q = qDeg * DEG;
  const rad = geom.base_radius + geom.upper_arm * Math.cos(q);
  return [rad * u[0], rad * u[1], -geom.upper_arm * Math.sin(q)];
}

/** Platform joint of arm i when the platform centre is at p, mm. */
export function platformJoint(geom, i, p) {
  const u = motorDirection(i);
  return [p[0] + geom.platform_radius * u[0], p[1] + geom.platform_radius * u[1], p[2]];
}

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => Math.sqrt(dot(a, a));

/**
 * Forward kinematics: joint angles [q0, q1, q2, q3] deg -> {x, y, z, yaw_deg, platform, elbows}
 * (TCP in mm; platform centre and the three elbows as [x, y, z]), or null when the arms
 * cannot close (unreachable). The lower of the two sphere intersections is the robot's.
 */
export function forward(geom, q) {
  const centres = [0, 1, 2].map((i) => sub(elbow(geom, i, q[i]), scale(motorDirection(i), geom.platform_radius)));
  const l = geom.forearm;
  const d01 = sub(centres[1], centres[0]);
  const d = norm(d01);
  const ex = scale(d01, 1 / d);
  const d02 = sub(centres[2], centres[0]);
  const i = dot(ex, d02);
  const eyRaw = sub(d02, scale(ex, i));
  const ey = scale(eyRaw, 1 / norm(eyRaw));
  let ez = cross(ex, ey);
  if (ez[2] > 0) ez = scale(ez, -1); // take the intersection below the arms
  const j = dot(ey, d02);
  const x = d / 2;
  const y = (i * i + j * j) / (2 * j) - (i / j) * x;
  const z2 = l * l - x * x - y * y;
  if (!(z2 >= 0)) return null;
  const platform = add(add(centres[0], add(scale(ex, x), scale(ey, y))), scale(ez, Math.sqrt(z2)));
  return {
    x: platform[0],
    y: platform[1],
    z: platform[2] - geom.tool_length,
    yaw_deg: q.length > 3 ? q[3] : 0,
    platform,
    elbows: [0, 1, 2].map((k) => elbow(geom, k, q[k])),
  };
}

/**
 * Inverse kinematics: TCP {x, y, z, yaw_deg} mm/deg -> [q0, q1, q2, q3] deg (knee-out),
 * or null when a forearm cannot reach.
 */
export function inverse(geom, pose) {
  const p = [pose.x, pose.y, pose.z + geom.tool_length];
  const q = [];
  for (let k = 0; k < 3; k++) {
    const u = motorDirection(k);
    const v = [-u[1], u[0], 0];
    const a = dot(p, u) + geom.platform_radius - geom.base_radius; // radial, from the motor axis
    const b = dot(p, v); // along the motor axis
    const c = p[2];
    const L = geom.upper_arm;
    const K = (geom.forearm ** 2 - a * a - b * b - c * c - L * L) / (2 * L);
    const rho = Math.hypot(a, c);
    if (rho === 0 || Math.abs(K) > rho) return null;
    let angle = (Math.atan2(c, -a) + Math.acos(K / rho)) / DEG;
    if (angle > 180) angle -= 360;
    if (angle <= -180) angle += 360;
    q.push(angle);
  }
  q.push(pose.yaw_deg ?? 0);
  return q;
}

/** Geometry from the daemon's robot config section (missing keys keep DESIGN.md's defaults). */
export function geometryFrom(robot) {
  const g = { ...DEFAULT_GEOMETRY };
  if (robot) for (const key of Object.keys(g)) if (typeof robot[key] === "number") g[key] = robot[key];
  return Object.freeze(g);
}
