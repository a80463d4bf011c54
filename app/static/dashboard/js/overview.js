// The overview: GET /v1/overview every few seconds (computed from SQL, so any API process answers the same),
// as figures and two uPlot charts: the self-evolution curve (rolling SR against the experiences in the store)
// and the recent steps per second with their latency.

import { api } from "./api.js";
import { fmt, h, replace } from "./dom.js";

const EVERY_MS = 2000;
const COLORS = { sr: "#1f5fa8", spl: "#a34a00", osr: "#2a6e2a", steps: "#1f5fa8", p50: "#2a6e2a", p99: "#a34a00" };
let uplotReady = null;

/** uPlot is loaded on first use (it is not needed by the other views). */
export function loadUPlot() {
  if (!uplotReady) {
    uplotReady = new Promise((resolve, reject) => {
      const css = document.createElement("link");
      css.rel = "stylesheet";
      css.href = import.meta.resolve("/dashboard/static/vendor/uplot/uPlot.min.css");
      document.head.append(css);
      const script = document.createElement("script");
      script.src = import.meta.resolve("/dashboard/static/vendor/uplot/uPlot.iife.min.js");
      script.onload = () => resolve(window.uPlot);
      script.onerror = () => reject(new Error("the chart library did not load"));
      document.head.append(script);
    });
  }
  return uplotReady;
}

function card(label, value, detail) {
  return h("div", { class: "card" }, h("p", { class: "card-label" }, label), h("p", { class: "card-value" }, value), detail ? h("p", { class: "card-detail" }, detail) : null);
}

