"""Operator page figures in headless Chromium: page load, live update rate, animation frames.

Targets (issue 7): page load <= 1 s on loopback; live state >= 10 updates/s; the animation
smooth (no frame over 50 ms). Runs `deltacell daemon --sim` on a copy of config/ (or, with
--fake, the browser tests' stand-in cell behind the real API), loads the page --loads times
with the browser cache disabled, runs one cycle from the page, counts the status events the
page receives while it runs, then plays the plan's animation for --seconds and records every
requestAnimationFrame interval. Prints median / p95 / max and writes bench/out/gui.png.

    python3 bench/gui.py [--fake] [--loads 10] [--seconds 10]
"""
from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # the browser tests' launcher and stand-in cell

OUT = REPO / "bench" / "out"


def figures(name: str, values, unit: str, target: str = "") -> str:
    v = np.asarray(values, float)
    if not v.size:
        return f"{name}: no samples"
    return (f"{name}: median {np.median(v):.1f} {unit}, p95 {np.percentile(v, 95):.1f} {unit}, "
            f"max {v.max():.1f} {unit} (n={v.size}){'  target ' + target if target else ''}")


def start_daemon(tmp: Path):
    """`deltacell daemon --sim` on a copy of config/, calibrated from the sim truth; (proc, state, url)."""
    from test_gui_browser_daemon import calibrate_from_sim_truth

    shutil.copytree(REPO / "config", tmp / "config", ignore=shutil.ignore_patterns("*.tmp"))  # keeps a cached SVM model
    state = tmp / "state"
    state.mkdir()
    log = open(tmp / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "controller.cli", "daemon", "--sim", "--config",
                             str(tmp / "config" / "sim.toml"), "--state-dir", str(state), "--tcp-port", "0"],
                            stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    deadline = time.monotonic() + 180  # start-up takes a minute or more when the shared machine is loaded
    while not (state / "daemon.sock").exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"the daemon did not come up: {(tmp / 'daemon.log').read_text()[-1500:]}")
        time.sleep(0.1)
    calibrate_from_sim_truth(tmp / "config" / "sim.toml", state)
    return proc, state


