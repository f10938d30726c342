// The live camera image with the last acquisition drawn on it (paper Fig. 16): targets
// labelled with name, centroid and angle; obstacles with their cylinders' circles; regions
// that match no library part marked as unknown. Image frame: x right, y down (px); a
// positive angle turns counter-clockwise on screen.

export const COLOURS = Object.freeze({ target: "#12b24a", obstacle: "#ff9800", unknown: "#e53935" });

/** What a region of the acquisition is for the overlay: "target", "obstacle" or "unknown". */
export function partKind(part) {
  if (part.label === null || part.label === undefined) return "unknown";
  return part.role === "target" ? "target" : "obstacle";
}

/** The one-line label drawn beside a target: name, centroid (px) and angle (deg). */
export function targetLabel(part) {
  const [u, v] = part.centroid_px;
  const flip = part.flipped ? " flipped" : "";
  return `${part.label} (${u.toFixed(1)}, ${v.toFixed(1)}) ${part.angle_deg.toFixed(1)}°${flip}`;
}

function circle(ctx, u, v, r) {
  ctx.beginPath();
  ctx.arc(u, v, r, 0, 2 * Math.PI);
  ctx.stroke();
}

/**
 * A label on a dark box, kept inside the image and off the labels already `placed`
 * (a list of [x, y, w, h] boxes it adds to): moved down in steps until it is free.
 */
function tag(ctx, text, u, v, colour, placed = []) {
  ctx.font = "bold 13px system-ui, sans-serif";
  const w = ctx.measureText(text).width + 8;
  const x = Math.max(0, Math.min(u, ctx.canvas.width - w));
  let y = Math.max(16, v);
  const hits = (yy) => placed.some(([px, py, pw, ph]) => x < px + pw && px < x + w && yy - 15 < py + ph && py < yy + 3);
  for (let k = 0; k < 12 && hits(y); k++) y += 19;
  placed.push([x, y - 15, w, 18]);
  ctx.fillStyle = "rgba(0,0,0,0.65)";
  ctx.fillRect(x, y - 15, w, 18);
  ctx.fillStyle = colour;
  ctx.fillText(text, x + 4, y - 2);
}

/** Draw one acquisition region onto a 2D context in image pixels (`placed`: label boxes so far). */
export function drawPart(ctx, part, placed = []) {
  const kind = partKind(part);
  const colour = COLOURS[kind];
  const [u, v] = part.centroid_px;
  const r = part.radius_px || 10;
  ctx.lineWidth = 2;
  ctx.strokeStyle = colour;
  if (kind === "unknown") {
    ctx.setLineDash([6, 4]);
    circle(ctx, u, v, r);
    ctx.setLineDash([]);
    ctx.beginPath();
    ctx.moveTo(u - 8, v - 8); ctx.lineTo(u + 8, v + 8);
    ctx.moveTo(u + 8, v - 8); ctx.lineTo(u - 8, v + 8);
    ctx.stroke();
    tag(ctx, "unknown", u + r * 0.7, v - r * 0.7, colour, placed);
    return;
  }
  if (kind === "obstacle") {
    ctx.setLineDash([]);
    circle(ctx, u, v, r);
    ctx.globalAlpha = 0.18;
    ctx.fillStyle = colour;
    ctx.fill();
    ctx.globalAlpha = 1;
    tag(ctx, `${part.label} (obstacle)`, u + r * 0.7, v - r * 0.7, colour, placed);
    return;
  }
  // target: centroid cross, the part frame's x axis at angle_deg, its label
  const a = (part.angle_deg * Math.PI) / 180;
  ctx.beginPath();
  ctx.moveTo(u - 7, v); ctx.lineTo(u + 7, v);
  ctx.moveTo(u, v - 7); ctx.lineTo(u, v + 7);
  ctx.stroke();
  circle(ctx, u, v, r);
  const tipU = u + r * Math.cos(a);
  const tipV = v - r * Math.sin(a);
  ctx.lineWidth = 3;
  ctx.beginPath();
  ctx.moveTo(u, v); ctx.lineTo(tipU, tipV);
  ctx.stroke();
  ctx.beginPath();
  ctx.arc(tipU, tipV, 4, 0, 2 * Math.PI);
  ctx.fillStyle = colour;
  ctx.fill();
  tag(ctx, targetLabel(part), u + r * 0.7, v - r * 0.7, colour, placed);
}

