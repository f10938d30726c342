"""`deltacell run --sim --conveyor`: the tracking cell on the simulated belt, and its report (DESIGN.md §8).

Builds the simulated conveyor cell (``sim_backend.conveyor_cell``: drive and encoder emulators on a
private virtual CAN channel behind the real CiA 402 and CiA 406 drivers, the chuck emulator behind
the serial driver, the belt camera), calibrates the belt camera from simulated teach points as
``run --sim`` does, checks the [conveyor] input, powers on, tracks for ``duration_s`` (parts arrive
meanwhile), then lets the belt run on until every part that came is picked or gone. The report
accounts for every part of a ``pick`` label that entered the window: picked, or missed by reason
(the controller's reason where it gave one, ``unrecognised`` where it never queued it).
Grip errors are the world's truth at the grip instant: the TCP against the moving part's grip
point and yaw; placement errors the part against the fixture.
"""
from __future__ import annotations

import math
import statistics
import threading
import time
from dataclasses import dataclass

from ground.errors import UserError

INJECT_KINDS = ("encoder_lost", "belt_stop", "target_lost", "encoder_never_boots", "vacuum_loss", "chuck_leak")
#: those the chuck's emulator makes (sim_backend.cell_host.FAULT_KINDS): vacuum_loss, the next part
#: gripped loses its seal mid-transfer; chuck_leak, the cup never seals from then on
CHUCK_KINDS = ("vacuum_loss", "chuck_leak")
TEACH_NOISE_MM = 0.2


@dataclass(frozen=True)
class ConveyorOptions:
    config_path: object = None
    belt_speed_mm_s: float | None = None
    rate_per_min: float | None = None
    duration_s: float = 30.0
    faults: tuple[tuple[str, float], ...] = ()  # (kind, at_s)
    method: str | None = None
    seed: int = 0
    drain_s: float | None = None  # None: long enough for the belt to clear
    parts: tuple[str, ...] | None = None  # the labels arriving on the belt (None: [conveyor.sim].parts)


def parse_conveyor_inject(spec: str) -> tuple[str, float]:
    """``KIND[:at=S]`` -> (kind, at_s); UserError when bad."""
    kind, _, rest = spec.strip().partition(":")
    if kind not in INJECT_KINDS:
        raise UserError(f"--inject {spec}: unknown conveyor fault '{kind}' (one of {', '.join(INJECT_KINDS)})")
    at = 0.0
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        try:
            if key != "at" or not eq:
                raise ValueError
            at = float(value)
            if not math.isfinite(at) or at < 0:
                raise ValueError
        except ValueError:
            raise UserError(f"--inject {spec}: '{item}' is not at=SECONDS") from None
    return kind, at


