// The operator page: wires the daemon's API and live events to the panels.
import { Api } from "./api.js";
import { CalibrationPanel } from "./calibration_panel.js";
import { CameraView } from "./camera_view.js";
import { ControlLock } from "./control_lock.js";
import { BeltView } from "./belt_view.js";
import { availability } from "./controls.js";
import { CycleLog } from "./cycle_log.js";
import { $, el, fmt, setUsable } from "./dom.js";
import { JogPanel } from "./jog_panel.js";
import { JointPlot } from "./joint_plot.js";
import { forward, geometryFrom } from "./kinematics.js";
import { LibraryPanel } from "./library_panel.js";
import { LINK, LiveLink } from "./live.js";
import { renderPartsTable } from "./parts_table.js";
import { Playback } from "./playback.js";
import { PointsPanel } from "./points_panel.js";
import { StatusPanel } from "./status_panel.js";
import { planScene, samples } from "./trajectory.js";

const api = new Api("");
const gui = { status: null, seen: new Set(), role: null, info: null, acquisition: null, plan: null, tr: null, errors: [] };
window.__gui = gui; // read by the browser tests and bench/gui.py

const BUTTONS = { power_on: "#btn-power", power_off: "#btn-power-off", start: "#btn-start", pause: "#btn-pause", resume: "#btn-resume",
  stop: "#btn-stop", reset: "#btn-reset", take_lock: "#btn-lock", teach: "#btn-teach" };
const LABELS = { power_on: "Power on", power_off: "Power off", start: "Start", pause: "Pause", resume: "Resume", stop: "Stop",
  reset: "Reset", take_lock: "Take control", teach: "Teach", jog: "Jog", goto: "Go to" };

// ------------------------------------------------------------------ messages
function banner(text, kind = "error") {
  const b = $("#banner");
  b.hidden = !text;
  b.textContent = text || "";
  b.dataset.kind = kind;
}

let toastTimer = null;
function toast(text, kind = "info") {
  const t = $("#toast");
  t.textContent = text;
  t.dataset.kind = kind;
  t.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => { t.hidden = true; }, kind === "error" ? 6000 : 2500);
}

function showError(err) {
  const text = err && err.message ? err.message : String(err);
  gui.errors.push(text);
  toast(text, "error");
  log.add(text, "error");
}

// ------------------------------------------------------------------ panels
const statusPanel = new StatusPanel();
const camera = new CameraView({ img: $("#camera-img"), overlay: $("#camera-overlay"), marks: $("#camera-marks"),
  caption: $("#camera-caption"), badge: $("#camera-badge"), frameNote: $("#camera-frame-note") });
gui.camera = camera;
/** States in which the camera is active (the backend is powered). */
const CAMERA_OFF = new Set(["DISABLED", "HOMING", "FAULT", "ESTOP"]);
let liveFrameAt = 0;
// the camera panel scrolled out of sight fetches and decodes no live frames
let cameraInSight = true;
new IntersectionObserver((entries) => { cameraInSight = entries[entries.length - 1].isIntersecting; })
  .observe($("#camera"));
gui.cameraInSight = () => cameraInSight;
setInterval(() => { // live frames only when shown: once a second, every 3 s while the animation plays
  const st = gui.status && gui.status.state;
  const now = performance.now();
  if (camera.view === "live" && cameraInSight && link.link === LINK.LIVE && st && !CAMERA_OFF.has(st) && !document.hidden
      && now - liveFrameAt >= (playback.playing ? 2950 : 950)) {
    liveFrameAt = now;
    camera.showFrame(api.cameraUrl(Date.now()));
  }
}, 250);
for (const r of document.querySelectorAll('input[name="camera-view"]')) {
  r.addEventListener("change", () => { camera.show(r.value); liveFrameAt = 0; showParts(); });
}
const log = new CycleLog($("#cycle-log"));
const library = new LibraryPanel($("#library"), api);
const points = new PointsPanel($("#points-body"), {
  goto: (name) => act(() => api.goto(name), `go to ${name}`),
  remove: (name) => act(() => api.deletePoint(name).then(loadPoints), `delete ${name}`),
});
const jog = new JogPanel($("#jog-panel"), { api, log: (t) => log.add(t), error: showError });
gui.jog = jog;
const calib = new CalibrationPanel($("#calib-panel"), { api, camera, status: () => gui.status,
  log: (t, kind) => log.add(t, kind) });
