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

/** The camera panel: an <img> for the frame and a <canvas> of the same size on top. */
export class CameraView {
  constructor(img, canvas, caption, frameNote) {
    this.img = img;
    this.canvas = canvas;
    this.caption = caption;
    this.frameNote = frameNote;
    this.acquisition = null;
    this.loading = false;
    img.addEventListener("load", () => this.redraw());
  }

  /** Fetch a frame off-screen and show it once loaded (no flicker; the last frame stays on error). */
  showFrame(url) {
    if (this.loading) return;
    this.loading = true;
    const next = new Image();
    next.onload = () => {
      this.loading = false;
      this.img.src = next.src;
      this.img.hidden = false;
      this.frameNote.textContent = `frame of ${new Date().toLocaleTimeString()}`;
    };
    next.onerror = () => {
      this.loading = false;
      this.img.hidden = !this.img.naturalWidth;
      this.frameNote.textContent = "no camera frame now (the camera works while the drives are powered)";
    };
    next.src = url;
  }

  setAcquisition(acq) {
    this.acquisition = acq;
    this.redraw();
  }

  redraw() {
    const acq = this.acquisition;
    const [w, h] = acq?.size_px || [this.img.naturalWidth || 500, this.img.naturalHeight || 500];
    if (this.canvas.width !== w) this.canvas.width = w;
    if (this.canvas.height !== h) this.canvas.height = h;
    const ctx = this.canvas.getContext("2d");
    ctx.clearRect(0, 0, w, h);
    if (!acq) { this.caption.textContent = "no acquisition yet"; return; }
    const placed = [];
    // targets first: their labels get the places nearest their parts
    for (const part of [...acq.parts].sort((a, b) => (partKind(a) === "target" ? 0 : 1) - (partKind(b) === "target" ? 0 : 1))) {
      drawPart(ctx, part, placed);
    }
    const n = (k) => acq.parts.filter((p) => partKind(p) === k).length;
    this.caption.textContent = `${acq.image ?? "frame"} · ${acq.method}/${acq.pose} · ${acq.elapsed_ms?.toFixed?.(1) ?? "?"} ms · `
      + `${n("target")} targets, ${n("obstacle")} obstacles, ${n("unknown")} unknown`;
    this.canvas.dataset.parts = String(acq.parts.length);
  }
}