def run_conveyor(opts: ConveyorOptions, progress=print) -> dict:
    """Run the tracking cell on the simulated belt; the report dict (DESIGN.md §8)."""
    from controller import calibration as calmod
    from controller.conveyor.checks import check_conveyor, require_conveyor
    from controller.conveyor.tracker import Devices, TrackingCell, TrackingFault
    from controller.kinematics import RotaryDelta
    from controller.services import default_services
    from controller.harness.sim_run import sim_correspondences
    from drivers.cia406.encoder_process import open_encoder
    from drivers.interfaces import DriverConfigError, DriverError
    from ground.config import load_config
    from sim_backend.belt_camera import camera_over_belt
    from sim_backend.sim_cell import SimCell
    from sim_backend.world import load_part_geometry

    config = load_config(opts.config_path, sim=True)
    if config.sim is None:
        raise UserError(f"{opts.config_path or 'config'}: run --sim needs a [sim] section")
    require_conveyor(config)
    for name, v in (("--belt-speed", opts.belt_speed_mm_s), ("--rate", opts.rate_per_min)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise UserError(f"{name} {v}: must be a positive number")
    if not (math.isfinite(opts.duration_s) and 0 < opts.duration_s <= 3600):
        raise UserError(f"--duration {opts.duration_s}: must be in (0, 3600] s")
    cfg = camera_over_belt(config)
    kin = RotaryDelta.from_config(cfg.robot)
    geometry = load_part_geometry(cfg.library_dir)
    if opts.parts is not None:
        cfg = _arriving(cfg, opts.parts, geometry)
    radii = {k: g.radius_mm for k, g in geometry.items()}
    heights = {k: g.height_mm for k, g in geometry.items()}
    cal = calmod.fit(sim_correspondences(cfg, TEACH_NOISE_MM, opts.seed), (cfg.camera.width_px, cfg.camera.height_px))
    check_conveyor(cfg, kin, cal, radii, heights)
    method = opts.method or cfg.conveyor.method
    truth = cfg.conveyor.sim_truth
    speed = opts.belt_speed_mm_s if opts.belt_speed_mm_s is not None else truth.speed_mm_s
    rate = opts.rate_per_min if opts.rate_per_min is not None else truth.rate_per_min
    services = default_services(cfg, methods=(method,))
    try:
        never = any(kind == "encoder_never_boots" for kind, _ in opts.faults)
        sim = SimCell(cfg, conveyor={"speed_mm_s": speed, "rate_per_min": rate, "encoder_never_boots": never})
    except DriverConfigError as exc:
        raise UserError(str(exc)) from None
    encoder = None
    missed_truth: dict[int, str] = {}

    def on_missed(entry, reason, xy) -> None:  # which part on the belt the controller gave up on
        parts = [p for p in sim.control.call("belt_truth")["parts"] if p["on_belt"] and p["label"] == entry.label]
        near = min(parts, key=lambda p: math.hypot(p["x"] - xy[0], p["y"] - xy[1]), default=None)
        if near is not None and math.hypot(near["x"] - xy[0], near["y"] - xy[1]) < 60.0:
            missed_truth.setdefault(near["arrival"], reason)

    try:
        encoder = open_encoder(sim.config)
        try:
            encoder.configure()
        except DriverConfigError as exc:
            raise UserError(f"conveyor.encoder: {exc}") from None
        devices = Devices(sim.bus, sim.chuck, sim.camera, encoder)
        acquire = lambda image, targets: services.acquire(image, targets, method)  # noqa: E731
        tracker = TrackingCell(cfg, devices, acquire, cal, heights, services.grip_offsets, kin, progress,
                               on_missed=on_missed)
        for dev in (sim.camera, sim.chuck):
            if dev.lifecycle_state.value == "unconfigured":
                dev.configure()
            if dev.lifecycle_state.value == "inactive":
                dev.activate()
        t_run = time.monotonic()
        try:
            tracker.power_on()
        except TrackingFault as exc:
            raise UserError(f"conveyor: {exc}") from None
        progress(f"conveyor: belt at {speed:g} mm/s, {rate:g} parts/min, picking {', '.join(cfg.conveyor.pick)} "
                 f"for {opts.duration_s:g} s; setpoint lag {(tracker.lag_s or 0) * 1000:.1f} ms")
        timers, injected = [], []
        t0 = time.monotonic()
        for kind, at in opts.faults:
            if kind == "encoder_never_boots":
                continue
            rec = {"kind": kind, "injected_at_s": None, "what": None}

            def fire(rec=rec) -> None:
                at = time.monotonic() - t0  # the call's time: the fault may be found before it returns
                rec["what"] = sim.control.call("inject", kind=rec["kind"], params={}) if rec["kind"] in CHUCK_KINDS \
                    else sim.control.call("conveyor_inject", kind=rec["kind"])
                rec["injected_at_s"] = at
                progress(f"  t={rec['injected_at_s']:6.2f} s  injected {rec['what']}")

            timer = threading.Timer(at, fire)
            timer.daemon = True
            timer.start()
            timers.append(timer)
            injected.append(rec)
        tracker.t0 = t0
        tracker.start()
        sim.control.call("start_feeding")
        drain = opts.drain_s if opts.drain_s is not None else (truth.end_mm - truth.start_mm) / max(speed, 1.0) + 2.0
        try:
            log = tracker.run(opts.duration_s, drain, end_feed=lambda: sim.control.call("stop_feeding"))
        finally:
            tracker.stop()
            for timer in timers:
                timer.cancel()
        ran_s = time.monotonic() - t0
        report = _report(cfg, sim.control.call("belt_truth"), log, missed_truth, injected, t0, speed, rate, opts,
                         ran_s)
        report["setup_s"] = round(t0 - t_run, 3)
        _summary(report, progress)
        return report
    except DriverError as exc:
        raise UserError(f"conveyor: device error: {exc}") from None
    finally:
        if encoder is not None:
            encoder.shutdown()
        sim.close()


def _arriving(cfg, parts: tuple[str, ...], geometry: dict):
    """``cfg`` with ``parts`` arriving on the simulated belt; UserError naming --parts when one is no
    part of the library or none is given."""
    unknown = [p for p in parts if p not in geometry]
    if not parts or unknown:
        what = f"'{unknown[0]}' is no part of the library ({', '.join(sorted(geometry))})" if unknown else "no label"
        raise UserError(f"--parts {','.join(parts)}: {what}")
    sim = cfg.conveyor.sim_truth.model_copy(update={"parts": list(parts)})
    return cfg.model_copy(update={"conveyor": cfg.conveyor.model_copy(update={"sim": sim})})


def _report(cfg, truth: dict, log, missed_truth: dict[int, str], injected, t0: float, speed: float, rate: float,
            opts, ran_s: float) -> dict:
    """DESIGN.md §8's report from the tracker's log and the belt world's truth (``truth_json``)."""
    pick = set(cfg.conveyor.pick)
    up = cfg.conveyor.window.upstream_mm
    stream = truth["stream"]
    arrived_s = {int(k): v for k, v in truth["arrived_s"].items()}
    gripped = {g["arrival"]: g for g in truth["grips"]}
    placed = {p["arrival"]: p for p in truth["placements"]}
    fell, taken = set(truth["fell_off"]), set(truth["taken_off"])
    on_belt = {p["arrival"]: p for p in truth["parts"] if not p["held"]}
    arrived = [a for a in sorted(arrived_s) if stream[a]["label"] in pick and
               (a in gripped or a in fell or a in taken or (a in on_belt and on_belt[a]["along_mm"] >= up))]
    missed = {"left_window": 0, "unrecognised": 0, "unreachable": 0, "other": 0}
    missed_parts, picks = [], []
    for a in arrived:
        if a in placed:
            continue
        reason = missed_truth.get(a)
        if reason is None:
            reason = "other" if a in gripped or a in taken or a in on_belt else "unrecognised"
        why = reason
        reason = reason if reason in missed else "other"
        missed[reason] += 1
        missed_parts.append({"arrival": a, "label": stream[a]["label"], "reason": reason, "why": why})
    recs = sorted(log.picks, key=lambda r: r.started_s)
    ux, uy = cfg.conveyor.unit
    win = cfg.conveyor.window
    along = {g["arrival"]: g["part_x"] * ux + g["part_y"] * uy for g in truth["grips"]}
    outside = [a for a, s in along.items() if not win.upstream_mm <= s <= win.downstream_mm]
    for a in arrived:
        if a not in placed:
            continue
        g, pl = gripped.get(a), placed[a]
        p = {"label": stream[a]["label"], "arrived_at_s": _r(arrived_s[a] - t0),
             "gripped_at_s": _r(g["t_s"] - t0) if g else None,
             "grip_error_mm": _r(g["error_mm"]) if g else None, "grip_error_deg": _r(g["error_deg"]) if g else None,
             "placement_error_mm": _r(pl["error_mm"]), "placement_error_deg": _r(pl["error_deg"]),
             "on_top_error_mm": _r(pl["on_top_mm"]), "grip_along_mm": _r(along.get(a), 1)}
        rec = min(recs, key=lambda r: abs(r.started_s + r.grip_at_s - g["t_s"]), default=None) if g else None
        if rec is not None:
            p.update(seen_at_s=_r(rec.seen_at_s - t0), intercept_s=_r(rec.intercept_s), plan_ms=_r(rec.plan_ms),
                     slowdowns=rec.slowdowns)
        picks.append(p)
    faults = _faults(log.fault, injected, t0)
    collisions = int(truth["collisions"])
    picked = len(picks)
    ok = collisions == 0 and not faults and sum(missed.values()) == 0
    return {"ok": bool(ok), "mode": "conveyor", "belt_speed_mm_s": speed, "rate_per_min": rate,
            "duration_s": opts.duration_s, "ran_s": _r(ran_s),
            "arrived": len(arrived), "picked": picked, "duplicates_merged": log.duplicates_merged,
            "missed": missed, "missed_parts": missed_parts,
            "picks_per_min": _r(picked * 60.0 / opts.duration_s), "picks": picks,
            "parts": list(cfg.conveyor.sim_truth.parts),
            # over the arrivals' time the run had (one ended by a fault had less than --duration)
            "pickable_per_min": _r(len(arrived) * 60.0 / max(1e-9, min(opts.duration_s, ran_s))),
            "grip_error_mm": _stats([p["grip_error_mm"] for p in picks if p["grip_error_mm"] is not None]),
            "grip_error_deg": _stats([p["grip_error_deg"] for p in picks if p["grip_error_deg"] is not None]),
            "placement_error_mm": _stats([p["placement_error_mm"] for p in picks]),
            "placement_error_deg": _stats([p["placement_error_deg"] for p in picks]),
            "collisions": collisions, "collision_log": truth["collision_log"],
            "gripped_outside_window": len(outside),
            "grip_attempts": [{**g, "t_s": _r(g["t_s"] - t0)} for g in truth.get("grip_attempts", [])],
            "faults": faults, "frames": log.frames, "sightings": log.sightings,
            "setpoint_lag_ms": _r((log.setpoint_lag_s or 0.0) * 1000.0),
            "vision_ms": _stats(log.vision_ms), "plan_ms": _stats(log.plan_ms),
            "controller_missed": [{"entry": i, "reason": r, "detail": d, "label": label}
                                  for i, r, d, label in log.missed],
            "timeline": [{"t_s": _r(t), "event": e, "detail": d} for t, e, d in log.timeline]}


def _faults(f: dict | None, injected: list[dict], t0: float) -> list[dict]:
    """Each injected fault with when it was detected and the reaction; a fault nobody injected last."""
    out = []
    for inj in injected:
        entry = {"kind": inj["kind"], "injected_at_s": _r(inj["injected_at_s"]), "what": inj["what"],
                 "detected_at_s": None, "stopped_at_s": None, "reaction": None, "state": None, "detected_as": None}
        if f is not None and inj["injected_at_s"] is not None and f["detected_mono"] - t0 >= inj["injected_at_s"] - 1e-3:
            entry.update(detected_at_s=_r(f["detected_mono"] - t0), stopped_at_s=_r(f["stopped_mono"] - t0),
                         reaction=f["reaction"], state=f["state"], detected_as=f"{f['kind']}: {f['text']}")
            f = None
        out.append(entry)
    if f is not None:
        out.append({"kind": f["kind"], "injected_at_s": None, "detected_at_s": _r(f["detected_mono"] - t0),
                    "stopped_at_s": _r(f["stopped_mono"] - t0), "reaction": f["reaction"], "state": f["state"],
                    "detected_as": f"{f['kind']}: {f['text']}"})
    return out


def _stats(values) -> dict:
    v = sorted(float(x) for x in values)
    if not v:
        return {"n": 0, "median": None, "p95": None, "max": None}
    p95 = v[min(len(v) - 1, max(0, math.ceil(0.95 * len(v)) - 1))]
    return {"n": len(v), "median": _r(statistics.median(v)), "p95": _r(p95), "max": _r(v[-1])}


def _r(v, n: int = 4):
    return None if v is None else round(float(v), n)


def _summary(report: dict, progress) -> None:
    g, gd, pe = report["grip_error_mm"], report["grip_error_deg"], report["placement_error_mm"]
    progress(f"{'OK' if report['ok'] else 'NOT OK'}: belt {report['belt_speed_mm_s']:g} mm/s: {report['arrived']} "
             f"arrived, {report['picked']} picked ({report['picks_per_min']:.1f}/min), missed {report['missed']}, "
             f"{report['duplicates_merged']} duplicates merged, {report['collisions']} collision(s), "
             f"{len(report['faults'])} fault(s)")
    if g["n"]:
        progress(f"  grip error mm median {g['median']:.3f} p95 {g['p95']:.3f} max {g['max']:.3f}; deg median "
                 f"{gd['median']:.3f} p95 {gd['p95']:.3f} max {gd['max']:.3f}; placement mm p95 {pe['p95']:.3f}")
