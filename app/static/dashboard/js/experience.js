// One experience: its full record and history; for admins, status changes and edits with the version check
// (a 409 VersionMismatch is explained, never overwritten).

import { api } from "./api.js";
import { TRANSITIONS, changeStatus } from "./experiences.js";
import { lessonsList, metricsTable, revisedBlock } from "./records.js";
import { facts, fmt, h, replace } from "./dom.js";

function changesText(entry) {
  const c = entry.changes || {};
  if (Array.isArray(c.fields)) return `fields: ${c.fields.join(", ")}`;
  const parts = Object.entries(c).map(([field, v]) => {
    if (v && typeof v === "object" && "from" in v && "to" in v) {
      const show = (x) => (typeof x === "string" ? x : fmt.short(JSON.stringify(x), 60));
      return `${field}: ${show(v.from)} → ${show(v.to)}`;
    }
    return field;
  });
  return parts.join("; ") || "–";
}

export function mount(root, ctx, id) {
  let exp = null;
  let gone = false;
  const message = h("p", { class: "notice", role: "alert", hidden: true });
  const ok = h("p", { class: "ok", role: "status" });
  const body = h("div");
  const history = h("div");
  replace(
    root,
    h("p", {}, h("a", { href: "#/experiences" }, "← Experience store")),
    h("h1", {}, "Experience ", h("span", { class: "id" }, id)),
    message,
    ok,
    body,
    h("section", { class: "panel", "aria-labelledby": "hist-h" }, h("h2", { id: "hist-h" }, "History"), history),
  );

  function showError(err) {
    message.hidden = false;
    message.textContent = err.message || String(err);
  }

  function actions() {
    if (!ctx.admin) return h("p", { class: "muted" }, "Read-only: curating needs an admin key.");
    const buttons = (TRANSITIONS[exp.status] || []).map(([to, label]) =>
      h("button", { type: "button", onclick: (ev) => setStatus(to, label, ev.currentTarget) }, label),
    );
    const instruction = h("textarea", { id: "edit-instruction", rows: "3", required: true });
    instruction.value = exp.instruction;
    const landmarks = h("input", { id: "edit-landmarks", type: "text", autocomplete: "off" });
    landmarks.value = exp.landmarks.join(", ");
    const form = h(
      "form",
      {
        class: "edit",
        "aria-labelledby": "edit-h",
        onsubmit: (ev) => {
          ev.preventDefault();
          save({ instruction: instruction.value, landmarks: landmarks.value.split(",").map((x) => x.trim()).filter(Boolean) });
        },
      },
      h("h3", { id: "edit-h" }, `Edit (saved only if it is still version ${exp.version})`),
      h("label", { for: "edit-instruction" }, "Instruction"),
      instruction,
      h("label", { for: "edit-landmarks" }, "Landmarks (comma separated)"),
      landmarks,
      h("button", { type: "submit" }, "Save changes"),
    );
    return h("div", { class: "curate" }, h("div", { class: "actions", role: "group", "aria-label": "Status" }, buttons), form);
  }

  function draw() {
    const revised = exp.revised;
    replace(
      body,
      h("p", { class: "instruction" }, exp.instruction),
      facts([
        ["Status", h("span", { class: `badge ${exp.status}` }, exp.status)],
        ["Version", String(exp.version)],
        ["Landmarks", exp.landmarks.join(", ") || "–"],
        ["Environment", exp.environment_id || "–"],
        [
          "Source session",
          exp.source_session_id ? h("a", { href: `#/sessions/${encodeURIComponent(exp.source_session_id)}` }, exp.source_session_id) : "written by hand",
        ],
        ["Created", fmt.time(exp.created_at)],
        ["Updated", fmt.time(exp.updated_at)],
        ["Metadata", h("code", {}, JSON.stringify(exp.metadata || {}))],
      ]),
      h("section", { class: "panel", "aria-labelledby": "cur-h" }, h("h2", { id: "cur-h" }, "Curation"), actions()),
      h("section", { class: "panel", "aria-labelledby": "rev-h" }, h("h2", { id: "rev-h" }, "What reflection wrote"), revisedBlock(revised), lessonsList(exp)),
      h("section", { class: "panel", "aria-labelledby": "out-h" }, h("h2", { id: "out-h" }, "Outcome"), metricsTable(exp.outcome, "Metrics of the episode")),
      h(
        "section",
        { class: "panel", "aria-labelledby": "dec-h" },
        h("h2", { id: "dec-h" }, `Decisions (${exp.decisions.length}) and scenes (${exp.scenes.length})`),
        h(
          "details",
          {},
          h("summary", {}, "Show every decision"),
          h(
            "ol",
            { class: "steps", start: "0" },
            exp.decisions.map((d) =>
              h(
                "li",
                {},
                h("h3", {}, `Step ${d.step_index} at `, h("code", {}, d.viewpoint_id), `: ${fmt.action(d.action)}`),
                h("p", { class: "thinking" }, h("span", { class: "label" }, "Thinking "), d.thinking),
                h("p", { class: "planning" }, h("span", { class: "label" }, "Planning "), d.planning),
              ),
            ),
          ),
        ),
        h(
          "details",
          {},
          h("summary", {}, "Show every scene"),
          h("ol", { start: "0" }, exp.scenes.map((sc) => h("li", {}, h("code", {}, sc.viewpoint_id), ": ", sc.description))),
        ),
      ),
    );
  }

  async function drawHistory() {
    try {
      const entries = await api(`/v1/experiences/${encodeURIComponent(id)}/history`);
      if (gone) return;
      replace(
        history,
        h(
          "table",
          { id: "history" },
          h("caption", { class: "visually-hidden" }, "Changes, oldest first"),
          h("thead", {}, h("tr", {}, ["Version", "Action", "Actor", "When", "Changes"].map((t) => h("th", { scope: "col" }, t)))),
          h(
            "tbody",
            {},
            entries.map((e) =>
              h("tr", {}, h("td", {}, String(e.version)), h("td", {}, e.action), h("td", {}, h("code", {}, e.actor)), h("td", {}, fmt.time(e.at)), h("td", {}, changesText(e))),
            ),
          ),
        ),
      );
    } catch (err) {
      showError(err);
    }
  }

  async function reload() {
    try {
      exp = await api(`/v1/experiences/${encodeURIComponent(id)}`);
      if (gone) return;
      draw();
      drawHistory();
    } catch (err) {
      showError(err);
    }
  }

  async function setStatus(to, label, button) {
    button.disabled = true;
    try {
      exp = await changeStatus(exp, to);
      message.hidden = true;
      ok.textContent = `${label}: now ${exp.status}, version ${exp.version}.`;
      draw();
      drawHistory();
    } catch (err) {
      showError(err);
      button.disabled = false;
    }
  }

  async function save(changes) {
    try {
      exp = await api(`/v1/experiences/${encodeURIComponent(id)}`, { method: "PATCH", body: { ...changes, version: exp.version } });
      message.hidden = true;
      ok.textContent = `Saved: version ${exp.version}.`;
      draw();
      drawHistory();
    } catch (err) {
      showError(err);
    }
  }

  reload();
  return () => {
    gone = true;
  };
}
