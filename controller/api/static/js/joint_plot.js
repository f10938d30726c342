// The joint curves of the plan (paper Fig. 18) on a <canvas>: q0, q1, q2 (deg) against
// time (s), the three steps tinted in their colours, the grip and release dwells as grey bands,
// and a cursor that follows the animation. The curves are drawn once per plan; the cursor
// is an element moved by a CSS transform, so an animation frame repaints nothing.
import { STEP_COLOURS, dwells, stepOfSamples } from "./trajectory.js";

export const JOINT_COLOURS = Object.freeze(["#d81b60", "#1e88e5", "#43a047", "#757575"]);

/** "Nice" tick values covering [lo, hi] (about n of them). */
export function ticks(lo, hi, n = 5) {
  const span = hi - lo || 1;
  const raw = span / n;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw) || 10 * mag;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9; v += step) out.push(Math.round(v / step) * step);
  return out;
}

export class JointPlot {
  constructor(canvas, cursor) {
    this.canvas = canvas;
    this.cursor = cursor;
    this.tr = null;
    this.cursorT = null;
    this.margin = { l: 46, r: 10, t: 10, b: 28 };
    this.ratio = window.devicePixelRatio || 1;
    new ResizeObserver(() => this.layout()).observe(canvas);
  }

  layout() {
    const ratio = window.devicePixelRatio || 1;
    const w = Math.max(200, Math.round(this.canvas.clientWidth * ratio));
    const h = Math.max(120, Math.round(this.canvas.clientHeight * ratio));
    if (this.canvas.width === w && this.canvas.height === h && this.drawn) return;
    this.canvas.width = w;
    this.canvas.height = h;
    this.ratio = ratio;
    this.drawCurves();
    this.drawCursor(this.cursorT);
  }

  /** @param tr samples(plan); @param plan the plan (its grip/release segments are hatched) */
  setTrajectory(tr, plan = null) {
    this.tr = tr;
    this.dwells = dwells(plan);
    this.drawCurves();
    this.drawCursor(null);
  }

  xOf(t) { return this.margin.l * this.ratio + ((t - this.t0) / (this.t1 - this.t0 || 1)) * this.plotW; }
  yOf(q) { return this.margin.t * this.ratio + (1 - (q - this.qLo) / (this.qHi - this.qLo || 1)) * this.plotH; }

  drawCurves() {
    const { width: w, height: h } = this.canvas;
    const r = this.ratio || 1;
    this.drawn = true;
    const ctx = this.canvas.getContext("2d");
    ctx.fillStyle = "#fff";
    ctx.fillRect(0, 0, w, h);
    this.plotW = w - (this.margin.l + this.margin.r) * r;
    this.plotH = h - (this.margin.t + this.margin.b) * r;
    const tr = this.tr;
    ctx.font = `${11 * r}px system-ui, sans-serif`;
    if (!tr) {
      ctx.fillStyle = "#888";
      ctx.fillText("no plan yet", w / 2 - 30 * r, h / 2);
      return;
    }
    this.t0 = tr.t[0];
    this.t1 = tr.t[tr.n - 1];
    let lo = Infinity;
    let hi = -Infinity;
    for (const row of tr.q) for (let j = 0; j < 3; j++) { lo = Math.min(lo, row[j]); hi = Math.max(hi, row[j]); }
    const pad = Math.max(1, (hi - lo) * 0.08);
    this.qLo = lo - pad;
    this.qHi = hi + pad;
    // step tints and dwell hatching (grip held still = intermission)
    const steps = stepOfSamples(tr.grip);
    let start = 0;
    for (let i = 1; i <= tr.n; i++) {
      if (i === tr.n || steps[i] !== steps[start]) {
        ctx.fillStyle = STEP_COLOURS[steps[start]] + "1f";
        ctx.fillRect(this.xOf(tr.t[start]), this.margin.t * r, this.xOf(tr.t[i - 1]) - this.xOf(tr.t[start]), this.plotH);
        start = i;
      }
    }
    // the grip and release intermissions (Fig. 18): grey bands
    ctx.fillStyle = "rgba(60,60,60,0.16)";
    for (const d of this.dwells || []) {
      ctx.fillRect(this.xOf(d.t0), this.margin.t * r, Math.max(2 * r, this.xOf(d.t1) - this.xOf(d.t0)), this.plotH);
    }
    // axes and ticks
    ctx.strokeStyle = "#ccc";
    ctx.fillStyle = "#555";
    ctx.lineWidth = 1;
    for (const v of ticks(this.qLo, this.qHi)) {
      const y = this.yOf(v);
      ctx.beginPath(); ctx.moveTo(this.margin.l * r, y); ctx.lineTo(w - this.margin.r * r, y); ctx.stroke();
      ctx.fillText(`${v}°`, 4 * r, y + 4 * r);
    }
    for (const v of ticks(this.t0, this.t1, 8)) {
      const x = this.xOf(v);
      ctx.fillText(`${v.toFixed(v % 1 ? 1 : 0)}`, x - 6 * r, h - 12 * r);
    }
    ctx.fillText("t (s)", w - 34 * r, h - 2 * r);
    // the curves
    const stride = Math.max(1, Math.floor(tr.n / (this.plotW * 2)));
    ctx.lineWidth = 1.8 * r;
    for (let j = 0; j < 3; j++) {
      ctx.strokeStyle = JOINT_COLOURS[j];
      ctx.beginPath();
      for (let i = 0; i < tr.n; i += stride) {
        const x = this.xOf(tr.t[i]);
        const y = this.yOf(tr.q[i][j]);
        if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
      }
      ctx.stroke();
      ctx.fillStyle = JOINT_COLOURS[j];
      ctx.fillText(`q${j}`, this.margin.l * r + 8 * r + j * 34 * r, (this.margin.t + 14) * r);
    }
  }

  /** Move the cursor to time t (s); null hides it. */
  drawCursor(t) {
    this.cursorT = t;
    if (!this.cursor) return;
    if (t === null || !this.tr) { this.cursor.hidden = true; return; }
    const r = this.ratio || 1;
    if (this.cursor.hidden) this.cursor.hidden = false;
    const height = `${this.plotH / r}px`;
    if (this.cursor.style.height !== height) { // per plot layout; per frame only the transform (no layout)
      this.cursor.style.top = `${this.margin.t}px`;
      this.cursor.style.height = height;
    }
    this.cursor.style.transform = `translateX(${(this.xOf(t) / r - 1).toFixed(1)}px)`;
  }

}