def login_url(state: Path | None, served) -> str:
    if served is not None:
        return served.new_login_url()
    got = subprocess.run([sys.executable, "-m", "controller.cli", "gui", "--no-browser", "--state-dir", str(state)],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    if got.returncode != 0:
        raise SystemExit(f"deltacell gui: {got.stderr.strip()}")
    return got.stdout.strip().splitlines()[-1]


def measure_loads(page, url_of, n: int) -> tuple[list[float], list[float]]:
    """Per load: ms to the load event, and ms until the page shows live state."""
    from test_gui_browser import wait_for

    from tqdm import tqdm

    page.execute_cdp_cmd("Network.enable", {})
    page.execute_cdp_cmd("Network.setCacheDisabled", {"cacheDisabled": True})
    load_ms, live_ms = [], []
    for _ in tqdm(range(n), desc="page loads", leave=False):
        page.get("about:blank")
        page.get(url_of())
        wait_for(page, "window.__gui && window.__gui.link && window.__gui.link.link === 'live' && window.__gui.ready",
                 timeout=30, what="live")
        nav = page.execute_script("const e = performance.getEntriesByType('navigation')[0]; return e.loadEventEnd;")
        live = page.execute_script("return window.__gui.liveAt")
        load_ms.append(nav)
        live_ms.append(live)
    page.execute_cdp_cmd("Network.setCacheDisabled", {"cacheDisabled": False})
    return load_ms, live_ms


def run_cycle(page) -> list[float]:
    """Power on and run one cycle from the page; the status inter-arrival times (ms) meanwhile."""
    from test_gui_browser import click, wait_for

    page.execute_script("window.__arrivals = []; const h = window.__gui.link.h.onStatus;"
                        "window.__gui.link.h.onStatus = (s) => { window.__arrivals.push(performance.now()); h(s); };")
    click(page, "#btn-lock")
    for _ in range(3):
        if page.execute_script("return window.__gui.status.state") == "FAULT":
            wait_for(page, "!document.querySelector('#btn-reset').disabled", what="reset usable")
            click(page, "#btn-reset")
            wait_for(page, "window.__gui.status.state === 'DISABLED'", what="DISABLED")
        wait_for(page, "!document.querySelector('#btn-power').disabled", what="power usable")
        click(page, "#btn-power")
        st = wait_for(page, "['IDLE', 'FAULT'].includes(window.__gui.status.state) && window.__gui.status.state",
                      timeout=60, what="IDLE")
        if st != "IDLE":
            continue
        page.execute_script("window.__arrivals = []")
        # FD needs no trained SVM model; clicked in the page: a reconnect re-renders the radios
        page.execute_script("document.querySelector('input[name=\"method\"][value=\"fd\"]').click()")
        wait_for(page, "!document.querySelector('#btn-start').disabled", what="start usable")
        click(page, "#btn-start")
        # every state the page was told of: a cycle of the stand-in cell (2 s) can end between two polls
        wait_for(page, "window.__gui.seen.has('EXECUTE') || window.__gui.seen.has('FAULT')", timeout=60, what="started")
        st = wait_for(page, "['IDLE', 'FAULT', 'ESTOP'].includes(window.__gui.status.state) && window.__gui.status.state",
                      timeout=120, what="cycle end")
        if st == "IDLE":
            t = np.array(page.execute_script("return window.__arrivals"))
            return list(np.diff(t))
    raise SystemExit("the simulated cell faulted three times in a row")


#: Installed in the page before the animation: long tasks, long animation frames (with the
#: scripts that ran in them) and the time the page spends handling each live message.
OBSERVE_JS = """
const P = window.__perf = {longtasks: [], loaf: [], handled: []};
const keep = (type, push) => { try { new PerformanceObserver((l) => l.getEntries().forEach(push)).observe({type}); }
                               catch (e) { P[type + '_error'] = String(e); } };
keep('longtask', (e) => P.longtasks.push({start: e.startTime, dur: e.duration}));
keep('long-animation-frame', (e) => P.loaf.push({start: e.startTime, dur: e.duration, blocking: e.blockingDuration,
  render: e.renderStart, style: e.styleAndLayoutStart,
  scripts: e.scripts.map((x) => ({what: (x.invoker || x.invokerType) + ' ' + (x.sourceFunctionName || '')
    + ' ' + (x.sourceURL || '').split('/').pop() + ':' + x.sourceCharPosition, start: x.startTime, dur: x.duration,
    layout: x.forcedStyleAndLayoutDuration}))}));
const wrap = (obj, key, kind) => { const f = obj[key]; obj[key] = function (...a) {
  const t = performance.now(); try { return f.apply(this, a); } finally {
    P.handled.push({kind: kind === 'event' ? 'event ' + a[0] : kind, start: t, dur: performance.now() - t}); } }; };
wrap(window.__gui.link.h, 'onStatus', 'status');
wrap(window.__gui.link.h, 'onEvent', 'event');
"""


def measure_animation(page, seconds: float) -> dict:
    """Play the plan's animation for ``seconds``; the rAF intervals and what ran meanwhile."""
    from test_gui_browser import click, wait_for

    wait_for(page, "!!(window.__gui.tr && window.__gui.scene)", what="plan shown")
    page.execute_script(OBSERVE_JS)
    page.execute_script("window.__gui.playback.frames.reset()")
    click(page, "#btn-play")
    time.sleep(seconds)
    click(page, "#btn-play")
    time.sleep(0.3)  # let the observers deliver the last entries
    return page.execute_script(
        "const f = window.__gui.playback.frames; const s = window.__gui.scene;"
        "return {intervals: f.intervals, at: f.at, work: f.work, drew: f.drew, perf: window.__perf,"
        " pixels: s ? s.renderer.domElement.width * s.renderer.domElement.height : null, resizes: s ? s.resizes || 0 : null};")


CONTROL_JS = """
const done = arguments[arguments.length - 1];
const out = []; let last = null; const t0 = performance.now();
function f(now) { if (last !== null) out.push(now - last); last = now;
  if (now - t0 < arguments[0] * 1000) requestAnimationFrame(f); else done(out); }
requestAnimationFrame(f);
"""


def measure_control(page, seconds: float) -> list[float]:
    """rAF intervals (ms) of an empty page in the same browser: what the machine alone imposes now."""
    page.get("data:text/html,<title>control</title><p>control")
    return page.execute_async_script(CONTROL_JS.replace("arguments[0]", str(float(seconds))))


def view_intervals(anim: dict) -> list[float]:
    """Intervals (ms) between the frames that drew the 3D view (the view's own pace)."""
    at = [t for t, drew in zip(anim["at"], anim.get("drew") or []) if drew]
    return list(np.diff(at)) if len(at) > 1 else []


def long_frames(anim: dict, limit_ms: float = 50.0) -> list[dict]:
    """Every frame interval over ``limit_ms``: when it ended, the page's own frame work, and the
    long animation frames / live messages / long tasks that overlapped it."""
    out = []
    perf = anim["perf"]
    for k, (dt, end) in enumerate(zip(anim["intervals"], anim["at"])):
        if dt <= limit_ms:
            continue
        begin = end - dt
        over = lambda e: e["start"] < end and e["start"] + e["dur"] > begin  # noqa: E731
        scripts = [x for lf in perf["loaf"] if over(lf) for x in lf["scripts"] if x["dur"] >= 1]
        handled = [h for h in perf["handled"] if over(h)]
        out.append({"frame": k, "interval_ms": dt, "own_work_ms": anim["work"][k - 1] if k >= 1 else None,
                    "long_tasks_ms": [round(t["dur"]) for t in perf["longtasks"] if over(t)],
                    "loaf_ms": [round(lf["dur"]) for lf in perf["loaf"] if over(lf)],
                    "scripts": [f"{x['what']} {x['dur']:.0f} ms" for x in scripts],
                    "messages": len(handled), "messages_ms": sum(h["dur"] for h in handled)})
    return out


def report_long_frames(anim: dict) -> None:
    perf = anim["perf"]
    work = np.asarray(anim["work"], float)
    handled = np.asarray([h["dur"] for h in perf["handled"]], float)
    print(f"3D view: {anim['pixels']} px at the end, {anim['resizes']} resolution changes; "
          + figures("page's own work per frame", work, "ms"))
    print(figures("live message handling", handled, "ms") + f" ({handled.size} messages)")
    print(f"long tasks (> 50 ms on the main thread): {len(perf['longtasks'])}"
          + (f", durations {sorted(round(t['dur']) for t in perf['longtasks'])}" if perf["longtasks"] else "")
          + f"; long animation frames: {len(perf['loaf'])}")
    for e in ("longtask_error", "long-animation-frame_error"):
        if e in perf:
            print(f"  observer {e}: {perf[e]}")
    for lf in long_frames(anim):
        print(f"  long frame #{lf['frame']}: {lf['interval_ms']:.1f} ms, page's work in the frame ending it "
              f"{lf['own_work_ms'] or 0:.1f} ms, {lf['messages']} live messages ({lf['messages_ms']:.1f} ms), "
              f"long tasks {lf['long_tasks_ms']}, long animation frames {lf['loaf_ms']}"
              + (f", scripts: {'; '.join(lf['scripts'][:6])}" if lf["scripts"] else ", no script >= 1 ms ran"))


def plot(load_ms, live_ms, gaps_ms, frames_ms, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    ax[0].plot(load_ms, "o-", label="load event")
    ax[0].plot(live_ms, "s-", label="live state shown")
    ax[0].axhline(1000, color="r", ls="--", label="target 1 s")
    ax[0].set(title="page load (cache disabled)", xlabel="load #", ylabel="ms")
    ax[0].legend()
    ax[1].hist(gaps_ms, bins=40)
    ax[1].axvline(100, color="r", ls="--", label="10 updates/s")
    ax[1].set(title="live status: time between updates", xlabel="ms", ylabel="count")
    ax[1].legend()
    ax[2].plot(frames_ms, lw=0.7)
    ax[2].axhline(50, color="r", ls="--", label="50 ms")
    ax[2].set(title="animation: requestAnimationFrame intervals", xlabel="frame", ylabel="ms")
    ax[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fake", action="store_true", help="the browser tests' stand-in cell instead of the sim daemon")
    ap.add_argument("--loads", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()

    from test_gui_browser import launch_chromium

    OUT.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="deltacell-bench-gui-"))
    proc = served = state = None
    if args.fake:
        from test_gui_browser_fake_cell import FakeGuiCell, serve_gui

        served = serve_gui(FakeGuiCell())
        subject = "stand-in cell behind the real API"
    else:
        proc, state = start_daemon(tmp)
        subject = "deltacell daemon --sim"
    page = launch_chromium()
    try:
        page.set_script_timeout(30)
        load_ms, live_ms = measure_loads(page, lambda: login_url(state, served), args.loads)
        gaps = run_cycle(page)
        anim = measure_animation(page, args.seconds)
        frames = anim["intervals"]
        control = measure_control(page, min(args.seconds, 5.0))
    finally:
        page.quit()
        if served is not None:
            served.close()
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=20)
    rate = 1000.0 / np.mean(gaps) if gaps else 0.0
    print(f"operator page on {subject}, headless Chromium (SwiftShader WebGL), loopback; "
          f"load average {Path('/proc/loadavg').read_text().split()[0]}")
    print(figures("page load (load event)", load_ms, "ms", "<= 1000 ms"))
    print(figures("page load to live state shown", live_ms, "ms", "<= 1000 ms"))
    print(figures("live status: time between updates during a cycle", gaps, "ms"))
    print(f"live status rate during a cycle: {rate:.1f} updates/s  target >= 10")
    print(figures("animation frame interval", frames, "ms", "every frame <= 50 ms"))
    print(f"animation frames over 50 ms: {int(np.sum(np.asarray(frames) > 50))} of {len(frames)}")
    views = view_intervals(anim)
    print(figures("3D view: interval between frames that drew it", views, "ms")
          + f"; over 50 ms: {int(np.sum(np.asarray(views) > 50))}")
    print(figures("control, an empty page right after (the machine's own jitter)", control, "ms")
          + f"; over 50 ms: {int(np.sum(np.asarray(control) > 50))} of {len(control)}")
    report_long_frames(anim)
    plot(load_ms, live_ms, gaps, frames, OUT / "gui.png")
    print(f"wrote {OUT / 'gui.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
