"""One run of the whole simulated cell: build, calibrate, power on, N cycles, the report.

``run_sim(options, progress)`` is what ``deltacell run --sim`` and bench/cell.py
call. The report has DESIGN §3's keys — ok, cycles[steps[pick, place, ok,
placement_error_mm, placement_error_deg], duration_s], collisions, faults[kind,
injected_at_s, detected_at_s, stopped_at_s, reaction, state], world — plus
per-step timing (image_to_motion_ms, plan_ms) and the calibration used. Each
fault also has ``effective_at_s``, when it took effect (an armed vacuum_loss: when
the seal of the next gripped part broke, from the world's log; the others at
injection) and ``detect_latency_s`` = detected_at_s - effective_at_s. Times
are seconds since the run started (after the backend is up and the drives are
enabled). Placement errors are the world model's truth: A's centroid against
B's, A's yaw against B's folded by A's rotational symmetry, and A's bottom on
B's top.

Calibration: a config without [calibration] is calibrated first from nine
simulated teach points — table marks on a 3x3 grid, their image positions
from the simulated camera's true pose, the taught TCP positions with
``teach_noise_mm`` of noise — as an operator would with ``deltacell calibrate``.
"""
from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from controller.cycle import fold_yaw
from ground.errors import UserError


@dataclass(frozen=True)
class RunOptions:
    config_path: Path | None = None
    cycles: int = 1
    faults: tuple = ()  # sim_backend.sim_cell.FaultSpec
    plots_dir: Path | None = None
    method: str | None = None
    state_dir: Path | None = None
    timeout_s: float = 600.0
    teach_noise_mm: float = 0.2
    seed: int = 0
    eds: Path | None = None  # every axis's EDS (the emulated drives load it too; `run --sim --eds`)
    extra_listeners: tuple = field(default=())  # called with (Motion, scene) per plan


def sim_correspondences(config, noise_mm: float, seed: int = 0) -> list[tuple[float, float, float, float]]:
    """Nine (u_px, v_px, x_mm, y_mm): a 3x3 grid of table marks seen by the sim camera, taught
    with ``noise_mm`` of TCP placement noise."""
    from sim_backend.sim_camera import camera_view

    cam = config.camera
    view = camera_view(config.sim.camera, (cam.width_px, cam.height_px))
    half = 0.4 * min(cam.width_px, cam.height_px) * config.sim.camera.mm_per_px
    cx, cy = config.sim.camera.center_x, config.sim.camera.center_y
    marks = np.array([(cx + dx, cy + dy) for dx in (-half, 0, half) for dy in (-half, 0, half)])
    uv = view.to_px(marks)
    taught = marks + np.random.default_rng(seed).normal(0.0, noise_mm, marks.shape)
    return [(float(u), float(v), float(x), float(y)) for (u, v), (x, y) in zip(uv, taught)]


def world_placement(world_json: dict, geometry, pick: str, place: str) -> dict:
    """The world's measure of 'pick on place': {error_mm, error_deg, on_top_mm} (None if absent)."""
    parts = world_json["parts"]
    a_s = [p for p in parts if p["label"] == pick]
    b_s = [p for p in parts if p["label"] == place]
    if not a_s or not b_s:
        return {"error_mm": None, "error_deg": None, "on_top_mm": None}
    a, b = min(((a, b) for a in a_s for b in b_s),
               key=lambda ab: math.hypot(ab[0]["x"] - ab[1]["x"], ab[0]["y"] - ab[1]["y"]))
    k = geometry[pick].symmetry if pick in geometry else 1
    return {"error_mm": math.hypot(a["x"] - b["x"], a["y"] - b["y"]),
            "error_deg": abs(fold_yaw(a["yaw_deg"] - b["yaw_deg"], k)),
            "on_top_mm": abs(a["z"] - b["top_z"])}