gui.calib = calib;
const plot = new JointPlot($("#joint-plot"), $("#joint-cursor"));
const belt = new BeltView($("#belt-view"), $("#belt-caption"));
gui.belt = belt;
let scene = null;
let geom = geometryFrom(null);

/** The 3D view, or a plain note when this browser has no WebGL (the rest works without it). */
async function initScene() {
  const box = $("#view3d");
  box.replaceChildren();
  try {
    const mod = await import("./scene3d.js");
    if (!mod.webglAvailable()) throw new Error("WebGL is not available in this browser");
    scene = new mod.Scene3D(box, geom);
    gui.scene = scene;
    if (gui.tr) scene.setPlan(gui.tr, planScene(gui.plan));
  } catch (err) {
    scene = null;
    box.replaceChildren(Object.assign(document.createElement("p"), { className: "nogl",
      textContent: `3D view unavailable: ${err.message}. The joint curves below still show the plan.` }));
  }
}

const playback = new Playback((i, t) => {
  const tr = gui.tr;
  if (!tr) return;
  if (scene) scene.setJoints(tr.q[i], tr.grip[i]);
  plot.drawCursor(t);
  const now = performance.now();
  if (!playback.playing || !(now - (gui.textAt || 0) < 100)) { // the time readout at 10 Hz: text repaints cost frames
    gui.textAt = now;
    $("#play-time").textContent = `${(t - tr.t[0]).toFixed(2)} / ${playback.duration.toFixed(2)} s`;
    $("#scrub").value = String(Math.round(((t - tr.t[0]) / (playback.duration || 1)) * 1000));
  }
});
gui.playback = playback;

// ------------------------------------------------------------------ data
/**
 * An acquisition with the frame it was made from: ``kind`` "acquire" (a step's acquisition),
 * "verify" (the capture after the step) or null (on page load: the acquisition says which);
 * ``sequence`` the frame's capture sequence from the event (null: the daemon's last one).
 * The daemon keeps the frames of its last acquisitions (GET /api/frames/{sequence}.png), so the
 * overlay is drawn on the acquisition's own frame, never on a later capture.
 */
const STEP_MOVING = new Set(["ACQUIRE", "PLAN", "EXECUTE", "GRIP", "RELEASE", "PAUSED"]);
async function loadAcquisition(kind = null, sequence = null, origin = kind ? "event" : "last", cycle = null) {
  // the event's own cycle: the status that says so can come after the event (seen under load)
  const c = cycle || (gui.status && gui.status.cycle);
  const step = c ? { cycle: c.id, index: c.step_index + 1, of: c.steps, pick: c.pick, place: c.place } : null;
  const framed = sequence === null ? null : api.acquisitionFrame(sequence); // both at once
  const acq = await optional(api.acquisition(sequence));
  const seq = acq && acq.frame ? acq.frame.sequence : null;
  if (seq !== null && seq !== undefined) {
    const frame = await (seq === sequence ? framed : api.acquisitionFrame(seq));
    camera.setSnapshot(kind || acq.frame.for || "acquire", { acq, frame, sequence: seq,
      step: origin === "event" ? step : null, origin });
  } else if (sequence === null || acq) {
    // a daemon that keeps no acquisition frames: its latest frame, fetched at once (it moves on with the cycle)
    const latest = await api.cameraFrame();
    const late = kind === "acquire" && !STEP_MOVING.has(gui.status && gui.status.state);
    camera.setSnapshot(kind || "acquire", { acq, frame: acq ? latest : null, step, origin, late });
  }
  showParts();
}

/** On load: the newest kept step acquisition and verify capture, each on its own frame. */
async function loadKeptAcquisitions() {
  const doc = await optional(api.frames());
  if (!doc || !doc.frames.length) return loadAcquisition(); // none yet, or a daemon that keeps no frames
  const newest = {};
  for (const f of doc.frames) if (!(f.for in newest)) newest[f.for] = f.sequence; // newest first
  await Promise.all(Object.entries(newest).map(([kind, seq]) => loadAcquisition(kind, seq, "last")));
}

