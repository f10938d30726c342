// The parts table beside the camera image: label, score, x, y, yaw, role.
import { el, fmt } from "./dom.js";
import { partKind } from "./camera_view.js";

/**
 * A part's pose for the table: robot-frame mm/deg when the daemon has mapped it through the
 * calibration (the acquisition's `robot_parts[i]`, same order as `parts`, or a per-part
 * `robot` {x, y, yaw_deg}), else image px/deg.
 */
export function partPose(part, robotPart = null) {
  const t = robotPart || part.robot || part.table;
  if (t && typeof t.x === "number") return { x: t.x, y: t.y, yaw: t.yaw_deg ?? t.yaw, unit: "mm" };
  if (typeof part.x_mm === "number") return { x: part.x_mm, y: part.y_mm, yaw: part.yaw_deg, unit: "mm" };
  return { x: part.centroid_px[0], y: part.centroid_px[1], yaw: part.angle_deg, unit: "px" };
}

/** Fill <tbody> with one row per acquired region; returns the unit used for x and y. */
export function renderPartsTable(tbody, unitCell, acquisition) {
  tbody.replaceChildren();
  if (!acquisition || !acquisition.parts.length) {
    tbody.append(el("tr", {}, el("td", { colspan: 6, class: "muted" }, "no parts acquired yet")));
    return null;
  }
  let unit = null;
  const robotParts = Array.isArray(acquisition.robot_parts) ? acquisition.robot_parts : [];
  acquisition.parts.forEach((part, i) => {
    const pose = partPose(part, robotParts[i]);
    unit = unit || pose.unit;
    const kind = partKind(part);
    const flags = part.flags && part.flags.length ? ` (${part.flags.join(", ")})` : "";
    tbody.append(el("tr", { class: `kind-${kind}`, dataset: { kind } },
      el("td", {}, part.label ?? "unknown"),
      el("td", { class: "num" }, fmt(part.score, 2)),
      el("td", { class: "num" }, fmt(pose.x, 1)),
      el("td", { class: "num" }, fmt(pose.y, 1)),
      el("td", { class: "num" }, fmt(pose.yaw, 1)),
      el("td", {}, part.role || "obstacle", flags)));
  });
  if (unitCell) unitCell.textContent = unit === "mm" ? "x, y in mm (robot frame), yaw in deg" : "x, y in px (image), yaw in deg";
  return unit;
}