/** What the camera panel can show: a step's acquisition, the verify capture, or the live frame. */
export const VIEWS = Object.freeze(["acquire", "verify", "live"]);

/** The badge text naming the frame on screen and the acquisition drawn on it. */
export function snapshotLabel(kind, snap) {
  const captured = snap && snap.acq && snap.acq.frame && snap.acq.frame.captured_at;
  const time = captured ? new Date(captured * 1000).toLocaleTimeString() : snap && snap.at ? new Date(snap.at).toLocaleTimeString() : "";
  const frame = snap && snap.sequence !== null && snap.sequence !== undefined ? ` · frame #${snap.sequence}` : "";
  const st = snap && snap.step;
  const where = st ? `cycle #${st.cycle} step ${st.index}/${st.of} (${st.pick} → ${st.place})` : "";
  if (kind === "live") return `LIVE frame ${time} · no overlay (the acquisitions belong to their own frames)`;
  if (!snap || !snap.acq) return kind === "verify" ? "no verify capture yet" : "no acquisition yet";
  if (kind === "verify") return `VERIFY capture after ${where || "the last step"} · ${time}${frame}`;
  if (snap.origin === "last") {
    return `LAST acquisition of the daemon (made before this page opened) · ${frame ? `its frame #${snap.sequence}` : "latest frame"} ${time}`;
  }
  return `ACQUISITION for ${where || "the last step"} · ${time}${frame}`
    + (snap.late ? " · frame fetched after the step moved on: it may be a later capture" : "");
}

/**
 * Image px of a click on an element showing a w x h image with `object-fit: contain`
 * (letterboxed); null outside the image. rect: the element's bounding box (CSS px).
 */
export function imagePoint(rect, w, h, clientX, clientY) {
  const scale = Math.min(rect.width / w, rect.height / h);
  const x0 = rect.left + (rect.width - w * scale) / 2;
  const y0 = rect.top + (rect.height - h * scale) / 2;
  // image frame: origin at the centre of the top-left pixel
  const u = (clientX - x0) / scale - 0.5;
  const v = (clientY - y0) / scale - 0.5;
  return u < -0.5 || v < -0.5 || u > w - 0.5 || v > h - 0.5 ? null : [u, v];
}

/**
 * The camera panel: an <img> for the frame, a <canvas> on top with the acquisition made from
 * that frame, and a second canvas with the calibration marks. It keeps a snapshot (the
 * acquisition and the PNG of its frame) of the last step acquisition and the last verify
 * capture, so the overlay is always drawn on the frame it was made from, and says which.
 */
export class CameraView {
  constructor({ img, overlay, marks, caption, badge, frameNote }) {
    this.img = img;
    this.canvas = overlay;
    this.marks = marks;
    this.caption = caption;
    this.badge = badge;
    this.frameNote = frameNote;
    this.view = "acquire";
    this.snaps = { acquire: null, verify: null }; // {acq, frame (object URL), sequence, step, at, origin, late}
    this.live = null; // {url, at}
    this.loading = false;
    this.markList = [];
    this.onPick = null; // (u_px, v_px) => void, set while the calibration panel picks a point
    marks.addEventListener("click", (ev) => this.click(ev)); // the top layer
  }

  /** The acquisition on screen (the step's one while the live frame is shown). */
  get acquisition() {
    const snap = this.snaps[this.view] || (this.view === "live" ? this.snaps.acquire : null);
    return snap ? snap.acq : null;
  }

  size() {
    const acq = this.acquisition;
    return acq?.size_px || [this.img.naturalWidth || 500, this.img.naturalHeight || 500];
  }

  /** Keep an acquisition and (a Blob of) the frame it was made from (capture `sequence`, null when
   * the daemon does not say); kind "acquire" | "verify". */
  setSnapshot(kind, { acq, frame, sequence = null, step = null, origin = "event", late = false }) {
    const old = this.snaps[kind];
    if (old && old.frame) URL.revokeObjectURL(old.frame);
    this.snaps[kind] = acq ? { acq, frame: frame ? URL.createObjectURL(frame) : null, sequence: frame ? sequence : null,
      step, at: Date.now(), origin, late } : null;
    if (kind === this.view || (kind === "acquire" && this.view === "live")) this.show(this.view);
  }