def run_sim(opts: RunOptions, progress: Callable[[str], None] = print) -> dict:
    """Run the simulated cell per ``opts``; returns the report dict (see the module doc)."""
    from controller.cell import build_cell
    from ground.config import load_config
    from ground.store import Store
    from sim_backend.truth import JointTruth

    config = load_config(opts.config_path, sim=True)
    if opts.eds is not None:
        from drivers.cia402 import check_axes
        from drivers.interfaces import DriverConfigError

        config = config.with_eds(opts.eds)
        try:
            check_axes(config)
        except DriverConfigError as exc:
            raise UserError(f"--eds {opts.eds}: {exc}") from None
    if config.sim is None:
        raise UserError(f"{opts.config_path or 'config'}: run --sim needs a [sim] section")
    if not config.cell.tasks:
        raise UserError("cell.tasks: no assembly steps configured")
    store = Store.open(opts.state_dir)
    ctl = build_cell(config, store, sim=True, methods=(opts.method,) if opts.method else ())
    backend = ctl.backend
    sim = backend.sim
    snapshots: list[dict] = []
    original_prepare = backend.prepare_cycle

    def prepare(k: int) -> None:  # snapshot the finished cycle's world before laying the table anew
        snapshots.append(sim.world.to_json())
        if original_prepare is not None:
            original_prepare(k)

    backend.prepare_cycle = prepare
    plans: list[tuple] = []
    ctl.plan_listeners.append(lambda motion, scene: plans.append((motion, scene, ctl.status()["cycle"])))
    ctl.plan_listeners.extend(opts.extra_listeners)
    try:
        cal_info = None
        if not ctl.status()["calibrated"]:
            cal = ctl.calibrate(sim_correspondences(config, opts.teach_noise_mm, opts.seed))
            cal_info = {"source": "simulated teach points", "points": cal["points"],
                        "rms_residual_mm": cal["rms_residual_mm"], "yaw_offset_deg": cal["yaw_offset_deg"]}
            progress(f"calibrated from {cal['points']} simulated teach points: "
                     f"rms residual {cal['rms_residual_mm']:.3f} mm")
        ctl.power_on()
        progress(f"powered on: {len(config.axes)} axes enabled and homed; "
                 f"{len(config.cell.tasks)} steps x {opts.cycles} cycles")
        events = ctl.subscribe()
        t0 = time.monotonic()
        truth = JointTruth(sim, period_s=0.01)  # the emulated motors, not the controller's view
        injected = _schedule_faults(sim, opts.faults, t0, progress)
        first_id = ctl.start(cycles=opts.cycles, method=opts.method)["cycle_id"]
        _follow(ctl, events, t0, opts.timeout_s, progress)
        ctl.unsubscribe(events)
        rec = ctl.fault_record()
        if rec is not None:  # the report says when the motors (not the controller's view) stood still
            rec_stop = truth.stopped_after(rec["detected_mono"], timeout_s=3.0)
            if rec_stop is not None:
                ctl._fault["stopped_mono"] = rec_stop
        truth.close()
        for inj in injected:
            inj["timer"].cancel()
        snapshots.append(sim.world.to_json())
        report = _report(ctl, store, sim, snapshots, injected, t0, opts, config, first_id)
        report["calibration"] = cal_info
        if opts.plots_dir is not None:
            _plots(plans, opts.plots_dir, progress)
        _summary(report, progress)
        return report
    finally:
        ctl.shutdown()


def _schedule_faults(sim, faults, t0: float, progress) -> list[dict]:
    out = []
    for spec in faults:
        rec = {"spec": spec, "injected_at_s": None, "what": None}

        def fire(rec=rec) -> None:
            try:
                # the time the call went out: the fault can take effect (and be found) before it returns
                at = time.monotonic() - t0
                rec["what"] = sim.inject(rec["spec"])
                rec["injected_at_s"] = at
                progress(f"  t={rec['injected_at_s']:6.2f} s  injected {rec['what']}")
            except UserError as exc:
                rec["what"] = f"not injected: {exc}"
                progress(f"  {rec['what']}")

        delay = max(0.0, (spec.at_s or 0.0) - (time.monotonic() - t0))
        rec["timer"] = threading.Timer(delay, fire)
        rec["timer"].daemon = True
        rec["timer"].start()
        out.append(rec)
    return out


def _cycle_header(cyc: dict, last_cycle: int | None, progress) -> int:
    """Print "cycle i/n" once per cycle; returns the cycle index printed last."""
    if cyc["index"] != last_cycle:
        progress(f"cycle {cyc['index'] + 1}/{cyc['of']} (id {cyc['id']})")
    return cyc["index"]


