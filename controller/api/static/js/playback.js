// The animation of the delta robot running the planned motion (paper Fig. 19): one clock
// drives the 3D arms and the joint-plot cursor from the trajectory's samples, and records
// the time between animation frames (for bench/gui.py).
import { indexAt } from "./trajectory.js";

/** Frame intervals (ms) kept for the smoothness figures, with each frame's rAF time, the
 * page's own work in it (ms spent in the frame callback) and whether it drew the 3D view, so
 * bench/gui.py can tell a long frame the page caused from one the browser or the machine did,
 * and report the 3D view's own pace. */
export class FrameStats {
  constructor(size = 4000) { this.size = size; this.reset(); }
  tick(now) {
    if (this.last !== null) {
      this.intervals.push(now - this.last);
      this.at.push(now);
      if (this.intervals.length > this.size) {
        this.intervals.shift(); this.at.shift(); this.work.shift(); this.drew.shift();
      }
    }
    this.last = now;
  }
  /** The page's work (ms) in the frame last ticked, and whether it drew the 3D view. */
  worked(ms, drew = false) {
    if (this.at.length > this.work.length) { this.work.push(ms); this.drew.push(drew); }
  }
  reset() { this.intervals = []; this.at = []; this.work = []; this.drew = []; this.last = null; }
}

export class Playback {
  /**
   * @param {(i: number, t: number) => void} onSample  called with the sample index to show
   */
  constructor(onSample) {
    this.onSample = onSample;
    this.tr = null;
    this.t = 0;
    this.playing = false;
    this.speed = 1;
    this.loop = true;
    this.frames = new FrameStats();
    this.lastNow = null;
  }

  setTrajectory(tr) {
    this.tr = tr;
    this.t = tr ? tr.t[0] : 0;
    this.show();
  }

  get duration() { return this.tr ? this.tr.t[this.tr.n - 1] - this.tr.t[0] : 0; }

  play() { if (this.tr) { this.playing = true; this.lastNow = null; this.frames.last = null; } }
  pause() { this.playing = false; }
  seek(t) { if (this.tr) { this.t = Math.min(Math.max(t, this.tr.t[0]), this.tr.t[this.tr.n - 1]); this.show(); } }

  show() {
    if (!this.tr) return;
    this.index = indexAt(this.t, this.tr.t);
    this.onSample(this.index, this.t);
  }

  /** Advance by the wall time since the last frame (called from requestAnimationFrame). */
  frame(now) {
    if (!this.playing || !this.tr) return false;
    this.frames.tick(now);
    if (this.lastNow !== null) {
      this.t += ((now - this.lastNow) / 1000) * this.speed;
      const end = this.tr.t[this.tr.n - 1];
      if (this.t > end) {
        if (this.loop) this.t = this.tr.t[0] + ((this.t - end) % (this.duration || 1));
        else { this.t = end; this.playing = false; }
      }
    }
    this.lastNow = now;
    this.show();
    return true;
  }
}
