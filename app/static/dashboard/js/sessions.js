// Sessions, live: a snapshot from GET /v1/overview/sessions (newest first), then WS /v1/events from the
// snapshot's latest event id, so nothing falls between the two. Events update a bounded model at once; the
// table is redrawn at most once per animation frame, only the rows that changed.

import { ApiError, api, explain, query } from "./api.js";
import { LiveStream } from "./stream.js";
import { announce, fmt, frameBatcher, h, replace } from "./dom.js";

const PAGE = 50; // rows per page of the table
const KEEP = 300; // sessions kept in memory at most (the oldest are dropped)
const DETAILS_EVERY_MS = 1000; // new sessions' robot/key are fetched in one request at most this often
const STATUS_FILTERS = [
  ["all", "All"],
  ["active", "Active"],
  ["stopped", "Stopped"],
  ["finished", "Finished"],
  ["failed", "Failed"],
];

export function isFailed(s) {
  return s.status === "finished" && (s.metrics?.sr === 0 || s.feedback?.success === false);
}

function matches(s, filter) {
  if (filter.environment && s.environment_id !== filter.environment) return false;
  if (filter.status === "all") return true;
  if (filter.status === "failed") return isFailed(s);
  return s.status === filter.status;
}

function robotOf(s) {
  const robot = s.metadata && typeof s.metadata.robot === "string" ? s.metadata.robot : null;
  return [robot, s.created_by].filter(Boolean).join(" · ") || "–";
}

function metricsText(m) {
  if (!m) return "–";
  const parts = [];
  if (m.sr !== undefined) parts.push(`SR ${fmt.num(m.sr, 0)}`);
  if (m.spl !== undefined) parts.push(`SPL ${fmt.num(m.spl, 2)}`);
  if (m.ne !== undefined) parts.push(`NE ${fmt.num(m.ne, 1)} m`);
  return parts.join(" · ") || "–";
}

function reflectionText(s) {
  const job = s.reflection_job;
  if (!job) return s.status === "finished" ? "off" : "–";
  if (job.status === "done") return `done (${job.experience_ids.length} exp.)`;
  if (job.status === "failed") return "failed";
  return job.status;
}

// [heading, the cell's text (also what decides whether it changed), how to build it when it is not plain text]
const COLUMNS = [
  ["Session", (s) => `${s.instruction}\n${s.id}`, (s) => [h("a", { href: `#/sessions/${encodeURIComponent(s.id)}` }, fmt.short(s.instruction, 80)), h("span", { class: "id" }, s.id)]],
  ["Robot / key", robotOf],
  ["Environment", (s) => s.environment_id || "–"],
  ["Status", (s) => (isFailed(s) ? "failed" : s.status), (s, text) => h("span", { class: `badge ${text}` }, text)],
  ["Steps", (s) => String(s.step_count)],
  ["Current action", (s) => (s.current ? `step ${s.current.step_index}: ${fmt.action(s.current.action)}` : "–")],
  ["Metrics", (s) => metricsText(s.metrics)],
  ["Reflection", reflectionText],
  ["Started", (s) => fmt.clock(s.created_at)],
];