/** The parts table and gui.acquisition follow the acquisition on screen. */
function showParts() {
  gui.acquisition = camera.acquisition;
  renderPartsTable($("#parts-body"), $("#parts-unit"), gui.acquisition);
}

/** The verify result of the newest cycle as one line under the camera. */
function showVerify(cycles) {
  const c = Array.isArray(cycles) ? cycles[0] : cycles && (cycles.cycles || [])[0];
  const box = $("#camera-verify");
  if (!c || !c.steps || !c.steps.length) { box.hidden = true; return; }
  box.hidden = false;
  box.textContent = `verify, cycle #${c.id}: ` + c.steps.map((s, i) => {
    const mm = s.vision_error_mm ?? s.placement_error_mm;
    const deg = s.vision_error_deg ?? s.placement_error_deg;
    const err = typeof mm === "number" ? ` ${mm.toFixed(2)} mm, ${fmt(deg, 2)}°` : "";
    return `step ${i + 1} ${s.pick} → ${s.place} ${s.ok ? "placed" : "NOT placed"}${err}`;
  }).join("; ") + (c.outcome && c.outcome !== "done" ? ` (${c.outcome})` : "");
}

async function loadPlan() {
  gui.plan = await optional(api.plan());
  gui.tr = samples(gui.plan);
  plot.setTrajectory(gui.tr, gui.plan);
  playback.setTrajectory(gui.tr);
  if (scene) scene.setPlan(gui.tr, planScene(gui.plan));
  const p = gui.plan;
  $("#plan-caption").textContent = !gui.tr ? "no plan yet"
    : `${gui.tr.n} samples, ${(p.duration_s ?? playback.duration).toFixed(2)} s, planned in ${p.plan_ms?.toFixed?.(1) ?? "?"} ms`
      + (p.collision_free === false ? " — NOT collision-free" : p.collision_free ? ", collision-free" : "");
  gui.planLoadedAt = performance.now();
}

/** A document the daemon may not serve (404: null, shown as "not available"). */
async function optional(promise) {
  try {
    return await promise;
  } catch (err) {
    if (err.status === 404) return null;
    throw err;
  }
}

async function loadPoints() { points.render(await api.points()); }
async function loadCycles() {
  const doc = await optional(api.cycles(20));
  if (doc) { log.setCycles(doc); showVerify(doc); }
}
async function loadLibrary() {
  const doc = await optional(api.library());
  library.setLibrary(doc, doc ? null : "this daemon does not serve the part library (GET /api/library): "
    + "Start runs the configured assembly tasks");
}

/** Everything that is not pushed live; on start, after a restart and after a lost connection. */
async function loadAll() {
  const tasks = [
    api.whoami().then((w) => { gui.role = w.role; }),
    api.info().then((info) => {
      gui.info = info;
      if (info.jog_speed_max) jog.setLimit(info.jog_speed_max);
      if (info.robot) geom = geometryFrom(info.robot);
    }),
    loadLibrary(), loadPoints(), loadCycles(), loadKeptAcquisitions(), loadPlan(), calib.load(),
  ];
  const results = await Promise.allSettled(tasks);
  for (const r of results) if (r.status === "rejected" && !r.reason?.sessionExpired && r.reason?.status !== 0) showError(r.reason);
  refreshControls();
}

// ------------------------------------------------------------------ controls
const control = new ControlLock(api, (err) => {
  if (!err.unreachable) showError(new Error(`lost the control lock: ${err.message}`));
  refreshControls();
});
function haveLock() { return control.held; }

