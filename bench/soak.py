"""Soak: N cycles of the whole simulated cell with faults injected at random and reset.

    python bench/soak.py [--cycles 200] [--fault-rate 0.3] [--seed 0] [--out bench/out] [--json]

One simulated cell (CiA 402 drive emulators behind the real driver, pty chuck, rendered
camera) and one CellController for the whole run, served through the real daemon API
app (in process). Each cycle is either a fault-free assembly cycle or, with
probability ``--fault-rate``, a fault drill (sim_backend.fault_drill: a random
``--inject`` kind at the phase where it matters, the reaction checked, operator reset,
cell cleared). After every cycle the operator teaches a point (when IDLE) and reads
status, points and the cycle log through the API. Prints, and writes to
OUT/soak.json: cycles completed, faults injected / detected / with the correct
reaction / recovered (the next cycle assembles), detection and stop latencies
(median / p95 / max), collisions, API errors, teach points and log rows lost (the
SQLite store reopened from disk at the end), memory growth (RSS and tracemalloc,
last tenth against the first tenth after warm-up). OUT/soak_memory.png: memory over cycles.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sim_backend.fault_drill import CAMERA_KINDS, PHASE, drill, open_drill_cell, problems, run_cycle  # noqa: E402
from sim_backend.sim_cell import FaultSpec  # noqa: E402

#: the injected fault of each kind (axis chosen at random where one applies)
DRIVE_KINDS = {"heartbeat_loss", "emcy", "following_error", "tpdo_frozen"}
TOKEN = "soak-operator-token-0123456789abcdef"


def rss_mb() -> float:
    """Resident set size of this process (MB), from /proc/self/statm."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


def random_fault(rng: random.Random, n_axes: int) -> FaultSpec:
    kind = rng.choice(sorted(PHASE))
    params = {"axis": rng.randrange(n_axes)} if kind in DRIVE_KINDS else {}
    if kind == "emcy":
        params["code"] = rng.choice([0x2310, 0x3210, 0x4310, 0x5000, 0x8611])
    return FaultSpec(kind, None, params)


def stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None], float)
    if v.size == 0:
        return {"n": 0, "median": None, "p95": None, "max": None}
    return {"n": int(v.size), "median": round(float(np.median(v)), 4),
            "p95": round(float(np.percentile(v, 95)), 4), "max": round(float(v.max()), 4)}


