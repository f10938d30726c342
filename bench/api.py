"""API latency while the cell works: 10 clients poll GET /api/status at 50 Hz during assembly cycles.

    python bench/api.py [--clients 10] [--rate 50] [--seconds 20] [--cycles 20] [--tcp] [--out bench/out]

Starts `deltacell daemon --sim` (a copy of config/sim.toml; the drives'
heartbeat tolerance is raised to 2 s so that a loaded machine does not fault
the bench), powers on, calibrates from the simulated camera's true mapping
(six image points), starts the cycles and polls. Each client is its own HTTP
connection (httpx, asyncio) over the Unix socket (``--tcp``: 127.0.0.1).
Printed: latency median, p95, p99, max (ms), the requests answered and the
states seen while polling (how much of it a cycle was running). Written:
api_latency.png (histogram and latency over time). Target: p99 <= 20 ms.
"""
from __future__ import annotations

import argparse
import asyncio
import collections
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from controller.api.auth import read_token  # noqa: E402
from controller.api.spawn import DaemonProcess, portable_config  # noqa: E402
from controller.client import DaemonClient  # noqa: E402
from controller.config import load_config  # noqa: E402
from sim_backend.sim_camera import camera_view  # noqa: E402

CYCLE_STATES = {"CAPTURE", "ACQUIRE", "PLAN", "EXECUTE", "GRIP", "RELEASE", "VERIFY"}


def true_correspondences(config) -> list[list[float]]:
    """Six (u, v, x, y) rows from the simulated camera's true mapping, spread over the image."""
    w, h = config.camera.width_px, config.camera.height_px
    view = camera_view(config.sim.camera, (w, h))
    uv = np.array([[0.1 * w, 0.1 * h], [0.9 * w, 0.1 * h], [0.9 * w, 0.9 * h], [0.1 * w, 0.9 * h],
                   [0.5 * w, 0.3 * h], [0.3 * w, 0.6 * h]])
    xy = view.to_table(uv)
    return [[*map(float, p), *map(float, q)] for p, q in zip(uv, xy)]


def power_on(client, lock_id: str, attempts: int = 3) -> None:
    """Power on; on a loaded machine the simulated drives may miss a heartbeat: reset and retry."""
    from controller.errors import CellFault

    for attempt in range(1, attempts + 1):
        try:
            client.post("/api/power-on", lock_id=lock_id)
            return
        except CellFault as exc:
            print(f"power on, attempt {attempt}: {exc}")
            if attempt == attempts:
                raise
            client.post("/api/reset", lock_id=lock_id)


async def poll(client_id: int, base: str, transport_factory, token: str, rate_hz: float, until: float,
               out: list, states: collections.Counter) -> None:
    import httpx

    period = 1.0 / rate_hz
    async with httpx.AsyncClient(transport=transport_factory(), base_url=base,
                                 headers={"Authorization": f"Bearer {token}"}, timeout=5.0) as http:
        next_t = time.perf_counter() + client_id * period / 10  # spread the clients over one period
        while time.perf_counter() < until:
            await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
            t0 = time.perf_counter()
            r = await http.get("/api/status")
            t1 = time.perf_counter()
            if r.status_code == 200:
                app_ms = float(r.headers.get("server-timing", "app;dur=nan").split("dur=")[1])
                out.append((t0, (t1 - t0) * 1000.0, app_ms))
                states[r.json()["state"]] += 1
            next_t += period


async def follow_events(base: str, transport_factory, token: str, until: float, stamps: list) -> None:
    """Record the arrival time of every ``status`` event on /api/events until ``until``."""
    import httpx

    async with httpx.AsyncClient(transport=transport_factory(), base_url=base,
                                 headers={"Authorization": f"Bearer {token}"}, timeout=None) as http:
        async with http.stream("GET", "/api/events") as r:
            event = None
            async for line in r.aiter_lines():
                if line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:") and event == "status":
                    stamps.append(time.perf_counter())
                if time.perf_counter() >= until:
                    return