def _follow(ctl, events: queue.Queue, t0: float, timeout_s: float, progress) -> None:
    """Print progress from the controller's events until the worker is done."""
    deadline = t0 + timeout_s
    last_cycle = None
    plan: dict = {}  # the last "plan" event's data (not ctl.last_plan(): its JSON costs the worker ms)
    while True:
        done = not ctl.busy()
        try:  # once the worker is done: print what is still queued, then stop
            item = events.get_nowait() if done else events.get(timeout=0.1)
        except queue.Empty:
            if done:
                return
            if time.monotonic() > deadline:
                ctl.estop(f"run timeout {timeout_s:g} s")
                progress(f"timeout after {timeout_s:g} s: e-stop")
            continue
        t = time.monotonic() - t0
        if item["type"] == "transition":
            d = item["data"]
            cyc = ctl.status()["cycle"]
            if cyc and d["to"] == "CAPTURE" and d["from"] in ("IDLE", "VERIFY"):
                last_cycle = _cycle_header(cyc, last_cycle, progress)
            if d["to"] in ("FAULT", "ESTOP"):
                f = ctl.status()["fault"] or {}
                progress(f"  t={t:6.2f} s  {d['to']}: {f.get('kind')}: {f.get('text')}")
        elif item["type"] == "plan":
            plan = item["data"]
            cyc = ctl.status()["cycle"]
            if cyc:
                # (the cycle's first capture may have been seen while the status still showed the last one)
                last_cycle = _cycle_header(cyc, last_cycle, progress)
                rest = plan.get("plan_rest_ms")
                how = (f"home -> pick in {plan.get('plan_ms') or 0:.1f} ms, the rest while moving in {rest:.1f} ms"
                       if rest is not None else f"in {plan.get('plan_ms') or 0:.1f} ms")
                progress(f"  t={t:6.2f} s  step {cyc['step_index'] + 1}/{cyc['steps']}: "
                         f"{cyc['pick']} -> {cyc['place']}: planned {plan.get('duration_s', 0):.2f} s of motion, {how}")
        elif item["type"] == "log" and item["data"]["level"] == "WARNING":
            progress(f"  t={t:6.2f} s  {item['data']['message']}")
        elif item["type"] == "cycle":
            d = item["data"]
            progress(f"  t={t:6.2f} s  cycle {d['id']}: {d['outcome']}")


def _report(ctl, store, sim, snapshots, injected, t0, opts, config, first_id: int) -> dict:
    geometry = sim.world.geometry
    tol_mm, tol_deg = config.cell.placement_tolerance_mm, config.cell.placement_tolerance_deg
    logs = sorted((c for c in store.recent_cycles(opts.cycles + 5) if c["id"] >= first_id),
                  key=lambda c: c["id"])
    cycles = []
    all_ok = len(logs) == opts.cycles
    for k, log in enumerate(logs):
        world_json = snapshots[min(k, len(snapshots) - 1)]
        steps = []
        for rec in log["steps"]:
            meas = world_placement(world_json, geometry, rec["pick"], rec["place"])
            placed = (rec.get("ok") and meas["error_mm"] is not None and meas["error_mm"] <= tol_mm
                      and meas["error_deg"] <= tol_deg and meas["on_top_mm"] <= 1.0)
            steps.append({"pick": rec["pick"], "place": rec["place"], "ok": bool(placed),
                          "placement_error_mm": _r(meas["error_mm"]), "placement_error_deg": _r(meas["error_deg"]),
                          "on_top_error_mm": _r(meas["on_top_mm"]), "method": rec.get("method"),
                          "image_to_motion_ms": _r(rec.get("image_to_motion_ms")),
                          "plan_ms": _r(rec.get("plan_ms")), "plan_rest_ms": _r(rec.get("plan_rest_ms")),
                          "acquire_ms": _r(rec.get("acquire_ms")),
                          "timing_ms": {k: _r(v) for k, v in (rec.get("timing_ms") or {}).items()},
                          "motion_s": _r(rec.get("motion_s")),
                          "release_tcp_error": rec.get("release_tcp_error"),
                          "verified_by_vision": rec.get("verified_by_vision"),
                          "reason": rec.get("reason")})
        ok = log["outcome"] == "done" and len(steps) == len(config.cell.tasks) and all(s["ok"] for s in steps)
        all_ok &= ok
        cycles.append({"id": log["id"], "outcome": log["outcome"], "ok": ok, "steps": steps,
                       "duration_s": _r((log["ended_at"] or time.time()) - log["started_at"])})
    world = sim.world.to_json()
    faults = _faults(ctl, injected, t0, world.get("seal_losses", ()))
    collisions = int(world["collisions"])
    return {"ok": bool(all_ok and collisions == 0 and not faults), "cycles": cycles, "collisions": collisions,
            "faults": faults, "world": world, "final_state": ctl.state.value}