export function mount(root, ctx) {
  const model = new Map();
  const rows = new Map();
  const dirty = new Set();
  const wanted = new Set(); // session ids whose summary should be (re)read: new ones, or after a gap
  let filter = { status: "all", environment: "" };
  let shown = PAGE;
  let lastId = 0;
  let cursor = null;
  let stream = null;
  let detailsTimer = null;
  let gone = false;

  const state = h("p", { class: "stream-state", role: "status" }, "Loading sessions…");
  const statusButtons = STATUS_FILTERS.map(([value, label]) =>
    h(
      "button",
      { type: "button", "aria-pressed": String(value === filter.status), dataset: { value }, onclick: () => setStatus(value) },
      label,
    ),
  );
  const envSelect = h("select", { id: "env-filter", onchange: () => setEnvironment(envSelect.value) }, h("option", { value: "" }, "All environments"));
  const tbody = h("tbody");
  const count = h("p", { class: "muted", id: "sessions-count" });
  const more = h("button", { type: "button", onclick: () => showMore() }, "Show more");
  const older = h("button", { type: "button", onclick: () => loadOlder() }, "Load older sessions");
  const error = h("p", { class: "notice", role: "alert", hidden: true });

  replace(
    root,
    h("h1", {}, "Sessions"),
    state,
    h(
      "div",
      { class: "filter-bar", role: "group", "aria-label": "Filter sessions" },
      h("div", { role: "group", "aria-label": "Status", class: "chips" }, statusButtons),
      h("label", { for: "env-filter" }, "Environment"),
      envSelect,
    ),
    error,
    h(
      "div",
      { class: "table-wrap" },
      h(
        "table",
        { class: "sessions", id: "sessions-table" },
        h("caption", { class: "visually-hidden" }, "Sessions, newest first"),
        h("thead", {}, h("tr", {}, COLUMNS.map(([label]) => h("th", { scope: "col" }, label)))),
        tbody,
      ),
    ),
    count,
    h("div", { class: "actions" }, more, older),
  );

  const render = frameBatcher(draw);

  function visible() {
    return [...model.values()]
      .filter((s) => matches(s, filter))
      .sort((a, b) => (a.created_at < b.created_at ? 1 : a.created_at > b.created_at ? -1 : a.id < b.id ? 1 : -1));
  }

  function rowFor(s) {
    let row = rows.get(s.id);
    if (!row) {
      const cells = COLUMNS.map(() => h("td"));
      row = { tr: h("tr", { dataset: { session: s.id } }, cells), cells, texts: COLUMNS.map(() => null), drawn: false };
      rows.set(s.id, row);
    }
    if (!row.drawn || dirty.has(s.id)) {
      COLUMNS.forEach(([, text, build], i) => {
        const t = text(s);
        if (t === row.texts[i]) return; // only the cells that changed are touched
        row.texts[i] = t;
        if (build) replace(row.cells[i], build(s, t));
        else row.cells[i].textContent = t;
      });
      row.tr.dataset.status = s.status;
      row.drawn = true;
    }
    return row.tr;
  }

  function draw() {
    if (gone) return;
    const list = visible();
    const page = list.slice(0, shown);
    const trs = page.map(rowFor);
    const current = [...tbody.children];
    if (current.length !== trs.length || current.some((tr, i) => tr !== trs[i])) tbody.replaceChildren(...trs);
    const keep = new Set(page.map((s) => s.id));
    for (const id of rows.keys()) if (!keep.has(id)) rows.delete(id);
    dirty.clear();
    count.textContent = list.length
      ? `Showing ${page.length} of ${list.length} sessions held by this page (at most ${KEEP}, newest first).`
      : "No sessions match these filters yet; new ones appear here as robots start them.";
    more.hidden = page.length >= list.length;
    older.hidden = !cursor;
    const envs = new Set([...model.values()].map((s) => s.environment_id).filter(Boolean));
    if (filter.environment) envs.add(filter.environment);
    const have = new Set([...envSelect.options].map((o) => o.value));
    for (const env of [...envs].sort()) if (!have.has(env)) envSelect.append(h("option", { value: env }, env));
  }

  function evict() {
    if (model.size <= KEEP) return;
    const byAge = [...model.values()].sort((a, b) => (a.created_at < b.created_at ? -1 : 1));
    for (const s of byAge.slice(0, model.size - KEEP)) model.delete(s.id);
  }

  function merge(summary) {
    const have = model.get(summary.id);
    if (!have || summary.last_seq >= have.last_seq) model.set(summary.id, summary);
    else Object.assign(have, { created_by: summary.created_by, metadata: summary.metadata, feedback: summary.feedback, reference_path: summary.reference_path });
    dirty.add(summary.id);
  }

  function apply(m) {
    if (m.id > lastId) lastId = m.id;
    let s = model.get(m.session_id);
    if (!s) {
      if (m.type !== "session.created") {
        wanted.add(m.session_id);
        return;
      }
      const d = m.data;
      s = {
        id: m.session_id, status: "active", instruction: d.instruction, environment_id: d.environment_id,
        external_id: d.external_id, metadata: {}, created_by: null, step_count: 0, last_seq: 0, current: null,
        metrics: null, reference_path: null, feedback: null, reflection_job: null, created_at: m.ts,
        updated_at: m.ts, finished_at: null,
      };
      model.set(s.id, s);
      wanted.add(s.id);
    }
    if (m.seq <= s.last_seq) return; // already applied (a replay after a reconnect)
    if (m.seq > s.last_seq + 1) wanted.add(s.id); // a gap: read the session again
    s.last_seq = m.seq;
    s.updated_at = m.ts;
    const d = m.data || {};
    switch (m.type) {
      case "step.decided":
        s.step_count = Math.max(s.step_count, d.step_index + 1);
        s.current = { step_index: d.step_index, viewpoint_id: d.viewpoint_id, action: d.action, done: d.done, at: m.ts };
        break;
      case "session.stopped":
        if (s.status === "active") s.status = "stopped";
        break;
      case "session.finished":
        s.status = "finished";
        s.finished_at = m.ts;
        s.metrics = d.metrics;
        s.feedback = d.feedback;
        s.reflection_job = d.reflection_job_id
          ? { id: d.reflection_job_id, status: "queued", attempts: 0, error: null, experience_ids: [] }
          : null;
        break;
      case "reflection.started":
        if (s.reflection_job) Object.assign(s.reflection_job, { status: "running", attempts: d.attempt });
        break;
      case "reflection.done":
        if (s.reflection_job) Object.assign(s.reflection_job, { status: "done", experience_ids: d.experience_ids });
        break;
      case "reflection.failed":
        if (s.reflection_job) Object.assign(s.reflection_job, { status: "failed", error: d.error });
        break;
      default:
        break;
    }
    dirty.add(s.id);
  }

  function onBatch(messages) {
    for (const m of messages) apply(m);
    evict();
    scheduleDetails();
    render();
  }

  function scheduleDetails() {
    if (!wanted.size || detailsTimer || gone) return;
    detailsTimer = setTimeout(async () => {
      const ids = [...wanted].slice(0, 100);
      ids.forEach((id) => wanted.delete(id));
      try {
        const page = await api(`/v1/overview/sessions${query({ session_id: ids, limit: 100 })}`);
        page.items.forEach(merge);
        evict();
        render();
      } catch (err) {
        ids.forEach((id) => wanted.add(id));
        showError(err);
      }
      detailsTimer = null;
      scheduleDetails();
    }, DETAILS_EVERY_MS);
  }

  function showError(err) {
    error.hidden = false;
    error.textContent = err.message || String(err);
  }

  async function snapshot(append = false) {
    const params = { limit: PAGE, environment_id: filter.environment, cursor: append ? cursor : null };
    if (["active", "stopped", "finished"].includes(filter.status)) params.status = filter.status;
    if (filter.status === "failed") params.outcome = "failed";
    try {
      const page = await api(`/v1/overview/sessions${query(params)}`);
      if (gone) return;
      error.hidden = true;
      page.items.forEach(merge);
      cursor = page.next_cursor;
      if (!stream) {
        lastId = page.latest_event_id;
        stream = new LiveStream({
          path: "/v1/events",
          resume: () => ({ after_id: lastId }),
          onBatch,
          onState: (_kind, text) => (state.textContent = `Stream: ${text}`),
          probe: async () => {
            try {
              await api("/v1/overview/sessions?limit=1");
              return null;
            } catch (err) {
              return err instanceof ApiError && [401, 403].includes(err.status) ? err.message : null;
            }
          },
        }).start();
      }
      evict();
      render();
    } catch (err) {
      state.textContent = "Stream: not started";
      showError(err instanceof ApiError ? err : new Error(explain(0)));
    }
  }

  function setStatus(value) {
    filter = { ...filter, status: value };
    shown = PAGE;
    statusButtons.forEach((b) => b.setAttribute("aria-pressed", String(b.dataset.value === value)));
    announce(`Showing ${value} sessions`);
    snapshot();
    render();
  }

  function setEnvironment(value) {
    filter = { ...filter, environment: value };
    shown = PAGE;
    snapshot();
    render();
  }

  function showMore() {
    shown += PAGE;
    render();
  }

  function loadOlder() {
    if (cursor) snapshot(true);
  }

  snapshot();
  return () => {
    gone = true;
    if (stream) stream.stop();
    clearTimeout(detailsTimer);
  };
}
