"""Conveyor tracking figures: belt speeds x arrival rates on the simulated cell (DESIGN.md §8).

Each combination is one `run --sim --conveyor` (drive and encoder emulators behind the real
drivers, the belt camera, the tracking cell) of ``--duration`` s of arrivals, the belt then run
until clear. Prints per run: parts arrived and picked, picks/min, missed by reason, grip error
against the moving part at the grip instant (the world's truth; mm and deg: median, p95, max),
placement error on the fixture, collisions, faults; writes ``OUT/conveyor.json`` and two PNGs:
``conveyor_throughput.png`` (picks/min and misses against belt speed, one line per rate) and
``conveyor_timeline.png`` (one run: arrivals, grips with their error, misses, faults over time).

    python3 bench/conveyor.py --duration 20 --out bench/out
    python3 bench/conveyor.py --speeds 300 --rates 60,80,100,120   # the most sustained at 300 mm/s
    python3 bench/conveyor.py --speeds 300 --rates 100,120,140 --parts gear6,bracket   # only pickable ones

``picks_per_min`` counts the parts of a ``[conveyor].pick`` label; the default arrivals also bring
flanges (obstacles), so each run prints the pickable arrivals per minute beside it.

Figures depend on the machine's load (the simulated devices are real-time processes beside the
controller): say the load (``uptime``) with them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speeds", type=_floats, default=[100.0, 200.0, 300.0, 500.0], help="belt speeds mm/s")
    ap.add_argument("--rates", type=_floats, default=[40.0, 60.0, 100.0], help="arrivals per minute")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of arrivals per run")
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--timeline", default="300x60", help="the run drawn as a timeline, SPEEDxRATE")
    ap.add_argument("--parts", type=lambda t: tuple(v.strip() for v in t.split(",") if v.strip()), default=None,
                    help="labels arriving on the belt, comma-separated (default: [conveyor.sim].parts; "
                         "e.g. gear6,bracket: only pickable ones, no flanges as obstacles)")
    ap.add_argument("--out", type=Path, default=Path("bench/out"))
    args = ap.parse_args(argv)

    from controller.harness.conveyor_run import ConveyorOptions, run_conveyor
    from ground.errors import UserError

    args.out.mkdir(parents=True, exist_ok=True)
    runs = []
    print(f"load before: {os.getloadavg()[0]:.1f} {os.getloadavg()[1]:.1f} {os.getloadavg()[2]:.1f} (1/5/15 min)")
    for speed in args.speeds:
        for rate in args.rates:
            t = time.monotonic()
            try:
                rep = run_conveyor(ConveyorOptions(config_path=args.config, belt_speed_mm_s=speed, rate_per_min=rate,
                                                   duration_s=args.duration, parts=args.parts),
                                   progress=lambda s: None)
            except UserError as exc:
                if str(exc).startswith("--parts"):  # the command line's own mistake: no run can take it
                    print(f"bench/conveyor.py: {exc}", file=sys.stderr)
                    return 2
                print(f"{speed:5.0f} mm/s {rate:5.0f}/min: refused: {exc}")
                continue
            rep["load_1min"] = os.getloadavg()[0]
            rep["wall_s"] = time.monotonic() - t
            runs.append(rep)
            _print_run(rep)
    for speed in sorted({r["belt_speed_mm_s"] for r in runs}):
        clean = [r for r in runs if r["belt_speed_mm_s"] == speed and not sum(r["missed"].values())
                 and not r["faults"] and not r["collisions"]]
        best = max(clean, key=lambda r: r["picks_per_min"], default=None)
        print(f"most sustained with 0 missed, 0 faults, 0 collisions at {speed:g} mm/s: " +
              (f"{best['picks_per_min']:.1f} picks/min ({best['rate_per_min']:g}/min arriving, "
               f"{best['pickable_per_min']:.1f}/min of them pickable)" if best
               else "none of the rates run"))
    (args.out / "conveyor.json").write_text(json.dumps({"runs": runs}, indent=1, allow_nan=False) + "\n")
    _plot(runs, args.out, args.timeline)
    print(f"wrote {args.out / 'conveyor.json'}, {args.out / 'conveyor_throughput.png'}, "
          f"{args.out / 'conveyor_timeline.png'}")
    return 0


def _fmt(s: dict, unit: str) -> str:
    if not s["n"]:
        return f"{unit}: -"
    return f"{unit} med {s['median']:.3f} p95 {s['p95']:.3f} max {s['max']:.3f}"


def _print_run(r: dict) -> None:
    m = r["missed"]
    missed = ", ".join(f"{k} {v}" for k, v in m.items() if v) or "none"
    whys: dict[str, int] = {}
    for p in r["missed_parts"]:  # what "other" was, as the controller or the world saw it
        if p["reason"] == "other":
            whys[str(p.get("why"))] = whys.get(str(p.get("why")), 0) + 1
    if whys:
        missed += " (other: " + ", ".join(f"{k} {v}" for k, v in sorted(whys.items())) + ")"
    faults = "; ".join(f"{f['kind']}" for f in r["faults"]) or "none"
    print(f"{r['belt_speed_mm_s']:5.0f} mm/s {r['rate_per_min']:5.0f}/min ({','.join(r['parts'])}): arrived "
          f"{r['arrived']:3d} pickable ({r['pickable_per_min']:.1f}/min) picked "
          f"{r['picked']:3d} ({r['picks_per_min']:.1f}/min) missed: {missed}; dup merged {r['duplicates_merged']}; "
          f"collisions {r['collisions']}; gripped outside the window {r['gripped_outside_window']}; "
          f"faults: {faults} (load {r['load_1min']:.1f})")
    print(f"      grip {_fmt(r['grip_error_mm'], 'mm')}, {_fmt(r['grip_error_deg'], 'deg')}; "
          f"placement {_fmt(r['placement_error_mm'], 'mm')}, {_fmt(r['placement_error_deg'], 'deg')}; "
          f"vision {_fmt(r['vision_ms'], 'ms')}")


def _plot(runs: list[dict], out: Path, timeline: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not runs:
        return
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for rate in sorted({r["rate_per_min"] for r in runs}):
        rs = sorted((r for r in runs if r["rate_per_min"] == rate), key=lambda r: r["belt_speed_mm_s"])
        v = [r["belt_speed_mm_s"] for r in rs]
        a1.plot(v, [r["picks_per_min"] for r in rs], "o-", label=f"{rate:g}/min arriving")
        a2.plot(v, [sum(r["missed"].values()) for r in rs], "o-", label=f"{rate:g}/min arriving")
        for r in rs:  # a run a fault ended early: its figures cover only what it ran
            if r["faults"]:
                a1.plot(r["belt_speed_mm_s"], r["picks_per_min"], "x", color="tab:red", ms=10)
                a1.annotate(f"fault after {r['ran_s']:.0f} s", (r["belt_speed_mm_s"], r["picks_per_min"]),
                            fontsize=7, color="tab:red", xytext=(4, 4), textcoords="offset points")
    a1.set(xlabel="belt speed (mm/s)", ylabel="picks per minute", title="throughput (red x: ended by a fault)")
    a2.set(xlabel="belt speed (mm/s)", ylabel="parts missed (all reasons)", title="misses")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "conveyor_throughput.png", dpi=110)
    plt.close(fig)

    speed, _, rate = timeline.partition("x")
    pick = [r for r in runs if f"{r['belt_speed_mm_s']:g}" == speed and f"{r['rate_per_min']:g}" == rate] or runs[:1]
    r = pick[0]
    fig, ax = plt.subplots(figsize=(11, 3.5))
    arr = [p["arrived_at_s"] for p in r["picks"] if p["arrived_at_s"] is not None]
    ax.plot(arr, [0] * len(arr), "|", ms=14, color="0.5", label="arrived (picked later)")
    g = [(p["gripped_at_s"], p["grip_error_mm"]) for p in r["picks"] if p["gripped_at_s"] is not None]
    if g:
        ax.plot(*zip(*g), "o", color="tab:green", label="gripped: error mm (world truth)")
    for e in r["timeline"]:
        if e["event"] == "missed":
            ax.axvline(e["t_s"], color="tab:orange", alpha=0.6)
        elif e["event"] == "fault":
            ax.axvline(e["t_s"], color="tab:red", lw=2)
    ax.set(xlabel="time since the run started (s)", ylabel="grip error (mm)",
           title=f"one run: belt {r['belt_speed_mm_s']:g} mm/s, {r['rate_per_min']:g} parts/min "
                 "(orange: missed, red: fault)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "conveyor_timeline.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