let shownControls = "";
function refreshControls() {
  const live = link.link === LINK.LIVE;
  const reasons = availability(gui.status, { live, role: gui.role, haveLock: haveLock() });
  const step = library.step();
  const partial = (library.pick || library.place) && step.error;
  if (!reasons.start && partial) reasons.start = step.error;
  const lk = gui.status && gui.status.lock;
  const key = JSON.stringify([reasons, live, haveLock(), lk && lk.held, lk && lk.holder, gui.status && gui.status.state]);
  if (key === shownControls) return; // status arrives 20-50 times a second; the DOM changes rarely
  shownControls = key;
  for (const [control, sel] of Object.entries(BUTTONS)) setUsable($(sel), reasons[control]);
  jog.applyReason(reasons.jog);
  points.applyReasons({ goto: reasons.goto, teach: reasons.teach });
  calib.applyReason(reasons.calibrate, live);
  $("#teach-reason").textContent = reasons.teach ? `Teach: ${reasons.teach}` : "";
  const list = $("#reasons");
  list.replaceChildren(...["power_on", "start", "pause", "resume", "stop", "reset"].filter((c) => reasons[c])
    .map((c) => el("li", { dataset: { control: c } }, `${LABELS[c]}: ${reasons[c]}`)));
  $("#btn-unlock").hidden = !haveLock();
  $("#btn-lock").hidden = haveLock();
  $("#lock-text").textContent = haveLock() ? "you have control" : lk && lk.held ? `control: ${lk.holder}` : "control: free";
  $("#btn-estop").title = live ? "Emergency stop: quick-stops every axis now (always available)"
    : "No connection to the daemon: this button may not reach the cell — use the hardware e-stop";
  gui.reasons = reasons;
}

/** Run a command; show the daemon's reason when it refuses. */
async function act(fn, what) {
  try {
    await fn();
    log.add(what);
  } catch (err) {
    showError(err.status ? new Error(`${what}: ${err.message}`) : err);
  }
}

function startBody() {
  if (gui.status && gui.status.conveyor) return {}; // conveyor mode: the belt's [conveyor].pick, until stopped
  const step = library.step();
  if (step.error) return { cycles: 1, method: library.method }; // the configured tasks
  return { cycles: 1, method: step.method, steps: [{ pick: step.pick, place: step.place }] };
}

$("#btn-estop").addEventListener("click", () => act(() => api.estop(), "E-STOP"));
$("#btn-lock").addEventListener("click", () => act(() => control.take("gui").then(refreshControls), "took control"));
$("#btn-unlock").addEventListener("click", () => act(() => control.release().then(refreshControls), "released control"));
$("#btn-power").addEventListener("click", () => act(() => api.powerOn(), "power on"));
$("#btn-power-off").addEventListener("click", () => act(() => api.powerOff(), "power off"));
$("#btn-start").addEventListener("click", () => act(() => api.start(startBody()), "start"));
$("#btn-pause").addEventListener("click", () => act(() => api.pause(), "pause"));
$("#btn-resume").addEventListener("click", () => act(() => api.resume(), "resume"));
$("#btn-stop").addEventListener("click", () => act(() => api.stop(), "stop"));
$("#btn-reset").addEventListener("click", () => act(() => api.reset(), "reset"));
$("#btn-teach").addEventListener("click", () => {
  const input = $("#teach-name");
  const name = input.value.trim();
  if (!input.checkValidity() || !name) { showError(new Error("teach: a point name is letters, digits, _ . - (up to 64)")); return; }
  act(() => api.teach(name).then(loadPoints), `teach ${name}`);
});
library.onChange = refreshControls;

// animation controls
$("#btn-play").addEventListener("click", () => {
  if (playback.playing) playback.pause(); else playback.play();
  $("#btn-play").textContent = playback.playing ? "❚❚ Pause animation" : "▶ Animate";
});
$("#scrub").addEventListener("input", (ev) => {
  if (!gui.tr) return;
  playback.seek(gui.tr.t[0] + (Number(ev.target.value) / 1000) * playback.duration);
});
for (const b of document.querySelectorAll("[data-view]")) b.addEventListener("click", () => scene && scene.setView(b.dataset.view));
$("#play-speed").addEventListener("change", (ev) => { playback.speed = Number(ev.target.value); });

