// The control lock as the page holds it: taken on "Take control", renewed every third of
// its lease, dropped when the daemon says it is gone (expired, restarted, released).

export class ControlLock {
  /** @param {import('./api.js').Api} api  @param {(err) => void} onLost */
  constructor(api, onLost) {
    this.api = api;
    this.onLost = onLost;
    this.timer = null;
  }

  get held() { return !!this.api.lockId; }

  async take(holder = "gui") {
    const lease = await this.api.takeLock(holder);
    clearInterval(this.timer);
    this.timer = setInterval(() => this.renew(), Math.max(200, ((lease.lease_s || 5) * 1000) / 3));
    return lease;
  }

  async renew() {
    try {
      await this.api.renewLock();
    } catch (err) {
      this.forget();
      this.onLost(err);
    }
  }

  async release() {
    clearInterval(this.timer);
    await this.api.releaseLock();
  }

  /** Drop the lock id without asking the daemon (it no longer knows it). */
  forget() {
    clearInterval(this.timer);
    this.api.lockId = null;
  }
}