def _faults(ctl, injected: list[dict], t0: float, seal_losses=()) -> list[dict]:
    """The report's faults: each injected one with its effect, detection and stop, then one nobody injected."""
    from sim_backend.truth import effective_at

    rec = ctl.fault_record()
    detected = None
    if rec is not None:
        detected = {"kind": rec["kind"], "text": rec["text"], "detected_at_s": _r(rec["detected_mono"] - t0),
                    "stopped_at_s": None if rec.get("stopped_mono") is None else _r(rec["stopped_mono"] - t0),
                    "reaction": rec.get("reaction"), "state": ctl.state.value}
    losses_s = [e["t_s"] - t0 for e in seal_losses if e.get("t_s") is not None]
    out = []
    for inj in sorted(injected, key=lambda r: (r["injected_at_s"] is None, r["injected_at_s"] or 0.0)):
        effective = _r(effective_at(inj["spec"].kind, inj["injected_at_s"], losses_s))
        entry = {"kind": inj["spec"].kind, "params": inj["spec"].params, "injected_at_s": _r(inj["injected_at_s"]),
                 "effective_at_s": effective, "detected_at_s": None, "detect_latency_s": None,
                 "stopped_at_s": None, "reaction": None, "state": ctl.state.value, "detected_as": None}
        if detected is not None and effective is not None and detected["detected_at_s"] >= effective - 1e-3:
            entry.update(detected_at_s=detected["detected_at_s"], stopped_at_s=detected["stopped_at_s"],
                         detect_latency_s=_r(max(detected["detected_at_s"] - effective, 0.0)),
                         reaction=detected["reaction"], detected_as=f"{detected['kind']}: {detected['text']}")
            detected = None
        out.append(entry)
    if detected is not None:  # a fault nobody injected
        out.append({"kind": detected["kind"], "params": {}, "injected_at_s": None, "effective_at_s": None,
                    "detected_at_s": detected["detected_at_s"], "detect_latency_s": None,
                    "stopped_at_s": detected["stopped_at_s"],
                    "reaction": detected["reaction"], "state": detected["state"],
                    "detected_as": f"{detected['kind']}: {detected['text']}"})
    return out


def _plots(plans: list[tuple], folder: Path, progress) -> None:
    from controller.planning import Scene
    from controller.planning.plot import plot_plan

    for i, (motion, scene, cyc) in enumerate(plans):
        if motion.source is None:
            continue
        if "goto" in scene or cyc is None:
            name = f"{i + 1:02d}_move"
        else:
            name = f"{i + 1:02d}_cycle{cyc['id']}_step{cyc['step_index'] + 1}_{cyc['pick']}_on_{cyc['place']}"
        try:
            sc = Scene.from_json(scene) if "pick" in scene else None
        except UserError:
            sc = None
        plot_plan(motion.source, sc, folder / f"plan_{name}.png")
    progress(f"plots: {len(plans)} PNG(s) in {folder}")


def _r(v, n: int = 4):
    return None if v is None else round(float(v), n)


def _summary(report: dict, progress) -> None:
    for c in report["cycles"]:
        for s in c["steps"]:
            err = "not placed" if s["placement_error_mm"] is None else \
                f"{s['placement_error_mm']:.3f} mm, {s['placement_error_deg']:.3f} deg"
            progress(f"  cycle {c['id']} {s['pick']} on {s['place']}: {'ok' if s['ok'] else 'FAILED'} ({err})"
                     + (f" — {s['reason']}" if s.get("reason") else ""))
    progress(f"{'OK' if report['ok'] else 'NOT OK'}: {len(report['cycles'])} cycle(s), "
             f"{sum(len(c['steps']) for c in report['cycles'])} step(s), {report['collisions']} collision(s), "
             f"{len(report['faults'])} fault(s); final state {report['final_state']}")
