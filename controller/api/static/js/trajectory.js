// The planned trajectory as the page uses it: the daemon's last plan (Plan.to_json() plus
// the sampled arrays the axes receive: t, xyz, yaw, q (n,4) deg, grip) split into the
// paper's three steps (Fig. 17): I home -> pick (green), II pick -> place with the part
// (blue), III place -> home (red). Units: s, mm, deg.

export const STEP_COLOURS = Object.freeze(["#1db954", "#1e6fff", "#e53935"]);
export const STEP_NAMES = Object.freeze(["I: home → pick", "II: pick → place", "III: place → home"]);

/** The sampled arrays of a plan, whichever of the documented spellings it uses. */
export function samples(plan) {
  const tr = plan && (plan.trajectory || plan.path || plan);
  if (!tr || !Array.isArray(tr.t) || !tr.t.length) return null;
  const n = tr.t.length;
  const xyz = tr.xyz || (tr.x ? tr.t.map((_, i) => [tr.x[i], tr.y[i], tr.z[i]]) : null);
  const q = tr.q || (tr.q0 ? tr.t.map((_, i) => [tr.q0[i], tr.q1[i], tr.q2[i], tr.q3 ? tr.q3[i] : 0]) : null);
  if (!xyz || !q || xyz.length !== n || q.length !== n) return null;
  const grip = (tr.grip || new Array(n).fill(0)).map((g) => (g ? 1 : 0));
  const yaw = tr.yaw || q.map((row) => row[3] ?? 0);
  return { n, t: tr.t, xyz, q, grip, yaw };
}

/**
 * Step index (0, 1, 2) of every sample from the grip signal: before the first grip -> I,
 * while gripped -> II, after the release -> III. The grip dwell belongs to step I, the
 * release dwell to step II, as in Fig. 18's intermissions.
 */
export function stepOfSamples(grip) {
  const first = grip.indexOf(1);
  if (first < 0) return grip.map(() => 0);
  const last = grip.lastIndexOf(1);
  return grip.map((_, i) => (i < first ? 0 : i <= last ? 1 : 2));
}

/** [t_start, t_end] of the grip and release dwells from the plan's segments, if named. */
export function dwells(plan) {
  const segs = (plan && plan.segments) || [];
  return segs.filter((s) => /grip|release|dwell/i.test(s.name)).map((s) => ({ name: s.name, t0: s.t_start, t1: s.t_end }));
}

/** Index of the last sample at or before time t (binary search; t clamps to the ends). */
export function indexAt(t, times) {
  let lo = 0;
  let hi = times.length - 1;
  if (t <= times[0]) return 0;
  if (t >= times[hi]) return hi;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (times[mid] <= t) lo = mid; else hi = mid;
  }
  return lo;
}

/** The scene the plan was made for (pick, place, obstacles, table_z), if the daemon sent it. */
export function planScene(plan) {
  return (plan && (plan.scene || plan.input)) || null;
}