  /** Show "acquire", "verify" or "live". */
  show(view) {
    this.view = view;
    const url = view === "live" ? this.live?.url : this.snaps[view]?.frame;
    if (url && this.img.src !== url) this.swapImage(url); // redraws once decoded
    else {
      if (!url && view !== "live") { // a snapshot without its frame: no other frame under it
        this.img.hidden = true;
        this.img.dataset.sequence = "";
      }
      this.redraw();
    }
  }

  /** Decode off the main thread, then show: the <img> never shows a half-decoded frame. */
  swapImage(url) {
    const next = new Image();
    next.src = url;
    next.decode().then(() => {
      if ((this.view === "live" ? this.live?.url : this.snaps[this.view]?.frame) !== url) return;
      this.img.src = url; // decoded already: the swap costs no decode on the main thread
      this.img.hidden = false;
      this.img.dataset.sequence = this.view === "live" ? "" : String(this.snaps[this.view].sequence ?? "");
      this.redraw();
    }).catch(() => {});
  }

  /** Fetch a live frame off-screen (no flicker; the last frame stays on error). */
  showFrame(url) {
    if (this.loading) return;
    this.loading = true;
    const next = new Image();
    next.src = url;
    next.decode().then(() => {
      this.loading = false;
      this.live = { url, at: Date.now() };
      if (this.view === "live") {
        this.img.src = url;
        this.img.hidden = false;
        this.img.dataset.sequence = "";
        this.redraw();
      }
      this.frameNote.textContent = `live frame of ${new Date().toLocaleTimeString()}`;
    }).catch(() => {
      this.loading = false;
      this.frameNote.textContent = "no camera frame now (the camera works while the drives are powered)";
    });
  }

  click(ev) {
    if (!this.onPick) return;
    const [w, h] = this.size();
    const p = imagePoint(this.marks.getBoundingClientRect(), w, h, ev.clientX, ev.clientY);
    if (p) this.onPick(p[0], p[1]);
  }

  /** Calibration marks: [{u, v, label, pending}] in image px. */
  setMarks(list) {
    this.markList = list;
    this.drawMarks();
  }

  drawMarks() {
    const [w, h] = this.size();
    const c = this.marks;
    if (c.width !== w) c.width = w;
    if (c.height !== h) c.height = h;
    const ctx = c.getContext("2d");
    ctx.clearRect(0, 0, w, h);
    for (const m of this.markList) {
      ctx.strokeStyle = m.pending ? "#ffeb3b" : "#00e5ff";
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(m.u - 10, m.v); ctx.lineTo(m.u + 10, m.v);
      ctx.moveTo(m.u, m.v - 10); ctx.lineTo(m.u, m.v + 10);
      ctx.stroke();
      ctx.beginPath();
      ctx.arc(m.u, m.v, 6, 0, 2 * Math.PI);
      ctx.stroke();
      tag(ctx, m.label, m.u + 8, m.v - 8, ctx.strokeStyle);
    }
    c.dataset.marks = String(this.markList.length);
  }

  redraw() {
    const acq = this.view === "live" ? null : this.acquisition;
    const snap = this.snaps[this.view];
    const [w, h] = this.size();
    if (this.canvas.width !== w) this.canvas.width = w;
    if (this.canvas.height !== h) this.canvas.height = h;
    const ctx = this.canvas.getContext("2d");
    ctx.clearRect(0, 0, w, h);
    const label = snapshotLabel(this.view, this.view === "live" ? this.live : snap);
    if (this.badge.textContent !== label) this.badge.textContent = label;
    this.badge.dataset.view = this.view;
    this.canvas.dataset.view = this.view;
    this.drawMarks();
    const shown = this.acquisition;
    if (!shown) { this.caption.textContent = "no acquisition yet"; this.canvas.dataset.parts = "0"; return; }
    const n = (k) => shown.parts.filter((p) => partKind(p) === k).length;
    this.caption.textContent = `${shown.image ?? "frame"} · ${shown.method}/${shown.pose} · ${shown.elapsed_ms?.toFixed?.(1) ?? "?"} ms · `
      + `${n("target")} targets, ${n("obstacle")} obstacles, ${n("unknown")} unknown`;
    if (!acq) { this.canvas.dataset.parts = "0"; return; }
    const placed = [];
    // targets first: their labels get the places nearest their parts
    for (const part of [...acq.parts].sort((a, b) => (partKind(a) === "target" ? 0 : 1) - (partKind(b) === "target" ? 0 : 1))) {
      drawPart(ctx, part, placed);
    }
    this.canvas.dataset.parts = String(acq.parts.length);
  }
}
