// Live state from the daemon's server-sent events (/api/events), with a watchdog:
// the page always knows whether it is live, has lost the daemon, has lost its session,
// or is talking to a daemon that restarted, and reconnects by itself.

/** Connection states shown in the banner. */
export const LINK = Object.freeze({
  CONNECTING: "connecting",
  LIVE: "live",
  LOST: "lost", // the daemon cannot be reached (down, restarting, network)
  EXPIRED: "expired", // 401: the session cookie is missing, expired or was revoked
});

/** The identity of one daemon run, used to notice a restart (first key present wins). */
export function daemonInstance(status) {
  if (!status) return null;
  for (const key of ["instance", "daemon_id", "boot_id", "started_at"]) {
    if (status[key] !== undefined && status[key] !== null) return String(status[key]);
    if (status.daemon && status.daemon[key] !== undefined) return String(status.daemon[key]);
  }
  return null;
}

/** Events the daemon may send besides "status"; each arrives as JSON. */
export const EVENT_KINDS = ["status", "transition", "log", "cycle", "acquisition", "plan", "fault", "points"];

export class LiveLink {
  /**
   * @param {import('./api.js').Api} api
   * @param {{onStatus, onEvent, onLink, onRestart}} handlers
   */
  constructor(api, handlers, { staleMs = 2500, retryMs = 700, sessionCheckMs = 3000 } = {}) {
    this.api = api;
    this.h = handlers;
    this.staleMs = staleMs;
    this.sessionCheckMs = sessionCheckMs;
    this.retryMs = retryMs;
    this.source = null;
    this.link = null;
    this.instance = null;
    this.lastSeq = null;
    this.lastEventAt = 0;
    this.updates = []; // arrival times (ms) of the last status updates, for the rate readout
    this.timer = null;
    this.stopped = false;
  }

  start() {
    this.setLink(LINK.CONNECTING, "connecting to the daemon…");
    this.probe();
    this.watchdog = setInterval(() => this.checkStale(), 500);
    // an open event stream outlives the session it was opened with: ask now and then
    this.sessionTimer = setInterval(() => this.checkSession(), this.sessionCheckMs);
  }

  async checkSession() {
    if (this.link !== LINK.LIVE) return;
    try {
      await this.api.whoami();
    } catch (err) {
      if (err.sessionExpired && this.link === LINK.LIVE) {
        if (this.source) this.source.close();
        this.source = null;
        this.probe();
      }
    }
  }

  stop() {
    this.stopped = true;
    clearInterval(this.watchdog);
    clearInterval(this.sessionTimer);
    clearTimeout(this.timer);
    if (this.source) this.source.close();
  }

  setLink(link, text) {
    if (this.link === link && this.linkText === text) return;
    this.link = link;
    this.linkText = text;
    this.h.onLink?.(link, text);
  }

  /** Updates per second over the last two seconds. */
  rateHz(now = performance.now()) {
    const recent = this.updates.filter((t) => now - t < 2000);
    this.updates = recent;
    return recent.length / 2;
  }

  /** Classify the daemon's condition with one status request, then (re)open the stream. */
  async probe() {
    if (this.stopped) return;
    clearTimeout(this.timer);
    try {
      const status = await this.api.status();
      this.acceptStatus(status);
      this.openStream();
    } catch (err) {
      if (err.sessionExpired) {
        this.setLink(LINK.EXPIRED, "Your session has expired or is not valid. Run `deltacell gui` and open the link it prints; this page will pick the new session up by itself.");
        this.timer = setTimeout(() => this.probe(), 2000);
      } else {
        this.setLink(LINK.LOST, `Connection to the daemon lost (${err.message}). Retrying…`);
        this.timer = setTimeout(() => this.probe(), this.retryMs);
      }
    }
  }

  openStream() {
    if (this.source) this.source.close();
    const src = new EventSource(this.api.url("/api/events"), { withCredentials: true });
    this.source = src;
    this.lastEventAt = performance.now();
    const handle = (kind) => (ev) => {
      if (src !== this.source) return;
      this.lastEventAt = performance.now();
      let data;
      try { data = JSON.parse(ev.data); } catch { return; }
      if (kind === "status" || (kind === "message" && data && data.state)) this.acceptStatus(data);
      else this.h.onEvent?.(kind, data);
    };
    src.onmessage = handle("message");
    for (const kind of EVENT_KINDS) src.addEventListener(kind, handle(kind));
    src.addEventListener("ping", () => { this.lastEventAt = performance.now(); });
    src.onerror = () => {
      if (src !== this.source) return;
      src.close();
      this.source = null;
      this.setLink(LINK.LOST, "Connection to the daemon lost. Retrying…");
      this.timer = setTimeout(() => this.probe(), this.retryMs);
    };
  }

  acceptStatus(status) {
    const now = performance.now();
    this.lastEventAt = now;
    this.updates.push(now);
    const inst = daemonInstance(status);
    // a new daemon run: another instance id, or (without one) a status sequence that went back
    const restarted = inst !== null ? this.instance !== null && inst !== this.instance
      : typeof status.seq === "number" && this.lastSeq !== null && status.seq < this.lastSeq;
    if (restarted) this.h.onRestart?.(status);
    if (inst !== null) this.instance = inst;
    if (typeof status.seq === "number") this.lastSeq = status.seq;
    this.setLink(LINK.LIVE, "live");
    this.h.onStatus?.(status);
  }

  checkStale() {
    if (this.link !== LINK.LIVE || !this.source) return;
    if (performance.now() - this.lastEventAt > this.staleMs) {
      this.source.close();
      this.source = null;
      this.setLink(LINK.LOST, "No news from the daemon for a while: connection lost. Retrying…");
      this.probe();
    }
  }
}
