// The cycle log: the daemon's stored cycles (GET /api/log) and live log events.
import { el } from "./dom.js";

/** One line for a stored cycle record (id, start, outcome, steps). */
export function cycleLine(c) {
  const when = c.started_at ? new Date(typeof c.started_at === "number" ? c.started_at * 1000 : c.started_at).toLocaleTimeString() : "";
  const steps = (c.steps || []).map((s) => `${s.pick}→${s.place}${s.ok === false ? " ✗" : s.ok ? " ✓" : ""}`
    + (typeof s.placement_error_mm === "number" ? ` ${s.placement_error_mm.toFixed(2)} mm` : "")).join(", ");
  const outcome = c.outcome ?? (c.ok === undefined ? "" : c.ok ? "ok" : "failed");
  const dur = typeof c.duration_s === "number" ? ` ${c.duration_s.toFixed(2)} s` : "";
  return `#${c.id ?? c.cycle_id ?? "?"} ${when} ${outcome}${dur} ${steps}`.trim();
}

export class CycleLog {
  constructor(list, max = 200) { this.list = list; this.max = max; }

  setCycles(doc) {
    const cycles = Array.isArray(doc) ? doc : (doc && doc.cycles) || [];
    this.list.replaceChildren(...cycles.map((c) => el("li", { class: "cycle" }, cycleLine(c))));
  }

  /** A live event line (a state change, a fault, a finished step), newest first. */
  add(text, kind = "info") {
    this.list.prepend(el("li", { class: `live ${kind}` }, `${new Date().toLocaleTimeString()} ${text}`));
    while (this.list.children.length > this.max) this.list.lastChild.remove();
  }
}