export function mount(root, ctx) {
  let gone = false;
  let timer = null;
  let evo = null;
  let load = null;
  const cards = h("div", { class: "cards", id: "overview-cards" });
  const updated = h("p", { class: "muted", role: "status" });
  const message = h("p", { class: "notice", role: "alert", hidden: true });
  const evoBox = h("div", { class: "chart", id: "evolution-chart" });
  const evoText = h("p", { id: "evolution-text" });
  const evoWindow = h("p", { class: "muted" });
  const evoTable = h("tbody");
  const loadBox = h("div", { class: "chart", id: "load-chart" });

  replace(
    root,
    h("h1", {}, "Overview"),
    updated,
    message,
    cards,
    h(
      "section",
      { class: "panel", "aria-labelledby": "evo-h" },
      h("h2", { id: "evo-h" }, "Self-evolution: rolling success against the experiences in the store"),
      evoWindow,
      evoText,
      evoBox,
      h(
        "details",
        {},
        h("summary", {}, "The latest points as a table"),
        h(
          "table",
          {},
          h("caption", { class: "visually-hidden" }, "Latest finished sessions with their rolling means"),
          h("thead", {}, h("tr", {}, ["Finished", "Session", "Experiences in store", "SR", "Rolling SR", "Rolling SPL", "Rolling OSR"].map((t) => h("th", { scope: "col" }, t)))),
          evoTable,
        ),
      ),
    ),
    h("section", { class: "panel", "aria-labelledby": "load-h" }, h("h2", { id: "load-h" }, "Recent steps"), loadBox),
  );

  function width(el) {
    return Math.max(320, Math.min(1100, el.clientWidth || 800));
  }

  async function drawCharts(o) {
    const uPlot = await loadUPlot();
    if (gone) return;
    const pts = o.evolution.points;
    const evoData = [pts.map((p) => p.experiences), pts.map((p) => 100 * p.rolling_sr), pts.map((p) => (p.rolling_spl === null ? null : 100 * p.rolling_spl)), pts.map((p) => (p.rolling_osr === null ? null : 100 * p.rolling_osr))];
    if (!evo) {
      evo = new uPlot(
        {
          width: width(evoBox),
          height: 280,
          scales: { x: { time: false }, y: { range: [0, 100] } },
          series: [
            { label: "experiences" },
            { label: "SR %", stroke: COLORS.sr, width: 2 },
            { label: "SPL %", stroke: COLORS.spl, width: 1.5 },
            { label: "OSR %", stroke: COLORS.osr, width: 1.5 },
          ],
          axes: [{ label: "experiences in the store", incrs: [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000] }, { label: "rolling mean (%)" }],
        },
        evoData,
        evoBox,
      );
    } else evo.setData(evoData);
    const b = o.series.buckets;
    const loadData = [b.map((x) => Date.parse(x.start) / 1000), b.map((x) => x.steps / o.series.bucket_s), b.map((x) => x.p50_ms), b.map((x) => x.p99_ms)];
    if (!load) {
      load = new uPlot(
        {
          width: width(loadBox),
          height: 220,
          scales: { ms: {} },
          series: [
            {},
            { label: "steps/s", stroke: COLORS.steps, width: 2 },
            { label: "p50 ms", stroke: COLORS.p50, width: 1.5, scale: "ms" },
            { label: "p99 ms", stroke: COLORS.p99, width: 1.5, scale: "ms" },
          ],
          axes: [{}, { label: "steps/s" }, { side: 1, scale: "ms", label: "step latency (ms)", grid: { show: false } }],
        },
        loadData,
        loadBox,
      );
    } else load.setData(loadData);
  }

  function draw(o) {
    const st = o.steps;
    replace(
      cards,
      card("Active robots", String(o.active_robots), `active sessions that stepped in the last ${fmt.num(o.window_s)} s`),
      card("Steps per second", fmt.num(st.per_s, 2), `${st.count} steps over ${fmt.num(st.span_s, 0)} s${st.sampled ? " (newest steps only)" : ""}`),
      card("Step latency p50 / p99", `${fmt.ms(st.latency_ms.p50)} / ${fmt.ms(st.latency_ms.p99)}`, "server_timing.total_ms"),
      card("Service overhead p50 / p99", `${fmt.ms(st.overhead_ms.p50)} / ${fmt.ms(st.overhead_ms.p99)}`, "total_ms − policy_ms"),
      card("Reflection backlog", String(o.reflection.backlog), `${o.reflection.queued} queued, ${o.reflection.running} running, ${o.reflection.failed} failed, ${o.reflection.done} done`),
      card("Experiences", String(o.experiences.total), `${o.experiences.active} active, ${o.experiences.quarantined} quarantined, ${o.experiences.archived} archived`),
      card("Sessions", String(o.sessions.total), `${o.sessions.active} active, ${o.sessions.stopped} stopped, ${o.sessions.finished} finished`),
    );
    const pts = o.evolution.points;
    const last = pts[pts.length - 1];
    evoWindow.textContent = `Each point is a finished session with metrics; SR, SPL and OSR are means over it and the ${o.evolution.window - 1} scored sessions before it; the x axis is the number of experiences in the store when it finished.`;
    evoText.textContent = last
      ? `Rolling SR ${fmt.pct(last.rolling_sr)} over the last ${last.n} scored sessions, with ${last.experiences} experiences in the store when the latest finished (${pts.length} points).`
      : "No finished session with metrics yet: the curve starts with the first one.";
    replace(
      evoTable,
      pts.slice(-20).reverse().map((p) =>
        h("tr", {}, h("td", {}, fmt.clock(p.finished_at)), h("td", {}, h("a", { href: `#/sessions/${encodeURIComponent(p.session_id)}` }, p.session_id)), h("td", {}, String(p.experiences)), h("td", {}, fmt.num(p.sr, 0)), h("td", {}, fmt.pct(p.rolling_sr)), h("td", {}, fmt.pct(p.rolling_spl)), h("td", {}, fmt.pct(p.rolling_osr))),
      ),
    );
    updated.textContent = `Computed by the server at ${fmt.clock(o.generated_at)} over the last ${fmt.num(o.window_s)} s; refreshed every ${EVERY_MS / 1000} s.`;
    drawCharts(o).catch((err) => {
      message.hidden = false;
      message.textContent = `The charts could not be drawn: ${err.message}`;
    });
  }

  async function tick() {
    timer = null;
    if (gone) return;
    if (!document.hidden) {
      try {
        const o = await api("/v1/overview?window_s=60");
        if (gone) return;
        message.hidden = true;
        draw(o);
      } catch (err) {
        message.hidden = false;
        message.textContent = err.message;
      }
    }
    if (!gone) timer = setTimeout(tick, EVERY_MS);
  }

  tick();
  return () => {
    gone = true;
    clearTimeout(timer);
    if (evo) evo.destroy();
    if (load) load.destroy();
  };
}
