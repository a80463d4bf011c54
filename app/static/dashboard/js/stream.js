// A WebSocket stream that survives drops: it reconnects with the position it reached (`after_seq` of a session
// stream, `after_id` of the global one), so the replay fills the gap; the caller skips what it already has.
// Messages are handed over in batches, at most once per animation frame.

import { getKey } from "./api.js";
import { frameBatcher } from "./dom.js";

const REFUSED = { 4401: "bad key", 4403: "wrong role", 4404: "not found" };

export class LiveStream {
  /**
   * path: "/v1/events" or "/v1/sessions/{id}/events"; resume(): the query parameters to reconnect with;
   * onBatch(messages): called once per frame with what arrived; onState(state, text): "connecting", "live",
   * "reconnecting" or "refused"; probe(): after a refused handshake, a REST call that says why (a sentence)
   * or null when the cause was not the key or the session (then the stream retries).
   */
  constructor({ path, resume, onBatch, onState, probe }) {
    this.path = path;
    this.resume = resume;
    this.onBatch = onBatch;
    this.onState = onState || (() => {});
    this.probe = probe || (async () => null);
    this.buffer = [];
    this.retries = 0;
    this.stopped = false;
    this.ws = null;
    this.timer = null;
    this.flush = frameBatcher(() => {
      if (this.buffer.length) this.onBatch(this.buffer.splice(0));
    });
  }

  url() {
    const params = new URLSearchParams();
    for (const [k, v] of Object.entries(this.resume() || {})) if (v !== null && v !== undefined) params.set(k, v);
    const key = getKey();
    if (key) params.set("token", key);
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const q = params.toString();
    return `${scheme}://${location.host}${this.path}${q ? `?${q}` : ""}`;
  }

  start() {
    this.stopped = false;
    this.connect();
    return this;
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close(1000, "page left");
    this.ws = null;
  }

  /** Close and reconnect at once from the current position (e.g. to fill a gap). */
  restart() {
    if (this.ws) {
      const old = this.ws;
      this.ws = null;
      old.onclose = null;
      old.onmessage = null;
      old.close(1000, "restart");
    }
    this.connect();
  }

  connect() {
    if (this.stopped) return;
    this.onState("connecting", this.retries ? "Reconnecting…" : "Connecting…");
    const ws = new WebSocket(this.url());
    let opened = false;
    this.ws = ws;
    ws.onopen = () => {
      opened = true;
      this.retries = 0;
      this.onState("live", "Live");
    };
    ws.onmessage = (ev) => {
      try {
        this.buffer.push(JSON.parse(ev.data));
      } catch {
        return;
      }
      this.flush();
    };
    ws.onclose = async (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      if (this.buffer.length) this.onBatch(this.buffer.splice(0));
      if (this.stopped) return;
      if (REFUSED[ev.code]) {
        this.onState("refused", ev.reason || `The stream was refused (${REFUSED[ev.code]}).`);
        return;
      }
      if (!opened) {
        // A browser sees a handshake refused by the server only as a failed connection (uvicorn answers the
        // upgrade with HTTP 403): ask the REST API what is wrong with the key or the session.
        const why = await this.probe();
        if (why) {
          this.onState("refused", why);
          return;
        }
      }
      if (ev.code === 1013) {
        this.onState("reconnecting", "The stream fell behind; catching up from where it stopped…");
        this.timer = setTimeout(() => this.connect(), 100);
        return;
      }
      const delay = Math.min(10_000, 500 * 2 ** this.retries);
      this.retries += 1;
      this.onState("reconnecting", `Connection lost; reconnecting in ${Math.round(delay / 1000) || 1} s…`);
      this.timer = setTimeout(() => this.connect(), delay);
    };
  }
}
