// The teach points: name, pose, and "go to" / "delete" per point.
import { el, fmt, setUsable } from "./dom.js";

/** The points as [{name, x, y, z, yaw_deg}] from either documented shape. */
export function pointList(doc) {
  const list = Array.isArray(doc) ? doc : (doc && doc.points) || [];
  return list.map((p) => {
    const pose = p.pose || p.tcp || p;
    return { name: p.name, x: pose.x, y: pose.y, z: pose.z, yaw_deg: pose.yaw_deg ?? pose.yaw };
  });
}

export class PointsPanel {
  constructor(tbody, handlers) {
    this.tbody = tbody;
    this.h = handlers; // {goto(name), remove(name)}
    this.reasons = { goto: "no connection to the daemon", teach: "no connection to the daemon" };
  }

  render(doc) {
    this.points = pointList(doc);
    this.tbody.replaceChildren();
    if (!this.points.length) {
      this.tbody.append(el("tr", {}, el("td", { colspan: 6, class: "muted" }, "no teach points yet")));
      return;
    }
    for (const p of this.points) {
      const go = el("button", { type: "button", class: "small goto", dataset: { point: p.name }, onclick: () => this.h.goto(p.name) }, "go to");
      const del = el("button", { type: "button", class: "small delete", dataset: { point: p.name }, onclick: () => this.h.remove(p.name) }, "delete");
      this.tbody.append(el("tr", { dataset: { point: p.name } }, el("td", {}, p.name),
        el("td", { class: "num" }, fmt(p.x)), el("td", { class: "num" }, fmt(p.y)), el("td", { class: "num" }, fmt(p.z)),
        el("td", { class: "num" }, fmt(p.yaw_deg)), el("td", {}, go, " ", del)));
    }
    this.applyReasons(this.reasons);
  }

  applyReasons(reasons) {
    this.reasons = reasons;
    for (const b of this.tbody.querySelectorAll("button.goto")) setUsable(b, reasons.goto);
    for (const b of this.tbody.querySelectorAll("button.delete")) setUsable(b, reasons.teach);
  }
}