// ------------------------------------------------------------------ live link
const link = new LiveLink(api, {
  onStatus(status) {
    const before = gui.status;
    gui.status = status;
    gui.seen.add(status.state); // every state the page was told of (the tests wait on short ones)
    if (before && before.state !== status.state) log.add(`${before.state} → ${status.state}`);
    if (control.held && status.lock && !status.lock.held) control.forget();
    if (before && before.calibrated !== status.calibrated) calib.load().catch(showError); // e.g. `deltacell calibrate`
    if (gui.liveAt === undefined) gui.liveAt = performance.now(); // ms since navigation: bench/gui.py
    // 20-50 messages a second, several at once after a stall: the panels follow the latest
    // one, once per animation frame (and at least every 250 ms should frames stop)
    statusDirty = true;
    if (!statusTimer) statusTimer = setTimeout(applyStatus, 250);
  },
  onEvent(kind, data) {
    if (kind === "acquisition") {
      loadAcquisition(data && data.for === "verify" ? "verify" : "acquire", Number.isInteger(data && data.sequence) ? data.sequence : null,
        "event", (data && data.cycle) || null).catch(showError);
    }
    else if (kind === "plan") loadPlan().catch(showError);
    else if (kind === "cycle") loadCycles().catch(showError);
    else if (kind === "points") loadPoints().catch(showError);
    else if (kind === "log" && data) log.add(data.message, data.level);
    else if (kind === "fault" && data) log.add(`fault ${data.kind}: ${data.text}`, "error");
  },
  onLink(state, text) {
    $("#link").dataset.link = state;
    $("#link").textContent = state === LINK.LIVE ? "live" : state;
    if (state === LINK.LIVE) {
      gui.loginProblem = null;
      if (gui.linkWasDown) recovered();
    } else if (state !== LINK.CONNECTING) {
      gui.linkWasDown = true;
      banner(state === LINK.EXPIRED && gui.loginProblem ? gui.loginProblem : text);
    }
    refreshControls();
  },
  onRestart() {
    gui.restarted = true;
    control.forget(); // a new daemon run knows no old lock
    if (link.link === LINK.LIVE) recovered(); // noticed without a broken stream
  },
});
gui.link = link;

/** Back in touch with the daemon: say so, reload what is not pushed live. */
function recovered() {
  banner(gui.restarted ? "The daemon restarted; its state has been reloaded." : "Connection to the daemon restored.", "info");
  setTimeout(() => { if (link.link === LINK.LIVE) banner(null); }, 4000);
  gui.restarted = false;
  gui.linkWasDown = false;
  gui.recoveries = (gui.recoveries || 0) + 1;
  loadAll();
}

gui.link = link;

// ------------------------------------------------------------------ frames
let statusDirty = false;
let statusTimer = null;
let rateShownAt = 0;

/** Show the latest status on the panels, the 3D pose and the controls (DOM writes only here). */
function applyStatus() {
  clearTimeout(statusTimer);
  statusTimer = null;
  if (!statusDirty) return;
  statusDirty = false;
  const status = gui.status;
  const now = performance.now();
  if (now - rateShownAt > 500) rateShownAt = now; // the rate readout at 2 Hz: its text changes every message
  statusPanel.render(status, rateShownAt === now ? link.rateHz(now) : null);
  if (scene && !playback.playing && $("#follow-live").checked && status.joints_deg) {
    const pose = JSON.stringify([status.joints_deg, status.chuck && status.chuck.gripped]);
    if (pose !== gui.shownPose) {
      gui.shownPose = pose;
      scene.setJoints(status.joints_deg, status.chuck && status.chuck.gripped);
    }
  }
  if (status.conveyor) {
    $("#belt-panel").hidden = false;
    belt.render(status.conveyor, status.tcp);
    if (scene) scene.setBelt(status.conveyor);
  }
  refreshControls();
}

function frame(now) {
  const began = performance.now();
  applyStatus();
  const playing = playback.frame(now);
  if (playing && scene) gui.lastFrameAt = now;
  const drew = scene ? scene.renderIfNeeded(now) : false;
  if (playing) playback.frames.worked(performance.now() - began, drew);
  requestAnimationFrame(frame);
}

gui.fk = (q) => forward(geom, q);
gui.geometry = () => geom;

async function boot() {
  const params = new URLSearchParams(location.search);
  const code = params.get("code");
  if (code) {
    history.replaceState(null, "", location.pathname); // the code works once; keep it out of the history
    try {
      await api.login(code);
    } catch (err) {
      gui.loginProblem = err.unreachable ? null
        : `This login link is not valid (${err.message}): it works once and expires; run \`deltacell gui\` for a new one.`;
      if (gui.loginProblem) banner(gui.loginProblem);
    }
  }
  link.start(); // live state first; the 3D view (2 MB of three.js to parse) comes in parallel
  await Promise.all([loadAll(), initScene()]);
  requestAnimationFrame(frame);
  gui.ready = true;
}

boot();