def plot(samples: np.ndarray, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4))
    a.hist(samples[:, 1], bins=80, color="tab:blue")
    a.set_yscale("log")
    a.set_xlabel("GET /api/status latency, ms")
    a.set_ylabel("requests")
    a.axvline(20, color="tab:red", ls="--", label="target p99 20 ms")
    a.legend()
    b.plot(samples[:, 0] - samples[0, 0], samples[:, 1], ".", ms=2)
    b.set_xlabel("time, s")
    b.set_ylabel("latency, ms")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=10)
    ap.add_argument("--rate", type=float, default=50.0, help="polls per second per client")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--cycles", type=int, default=20)
    ap.add_argument("--tcp", action="store_true", help="poll over 127.0.0.1 instead of the Unix socket")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    args = ap.parse_args()
    import httpx
    from tqdm import tqdm

    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="dcb") as tmp:
        state = Path(tmp)
        cfg_path = portable_config(state / "sim.toml", overrides={
            "can": {"heartbeat_period_ms": 200, "heartbeat_timeout_factor": 10.0}})
        config = load_config(cfg_path)
        log = open(state / "daemon.log", "w+")
        with DaemonProcess(state, config=cfg_path, tcp_port=0 if args.tcp else None, log=log) as daemon:
            with DaemonClient(state, timeout_s=60) as c:
                with c.control_lock("bench api") as lock_id:
                    power_on(c, lock_id)
                    cal = c.post("/api/calibrate", {"correspondences": true_correspondences(config)},
                                 lock_id=lock_id)
                    started = c.post("/api/start", {"cycles": args.cycles}, lock_id=lock_id)
                info = c.get("/api/info")
            print(f"calibrated: rms {cal['rms_residual_mm']:.3f} mm; started cycle {started['cycle_id']} "
                  f"x{args.cycles}: {[s['pick'] + '->' + s['place'] for s in started['steps']]}")
            if args.tcp:
                base = f"http://127.0.0.1:{info['tcp_port']}"
                transport = httpx.AsyncHTTPTransport
            else:
                base = "http://localhost"
                transport = lambda: httpx.AsyncHTTPTransport(uds=str(state / "daemon.sock"))  # noqa: E731
            token = read_token(state / "tokens.json", "viewer")
            samples: list = []
            states: collections.Counter = collections.Counter()
            event_stamps: list = []

            async def run_all() -> None:
                until = time.perf_counter() + args.seconds
                tasks = [asyncio.create_task(poll(i, base, transport, token, args.rate, until, samples, states))
                         for i in range(args.clients)]
                tasks.append(asyncio.create_task(follow_events(base, transport, token, until, event_stamps)))
                with tqdm(total=int(args.seconds), unit="s", desc="polling") as bar:
                    while not all(t.done() for t in tasks):
                        await asyncio.sleep(1.0)
                        bar.update(1)
                await asyncio.gather(*tasks)

            asyncio.run(run_all())
            with DaemonClient(state) as c:
                final = c.status()
            code = daemon.terminate()
        log.close()
    lat = np.array(samples)
    if lat.size == 0:
        print("no answers")
        return 1
    ms = lat[:, 1]
    total = sum(states.values())
    busy = sum(n for s, n in states.items() if s in CYCLE_STATES)
    print(f"GET /api/status over {'127.0.0.1' if args.tcp else 'the Unix socket'}: {args.clients} clients x "
          f"{args.rate:g} Hz for {args.seconds:g} s: {len(ms)} answers ({len(ms) / args.seconds:.0f}/s)")
    print(f"latency ms: median {np.median(ms):.2f}  p95 {np.percentile(ms, 95):.2f}  "
          f"p99 {np.percentile(ms, 99):.2f}  max {ms.max():.2f}   (target p99 <= 20 ms)")
    inside = lat[:, 2][np.isfinite(lat[:, 2])]
    if inside.size:
        print(f"  of which inside the daemon's app (Server-Timing): median {np.median(inside):.2f}  "
              f"p95 {np.percentile(inside, 95):.2f}  p99 {np.percentile(inside, 99):.2f}  max {inside.max():.2f}")
    print(f"states while polling: " + ", ".join(f"{s} {100 * n / total:.0f}%" for s, n in states.most_common())
          + f"; in a cycle {100 * busy / total:.0f}%")
    if len(event_stamps) > 2:
        gaps = np.diff(event_stamps) * 1000.0
        print(f"/api/events (one subscriber meanwhile): {len(event_stamps) / args.seconds:.1f} status events/s; "
              f"gap ms median {np.median(gaps):.1f}  p95 {np.percentile(gaps, 95):.1f}  max {gaps.max():.1f}"
              f"   (target >= 10/s)")
    if final.get("fault"):
        print(f"fault: {final['fault']['kind']}: {final['fault']['text']}")
    print(f"after: {final['state']}, cycles done {final['counters']['cycles_done']}, steps done "
          f"{final['counters']['steps_done']}, failed {final['counters']['steps_failed']}; daemon exit {code}")
    png = args.out / "api_latency.png"
    plot(lat, png, f"{args.clients} clients x {args.rate:g} Hz, p99 {np.percentile(ms, 99):.1f} ms")
    print(f"wrote {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
