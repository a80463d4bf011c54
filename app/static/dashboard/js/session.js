// One session: the map as it grows, each step's thinking / planning / action, the retrieved experiences, the
// reflection and what it wrote, the metrics. Steps come from WS /v1/sessions/{id}/events, replayed from
// after_seq=0 and then live; a dropped connection resumes from the last seq (no gap, no duplicate).

import { ApiError, api } from "./api.js";
import { LiveStream } from "./stream.js";
import { drawMap, layout } from "./map.js";
import { facts, fmt, frameBatcher, h, replace } from "./dom.js";
import { lessonsList, metricsTable, revisedBlock } from "./records.js";

const MAP_EVERY_MS = 400; // the map endpoint is read at most this often while steps arrive
export function mount(root, ctx, sessionId) {
  let gone = false;
  let stream = null;
  let lastSeq = 0;
  let session = null;
  let summary = null;
  let env = null; // {positions: Map, edges}
  let map = null; // the last GET .../map
  let mapTimer = null;
  let mapStale = false;
  const steps = []; // step.decided data by step_index
  let selected = null; // the step shown on the map; null = follow the latest
  const reflection = { jobId: null, status: null, attempt: 0, error: null, ids: [], experiences: new Map() };
  let drawnSteps = 0;
  const reading = new Set();

  const state = h("p", { class: "stream-state", role: "status" }, "Loading…");
  const head = h("div", { class: "session-head" });
  const mapBox = h("div", { class: "map-box" });
  const slider = h("input", { type: "range", id: "step-slider", min: "0", max: "0", value: "0", step: "1", disabled: true, oninput: () => select(Number(slider.value)) });
  const sliderOut = h("output", { for: "step-slider", id: "step-out" });
  const followBox = h("input", { type: "checkbox", id: "follow", checked: true, onchange: () => { if (followBox.checked) select(null); } });
  const orderList = h("ol", { class: "visit-order", id: "visit-order" });
  const frontierText = h("p", { class: "muted", id: "frontier" });
  const stepList = h("ol", { class: "steps", id: "steps" });
  const retrieved = h("div", { id: "retrieved" });
  const reflectionBox = h("div", { id: "reflection", "aria-live": "polite" });
  const metricsBox = h("div", { id: "metrics" });
  const error = h("p", { class: "notice", role: "alert", hidden: true });

  replace(
    root,
    h("p", {}, h("a", { href: "#/sessions" }, "← All sessions")),
    h("h1", {}, "Session ", h("span", { class: "id" }, sessionId)),
    state,
    error,
    head,
    h(
      "div",
      { class: "session-grid" },
      h(
        "section",
        { class: "panel", "aria-labelledby": "map-h" },
        h("h2", { id: "map-h" }, "Verbal topological map"),
        mapBox,
        h(
          "div",
          { class: "slider" },
          h("label", { for: "step-slider" }, "Step shown"),
          slider,
          sliderOut,
          h("span", { class: "follow" }, followBox, h("label", { for: "follow" }, "Follow the latest step")),
        ),
        h(
          "ul",
          { class: "legend", "aria-label": "Legend" },
          h("li", { class: "lg-visited" }, "visited (step number)"),
          h("li", { class: "lg-current" }, "current place"),
          h("li", { class: "lg-frontier" }, "seen, not visited (frontier)"),
          h("li", { class: "lg-route" }, "route taken"),
          h("li", { class: "lg-reference" }, "reference path (shown after finish)"),
          h("li", { class: "lg-wrong" }, "first wrong step (reflection)"),
        ),
        h("h3", {}, "Visited places in order"),
        orderList,
        frontierText,
      ),
      h("section", { class: "panel", "aria-labelledby": "steps-h" }, h("h2", { id: "steps-h" }, "Steps"), stepList),
    ),
    h("section", { class: "panel", "aria-labelledby": "ret-h" }, h("h2", { id: "ret-h" }, "Retrieved experiences"), retrieved),
    h("section", { class: "panel", "aria-labelledby": "refl-h" }, h("h2", { id: "refl-h" }, "Reflection"), reflectionBox),
    h("section", { class: "panel", "aria-labelledby": "met-h" }, h("h2", { id: "met-h" }, "Metrics"), metricsBox),
  );

  const render = frameBatcher(draw);

  function showError(err) {
    error.hidden = false;
    error.textContent = err.message || String(err);
  }

  function select(index) {
    selected = index;
    followBox.checked = index === null;
    render();
  }

  function shownIndex() {
    if (!steps.length) return -1;
    return selected === null ? steps.length - 1 : Math.min(selected, steps.length - 1);
  }

  function wrongStep() {
    for (const exp of reflection.experiences.values()) if (exp.revised) return exp.revised.step_index;
    return null;
  }

  function mapView(k) {
    const edges = map ? map.edges : [];
    const order = steps.slice(0, k + 1).map((st) => st.viewpoint_id);
    const last = steps[k];
    const current = last ? last.viewpoint_id : null;
    const next = last && last.action.type === "move" ? last.action.viewpoint_id : null;
    const visited = new Set(order);
    const frontier = new Set();
    for (const [a, b] of edges) {
      if (visited.has(a) && !visited.has(b)) frontier.add(b);
      if (visited.has(b) && !visited.has(a)) frontier.add(a);
    }
    if (next) frontier.delete(next);
    const reference = session?.status === "finished" && summary?.reference_path ? summary.reference_path : null;
    const w = wrongStep();
    const known = new Map();
    const descriptions = new Map();
    for (const n of map ? map.nodes : []) {
      if (n.position) known.set(n.id, [n.position[0], n.position[1]]);
      if (n.description) descriptions.set(n.id, n.description);
    }
    if (env) for (const [id, p] of env.positions) known.set(id, p);
    const ids = new Set([...order, ...frontier, ...(reference || []), ...(next ? [next] : [])]);
    const positions = layout([...ids], edges, order, known);
    return {
      positions,
      background: env ? env.edges : [],
      edges,
      order,
      current,
      next,
      frontier: [...frontier],
      reference,
      wrong: w !== null && steps[w] ? steps[w].viewpoint_id : null,
      descriptions,
    };
  }

  function drawHead() {
    if (!session) return;
    const s = summary || {};
    const robot = s.metadata && typeof s.metadata.robot === "string" ? s.metadata.robot : null;
    replace(
      head,
      h("p", { class: "instruction" }, session.instruction),
      facts([
        ["Status", h("span", { class: `badge ${session.status}` }, session.status)],
        ["Robot / key", [robot, s.created_by].filter(Boolean).join(" · ") || "–"],
        ["Environment", session.environment_id || "none registered"],
        ["External id", session.external_id || "–"],
        ["Steps", String(steps.length)],
        ["Landmarks", (session.landmarks || []).join(", ") || "–"],
        ["Policy", `${session.config.policy}, ${session.config.shots}-shot, max ${session.config.max_steps} steps`],
        ["Started", fmt.time(session.created_at)],
        ["Finished", session.finished_at ? fmt.time(session.finished_at) : "–"],
      ]),
    );
  }

  function drawSteps(k) {
    for (; drawnSteps < steps.length; drawnSteps += 1) {
      const st = steps[drawnSteps];
      if (!st) break;
      const index = drawnSteps;
      stepList.append(
        h(
          "li",
          { class: "step", dataset: { step: String(index) } },
          h(
            "h3",
            {},
            h("button", { type: "button", class: "link", onclick: () => select(index) }, `Step ${index}`),
            " at ",
            h("code", {}, st.viewpoint_id),
            `: ${fmt.action(st.action)}${st.done ? " (done)" : ""}`,
          ),
          h("p", { class: "thinking" }, h("span", { class: "label" }, "Thinking "), st.thinking),
          h("p", { class: "planning" }, h("span", { class: "label" }, "Planning "), st.planning),
        ),
      );
    }
    const w = wrongStep();
    for (const li of stepList.children) {
      const i = Number(li.dataset.step);
      li.classList.toggle("selected", i === k);
      if (i === k) li.setAttribute("aria-current", "step");
      else li.removeAttribute("aria-current");
      li.classList.toggle("wrong", i === w);
    }
  }

  function drawMapPanel(k) {
    slider.max = String(Math.max(0, steps.length - 1));
    slider.disabled = steps.length < 2;
    slider.value = String(Math.max(0, k));
    sliderOut.textContent = steps.length ? `step ${k} of ${steps.length - 1}` : "no steps yet";
    const view = mapView(k);
    const label = view.order.length
      ? `Map at step ${k}: ${view.order.length} places visited, ${view.frontier.length} seen but not visited.`
      : "No step yet.";
    replace(mapBox, drawMap(view, label));
    replace(orderList, view.order.map((id, i) => h("li", { dataset: { vp: id } }, h("code", {}, id), ` (step ${i})`)));
    frontierText.textContent = view.frontier.length ? `Seen, not visited: ${view.frontier.join(", ")}` : "";
  }

  function drawRetrieved() {
    if (!session) return;
    const note = session.retrieval_note ? h("p", { class: "notice" }, session.retrieval_note) : null;
    if (!session.experiences.length) {
      replace(retrieved, note, h("p", { class: "muted" }, "No experience was retrieved for this session (zero-shot)."));
      return;
    }
    replace(
      retrieved,
      note,
      h(
        "table",
        {},
        h("caption", { class: "visually-hidden" }, "Retrieved experiences, most similar first"),
        h("thead", {}, h("tr", {}, ["Experience", "Landmarks", "Similarity"].map((t) => h("th", { scope: "col" }, t)))),
        h(
          "tbody",
          {},
          session.experiences.map((e) =>
            h("tr", {}, h("td", {}, h("a", { href: `#/experiences/${encodeURIComponent(e.id)}` }, e.id)), h("td", {}, e.landmarks.join(", ")), h("td", {}, fmt.num(e.similarity, 3))),
          ),
        ),
      ),
    );
  }

  function drawReflection() {
    if (!session) return;
    const r = reflection;
    if (session.status !== "finished") {
      replace(reflectionBox, h("p", { class: "muted" }, "Reflection runs after the robot finishes the session."));
      return;
    }
    if (!r.jobId) {
      replace(reflectionBox, h("p", {}, "Reflection is off for this session (no job)."));
      return;
    }
    const job = h("p", {}, "Job ", h("code", {}, r.jobId), ": ", h("strong", { class: "job-status" }, r.status || "queued"), r.attempt ? ` (attempt ${r.attempt})` : "");
    if (r.status === "failed") {
      replace(reflectionBox, job, h("p", { class: "notice" }, `Reflection failed: ${r.error || "no error recorded"}`));
      return;
    }
    if (r.status !== "done") {
      replace(reflectionBox, job);
      return;
    }
    if (!r.ids.length) {
      replace(reflectionBox, job, h("p", {}, "The episode taught nothing: no experience was written."));
      return;
    }
    replace(
      reflectionBox,
      job,
      r.ids.map((id) => {
        const exp = r.experiences.get(id);
        return h(
          "article",
          { class: "written" },
          h("h3", {}, "Wrote experience ", h("a", { href: `#/experiences/${encodeURIComponent(id)}` }, id)),
          exp ? [revisedBlock(exp.revised), lessonsList(exp)] : h("p", { class: "muted" }, "Reading it…"),
        );
      }),
    );
  }

  function draw() {
    if (gone) return;
    const k = shownIndex();
    drawHead();
    drawSteps(k);
    drawMapPanel(k);
    drawRetrieved();
    drawReflection();
    replace(metricsBox, metricsTable(session?.metrics, "Metrics computed at finish"));
  }

  function refreshMap() {
    mapStale = true;
    if (mapTimer) return;
    mapTimer = setTimeout(async () => {
      mapStale = false;
      try {
        map = await api(`/v1/sessions/${encodeURIComponent(sessionId)}/map`);
      } catch (err) {
        showError(err);
      }
      mapTimer = null;
      if (mapStale) refreshMap();
      render();
    }, MAP_EVERY_MS);
  }

  async function readExperience(id) {
    if (reflection.experiences.has(id) || reading.has(id)) return;
    reading.add(id);
    try {
      reflection.experiences.set(id, await api(`/v1/experiences/${encodeURIComponent(id)}`));
    } catch (err) {
      showError(err);
    }
    reading.delete(id);
    render();
  }

  async function refreshSummary() {
    try {
      [session, summary] = await Promise.all([
        api(`/v1/sessions/${encodeURIComponent(sessionId)}`),
        api(`/v1/overview/sessions/${encodeURIComponent(sessionId)}`),
      ]);
    } catch (err) {
      showError(err);
    }
    render();
  }

  function apply(m) {
    if (m.seq <= lastSeq) return; // seen already (replayed after a reconnect)
    if (m.seq > lastSeq + 1) {
      stream.restart(); // the server never skips: reconnect from lastSeq to be sure
      return "gap";
    }
    lastSeq = m.seq;
    const d = m.data || {};
    switch (m.type) {
      case "step.decided":
        steps[d.step_index] = d;
        refreshMap();
        break;
      case "session.stopped":
        if (session.status === "active") session.status = "stopped";
        break;
      case "session.finished":
        session.status = "finished";
        session.metrics = d.metrics;
        session.finished_at = m.ts;
        reflection.jobId = d.reflection_job_id;
        reflection.status = d.reflection_job_id ? "queued" : null;
        refreshSummary();
        break;
      case "reflection.started":
        Object.assign(reflection, { status: "running", attempt: d.attempt });
        break;
      case "reflection.done":
        Object.assign(reflection, { status: "done", attempt: d.attempt, ids: d.experience_ids });
        d.experience_ids.forEach(readExperience);
        break;
      case "reflection.failed":
        Object.assign(reflection, { status: "failed", error: d.error, attempt: d.attempts });
        break;
      default:
        break;
    }
    return null;
  }

  function onBatch(messages) {
    for (const m of messages) if (apply(m) === "gap") break;
    render();
  }

  async function start() {
    try {
      [session, summary] = await Promise.all([
        api(`/v1/sessions/${encodeURIComponent(sessionId)}`),
        api(`/v1/overview/sessions/${encodeURIComponent(sessionId)}`),
      ]);
    } catch (err) {
      state.textContent = "";
      showError(err);
      return;
    }
    if (gone) return;
    const job = summary.reflection_job;
    if (job) {
      Object.assign(reflection, { jobId: job.id, status: job.status, attempt: job.attempts, error: job.error, ids: job.experience_ids });
      if (job.status === "done") job.experience_ids.forEach(readExperience);
    }
    if (session.environment_id) {
      try {
        const graph = await api(`/v1/environments/${encodeURIComponent(session.environment_id)}`);
        env = { positions: new Map(graph.nodes.map((n) => [n.id, [n.position[0], n.position[1]]])), edges: graph.edges };
      } catch (err) {
        if (!(err instanceof ApiError && err.status === 404)) showError(err);
      }
    }
    refreshMap();
    stream = new LiveStream({
      path: `/v1/sessions/${encodeURIComponent(sessionId)}/events`,
      resume: () => ({ after_seq: lastSeq }),
      onBatch,
      onState: (_kind, text) => (state.textContent = `Stream: ${text}`),
      probe: async () => {
        try {
          await api(`/v1/overview/sessions/${encodeURIComponent(sessionId)}`);
          return null;
        } catch (err) {
          return err instanceof ApiError && [401, 403, 404].includes(err.status) ? err.message : null;
        }
      },
    }).start();
    render();
  }

  start();
  return () => {
    gone = true;
    if (stream) stream.stop();
    clearTimeout(mapTimer);
  };
}
