// Jog and teach: joint or Cartesian steps, or hold-to-run (the jog runs while the button is
// held and stops when the page stops renewing it), at most the reduced speed of 250 mm/s
// at the TCP (ISO 10218); teach stores the current pose under a name.
import { el, setUsable } from "./dom.js";
import { clampJogSpeed } from "./controls.js";

export const CARTESIAN_AXES = Object.freeze(["x", "y", "z", "yaw"]);
export const JOINT_AXES = Object.freeze([0, 1, 2, 3]);

export class JogPanel {
  /** @param {{api, log: (text, kind) => void, error: (err) => void}} deps */
  constructor(root, deps) {
    this.root = root;
    this.api = deps.api;
    this.log = deps.log;
    this.error = deps.error;
    this.mode = "cartesian";
    this.limit = 250;
    this.hold = null; // {jogId, timer} while a hold-to-run jog runs
    this.build();
  }

  build() {
    const q = (sel) => this.root.querySelector(sel);
    this.speed = q("#jog-speed");
    this.speedOut = q("#jog-speed-out");
    this.step = q("#jog-step");
    this.holdMode = q("#jog-hold");
    this.buttons = q("#jog-buttons");
    this.reasonLine = q("#jog-reason");
    this.speed.addEventListener("input", () => this.showSpeed());
    for (const r of this.root.querySelectorAll('input[name="jog-mode"]')) {
      r.addEventListener("change", () => { this.mode = r.value; this.renderButtons(); });
    }
    this.renderButtons();
    this.showSpeed();
    window.addEventListener("blur", () => this.release());
  }

  /** The TCP speed limit from the daemon (never above 250 mm/s). */
  setLimit(limit) {
    this.limit = Math.min(250, limit || 250);
    this.speed.max = String(this.limit);
    if (Number(this.speed.value) > this.limit) this.speed.value = String(this.limit);
    this.showSpeed();
  }

  showSpeed() {
    this.speedOut.textContent = `${clampJogSpeed(this.speed.value, this.limit)} mm/s (limit ${this.limit} mm/s)`;
  }

  renderButtons() {
    const axes = this.mode === "joint" ? JOINT_AXES : CARTESIAN_AXES;
    const unit = (a) => (this.mode === "joint" || a === "yaw" ? "°" : " mm");
    const name = (a) => (this.mode === "joint" ? `q${a}` : a);
    this.buttons.replaceChildren(...axes.map((a) => el("div", { class: "jog-axis" },
      el("span", { class: "axis-name" }, name(a)),
      [-1, 1].map((sign) => {
        const b = el("button", { type: "button", class: "jog", dataset: { axis: String(a), sign: String(sign) },
          title: `${sign < 0 ? "−" : "+"}${name(a)} (${unit(a).trim()})` }, sign < 0 ? "−" : "+");
        // the pointer is captured while held, so a layout shift under it does not end the jog;
        // releasing it (or losing the capture) does
        b.addEventListener("pointerdown", (ev) => {
          ev.preventDefault();
          try { b.setPointerCapture(ev.pointerId); } catch { /* a synthetic event has no pointer to capture */ }
          this.press(a, sign);
        });
        for (const e of ["pointerup", "pointercancel", "lostpointercapture"]) b.addEventListener(e, () => this.release());
        return b;
      }))));
    this.applyReason(this.reason ?? null);
  }

  applyReason(reason) {
    this.reason = reason;
    for (const b of this.buttons.querySelectorAll("button.jog")) setUsable(b, reason);
    this.reasonLine.textContent = reason ? `Jog: ${reason}` : "";
    if (reason) this.release();
  }

  async press(axis, sign) {
    if (this.reason) return;
    const speed = clampJogSpeed(this.speed.value, this.limit);
    if (speed === null) { this.error(new Error("jog speed: give a positive number of mm/s")); return; }
    const ax = this.mode === "joint" ? Number(axis) : axis;
    try {
      if (this.holdMode.checked) {
        // joint hold-to-run velocity in deg/s is kept small; the daemon caps the TCP speed
        const velocity = sign * (this.mode === "joint" || axis === "yaw" ? Math.min(speed, 30) : speed);
        const lease = await this.api.jogVelocity({ mode: this.mode, axis: ax, velocity });
        this.stopHold();
        const period = Math.max(50, (lease.lease_s || 0.3) * 1000 / 3);
        this.hold = { jogId: lease.jog_id, timer: setInterval(() => this.renew(), period) };
        this.log(`jog ${this.mode} ${axis} at ${velocity} (hold to run)`);
      } else {
        const delta = sign * Math.abs(Number(this.step.value));
        if (!Number.isFinite(delta) || delta === 0) throw new Error("jog step: give a non-zero number");
        const lease = await this.api.jog({ mode: this.mode, axis: ax, delta, speed });
        // a step is hold-to-run too: the page renews it while it runs (until the daemon says it ended)
        this.stopHold();
        const period = Math.max(50, (lease.lease_s || 0.3) * 1000 / 3);
        const until = Date.now() + 1000 * ((lease.result && lease.result.duration_s) || 0) + 1000;
        this.hold = { jogId: lease.jog_id, step: true, until, timer: setInterval(() => this.renew(), period) };
        this.log(`jog ${this.mode} ${axis} by ${delta}`);
      }
    } catch (err) {
      this.error(err);
    }
  }

  async renew() {
    if (!this.hold) return;
    const step = this.hold.step;
    if (step && Date.now() > this.hold.until) { this.stopHold(); return; }
    try { await this.api.jogRenew(this.hold.jogId); } catch (err) {
      this.stopHold();
      if (!step) this.error(err); // a finished step's lease is gone: not an error
    }
  }

  stopHold() {
    if (!this.hold) return false;
    clearInterval(this.hold.timer);
    this.hold = null;
    return true;
  }

  release() {
    if (this.hold && this.hold.step) return; // a step runs to its end while the page renews it
    if (this.stopHold()) this.api.jogStop().catch(() => {}); // it stops by itself anyway when not renewed
  }
}