def growth(series: list[float], warmup: int) -> float | None:
    """Relative growth (%) of the median of the last tenth over the first tenth after ``warmup``."""
    s = np.asarray(series[warmup:], float)
    if s.size < 10:
        return None
    k = max(1, s.size // 10)
    first, last = float(np.median(s[:k])), float(np.median(s[-k:]))
    return round(100.0 * (last - first) / first, 2) if first > 0 else None


def _api_client(ctl, config):
    from fastapi.testclient import TestClient

    from controller.api.app import ApiSettings, build_api
    from controller.api.auth import TokenStore

    app = build_api(ctl, TokenStore({TOKEN: "operator"}),
                    ApiSettings(lock_lease_s=config.daemon.lock_lease_s, jog_lease_s=config.daemon.jog_lease_s,
                                tcp_host="127.0.0.1", tcp_port=8765))
    return app, TestClient(app, base_url="http://127.0.0.1:8765", headers={"Authorization": f"Bearer {TOKEN}"})


def soak(cycles: int, fault_rate: float, seed: int, config_path: Path | None, state_dir: Path,
         progress: bool = True) -> dict:
    """Run the soak (see the module doc); returns the summary dict."""
    from tqdm import tqdm

    from controller.api.app import close_api
    from controller.store import Store

    rng = random.Random(seed)
    tracemalloc.start()
    cell = open_drill_cell(config_path, state_dir)
    app, api = _api_client(cell.ctl, cell.config)
    begun: list[int] = []  # every cycle row the controller opened (must all be on disk at the end)
    begin_cycle = cell.store.begin_cycle

    def counted_begin(*a, **kw):
        begun.append(begin_cycle(*a, **kw))
        return begun[-1]

    cell.store.begin_cycle = counted_begin
    drills, cycle_rows, api_errors, taught = [], [], [], []
    recovered = 0
    pending_recovery = False
    rss, traced = [], []
    t_start = time.monotonic()
    try:
        for i in tqdm(range(cycles), desc="soak", unit="cycle", disable=not progress):
            if rng.random() < fault_rate:
                r = drill(cell, random_fault(rng, len(cell.config.axes)))
                drills.append(r)
                pending_recovery = True
            else:
                row = run_cycle(cell)
                cycle_rows.append(row)
                if pending_recovery and row["outcome"] == "done":
                    recovered += 1
                pending_recovery = False
                if cell.ctl.state.value == "IDLE":
                    name = f"soak-{i}"
                    cell.ctl.teach(name)
                    taught.append(name)
            for path in ("/api/status", "/api/points", "/api/log?n=5"):
                try:
                    resp = api.get(path)
                    if resp.status_code != 200:
                        api_errors.append(f"cycle {i}: GET {path} -> {resp.status_code}")
                except Exception as exc:  # noqa: BLE001 - counted, the soak goes on
                    api_errors.append(f"cycle {i}: GET {path}: {exc}")
            rss.append(rss_mb())
            traced.append(tracemalloc.get_traced_memory()[0] / 1e6)
        world = cell.sim.world.to_json()
        collisions, collision_log = int(world["collisions"]), world["collision_log"]
        final_state = cell.ctl.state.value
    finally:
        api.close()
        close_api(app)
        cell.close()
        tracemalloc.stop()
    elapsed = time.monotonic() - t_start
    store = Store.open(state_dir)  # what survived on disk
    try:
        points = {p["name"] for p in store.points()}
        on_disk = {c["id"]: c for c in store.recent_cycles(10 * cycles + 10)}
    finally:
        store.close()
    spoiled = [r for r in drills if r.error]  # the cell latched something else before the injection
    ran = [r for r in drills if not r.error]
    bad = [(r, problems(r)) for r in ran if problems(r)]
    warmup = max(1, cycles // 10)
    summary = {
        "cycles": cycles, "elapsed_s": round(elapsed, 1), "seed": seed, "fault_rate": fault_rate,
        "assembly_cycles": len(cycle_rows),
        "assembly_cycles_completed": sum(1 for c in cycle_rows if c["outcome"] == "done" and c["ok"]),
        "assembly_failures": [f"{c['id']}: {c['outcome']} {c.get('fault') or ''}".strip()
                              for c in cycle_rows if not (c["outcome"] == "done" and c["ok"])],
        "drills": len(drills), "drills_spoiled": [r.error for r in spoiled],
        "faults_injected": len(ran),
        "faults_detected": sum(1 for r in ran if r.detected),
        "faults_correct_reaction": len(ran) - len(bad),
        "faults_recovered": recovered,
        "faults_by_kind": {k: sum(1 for r in ran if r.kind == k) for k in sorted(PHASE)},
        "wrong_reactions": [f"{r.kind}: {'; '.join(p)}" for r, p in bad],
        "detect_latency_s": stats(r.detected_at_s - r.injected_at_s for r in ran if r.detected),
        "stop_after_detect_s": stats(r.stopped_at_s - r.detected_at_s for r in ran
                                     if r.detected and r.stopped_at_s is not None and r.kind not in CAMERA_KINDS),
        "collisions": collisions, "collision_log": collision_log[:10],  # what moved into what, where, when
        "api_requests": 3 * cycles, "api_errors": len(api_errors), "api_error_samples": api_errors[:5],
        "teach_points": len(taught), "teach_points_lost": len(set(taught) - points),
        "log_rows_expected": len(begun), "log_rows_lost": sum(1 for i in begun if i not in on_disk),
        "log_rows_unfinished": sum(1 for i in begun if i in on_disk and on_disk[i]["ended_at"] is None),
        "rss_mb": {"first": round(rss[0], 1), "last": round(rss[-1], 1), "max": round(max(rss), 1)},
        "rss_growth_pct": growth(rss, warmup), "tracemalloc_growth_pct": growth(traced, warmup),
        "tracemalloc_mb": {"first": round(traced[0], 2), "last": round(traced[-1], 2)},
        "final_state": final_state,
    }
    summary["_series"] = {"rss_mb": rss, "tracemalloc_mb": traced}
    return summary


def plot_memory(summary: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = summary["_series"]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(s["rss_mb"], label="RSS (MB)")
    ax2 = ax.twinx()
    ax2.plot(s["tracemalloc_mb"], color="tab:orange", label="Python heap, tracemalloc (MB)")
    ax.set_xlabel("cycle")
    ax.set_ylabel("RSS (MB)")
    ax2.set_ylabel("tracemalloc (MB)")
    ax.set_title(f"soak: {summary['cycles']} cycles, RSS growth {summary['rss_growth_pct']} %, "
                 f"heap growth {summary['tracemalloc_growth_pct']} %")
    fig.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cycles", type=int, default=200)
    p.add_argument("--fault-rate", type=float, default=0.3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", type=Path, default=None, help="sim config (default config/sim.toml)")
    p.add_argument("--state-dir", type=Path, default=None, help="SQLite store (default: a fresh temp dir)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.cycles < 1 or not 0.0 <= args.fault_rate <= 1.0:
        print("soak: --cycles must be >= 1 and --fault-rate in [0, 1]", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    state = args.state_dir or Path(tempfile.mkdtemp(prefix="deltacell-soak-"))
    state.mkdir(parents=True, exist_ok=True)
    config = args.config
    if config is None:  # the sim config with the fault tests' heartbeats (100 ms, consumer 5 periods)
        from controller.api.spawn import portable_config

        config = portable_config(state / "sim.toml", overrides={
            "can": {"heartbeat_period_ms": 100, "heartbeat_timeout_factor": 5.0}})
    summary = soak(args.cycles, args.fault_rate, args.seed, config, state, progress=not args.no_progress)
    plot_memory(summary, args.out / "soak_memory.png")
    series = summary.pop("_series")
    (args.out / "soak.json").write_text(json.dumps({**summary, "series": series}, indent=1) + "\n")
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        for k, v in summary.items():
            print(f"{k:>26}: {v}")
        print(f"wrote {args.out / 'soak.json'} and {args.out / 'soak_memory.png'}")
    ok = (summary["faults_detected"] == summary["faults_correct_reaction"] == summary["faults_injected"]
          and summary["collisions"] == 0 and summary["api_errors"] == 0 and summary["teach_points_lost"] == 0
          and summary["log_rows_lost"] == 0)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
