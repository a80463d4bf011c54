// The experience console: browse with filters, search by text and landmarks, the queue of quarantined
// experiences awaiting approval, quick status changes (with the version check), export and import.

import { api, download, query, upload } from "./api.js";
import { fmt, h, replace } from "./dom.js";

const PAGE = 50;
const MAX_ROWS = 500; // rows kept in the table at most ("Load more" stops there)

// The filter bar. Each entry is one control and the query parameter it sets on the list (and on the export,
// unless `exported: false`: the export takes fewer filters). Adding a filter (e.g. a fleet) is one more entry
// here, once the API takes the parameter.
export const FILTERS = [
  { param: "status", label: "Status", kind: "select", options: [["", "any"], ["active", "active"], ["quarantined", "quarantined"], ["archived", "archived"]] },
  { param: "landmark", label: "Landmark", kind: "text", placeholder: "e.g. sofa" },
  { param: "environment_id", label: "Environment", kind: "text", placeholder: "environment id" },
  { param: "source_session_id", label: "Source session", kind: "text", placeholder: "ses_…", exported: false },
];

// The status changes an admin can make from each status (PATCH with the version read).
export const TRANSITIONS = {
  active: [["quarantined", "Quarantine"], ["archived", "Archive"]],
  quarantined: [["active", "Approve"], ["archived", "Archive"]],
  archived: [["active", "Reactivate"]],
};

export async function changeStatus(exp, status) {
  return api(`/v1/experiences/${encodeURIComponent(exp.id)}`, { method: "PATCH", body: { status, version: exp.version } });
}

export function mount(root, ctx) {
  let mode = "browse"; // browse | queue | search
  let cursor = null;
  let items = [];
  let gone = false;

  const inputs = new Map();
  const controls = FILTERS.map((f) => {
    const id = `filter-${f.param}`;
    const input =
      f.kind === "select"
        ? h("select", { id, name: f.param }, f.options.map(([value, label]) => h("option", { value }, label)))
        : h("input", { id, name: f.param, type: "text", placeholder: f.placeholder || "", autocomplete: "off" });
    inputs.set(f.param, input);
    return h("div", { class: "field" }, h("label", { for: id }, f.label), input);
  });
  const filterForm = h(
    "form",
    { class: "filter-bar", "aria-label": "Filter experiences", onsubmit: (ev) => { ev.preventDefault(); setMode("browse"); } },
    controls,
    h("button", { type: "submit" }, "Apply filters"),
    h("button", { type: "button", class: "secondary", onclick: () => { for (const i of inputs.values()) i.value = ""; setMode("browse"); } }, "Clear"),
  );

  const q = h("input", { id: "search-q", type: "search", name: "query", autocomplete: "off" });
  const lm = h("input", { id: "search-lm", type: "text", name: "landmarks", autocomplete: "off", placeholder: "comma separated" });
  const k = h("input", { id: "search-k", type: "number", min: "1", max: "50", value: "10" });
  const searchForm = h(
    "form",
    { class: "filter-bar", role: "search", "aria-label": "Search experiences", onsubmit: (ev) => { ev.preventDefault(); setMode("search"); } },
    h("div", { class: "field grow" }, h("label", { for: "search-q" }, "Search text"), q),
    h("div", { class: "field" }, h("label", { for: "search-lm" }, "Landmarks"), lm),
    h("div", { class: "field narrow" }, h("label", { for: "search-k" }, "How many"), k),
    h("button", { type: "submit" }, "Search"),
  );

  const modeButtons = [
    ["browse", "All (filtered)"],
    ["queue", "Awaiting approval"],
  ].map(([value, label]) => h("button", { type: "button", "aria-pressed": String(value === mode), dataset: { value }, onclick: () => setMode(value) }, label));

  const heading = h("h2", { id: "list-h" }, "Experiences");
  const note = h("p", { class: "muted", id: "list-note" });
  const message = h("p", { class: "notice", role: "alert", hidden: true });
  const okMessage = h("p", { class: "ok", role: "status" });
  const tbody = h("tbody");
  const more = h("button", { type: "button", hidden: true, onclick: () => load(true) }, "Load more");
  const headRow = h("tr");

  const tools = ctx.admin ? adminTools() : h("p", { class: "muted" }, "Read-only: this key has the viewer role (curating, export and import need an admin key).");

  replace(
    root,
    h("h1", {}, "Experience store"),
    searchForm,
    filterForm,
    h("div", { class: "chips", role: "group", "aria-label": "List" }, modeButtons),
    tools,
    message,
    okMessage,
    h(
      "section",
      { "aria-labelledby": "list-h" },
      heading,
      note,
      h("div", { class: "table-wrap" }, h("table", { id: "experiences-table" }, h("thead", {}, headRow), tbody)),
      more,
    ),
  );

  function filters(forExport = false) {
    const out = {};
    for (const f of FILTERS) if (!forExport || f.exported !== false) out[f.param] = inputs.get(f.param).value.trim();
    return out;
  }

  function adminTools() {
    const file = h("input", { id: "import-file", type: "file", accept: ".jsonl,.ndjson,application/x-ndjson,application/json" });
    const bar = h("progress", { id: "import-progress", max: "100", value: "0", hidden: true, "aria-label": "Upload progress" });
    const result = h("p", { id: "import-result", role: "status" });
    const importButton = h("button", { type: "button", onclick: () => doImport() }, "Upload and import");
    async function doImport() {
      const f = file.files[0];
      if (!f) {
        result.textContent = "Choose a JSON Lines file first.";
        return;
      }
      bar.hidden = false;
      bar.value = 0;
      importButton.disabled = true;
      result.textContent = `Uploading ${f.name} (${f.size} bytes)…`;
      try {
        const counts = await upload("/v1/experiences/import", f, "application/x-ndjson", (loaded, total) => {
          bar.value = Math.round((100 * loaded) / total);
          result.textContent = `Uploading ${f.name}: ${bar.value} % (${loaded} of ${total} bytes)…`;
        });
        bar.value = 100;
        result.textContent = `Imported ${f.name}: ${counts.created} created, ${counts.updated} updated, ${counts.skipped} skipped.`;
        load();
      } catch (err) {
        result.textContent = err.message;
      } finally {
        importButton.disabled = false;
      }
    }
    async function doExport() {
      try {
        const stamp = new Date().toISOString().replace(/[:.]/g, "-");
        const size = await download(`/v1/experiences/export${query(filters(true))}`, `experiences-${stamp}.jsonl`);
        const unused = FILTERS.filter((f) => f.exported === false && inputs.get(f.param).value.trim()).map((f) => f.label);
        okMessage.textContent = `Exported ${size} bytes of JSON Lines (with the filters above${unused.length ? `, except ${unused.join(", ")}, which the export does not take` : ""}).`;
      } catch (err) {
        showError(err);
      }
    }
    return h(
      "div",
      { class: "tools" },
      h("button", { type: "button", onclick: () => doExport() }, "Export JSON Lines"),
      h("div", { class: "field" }, h("label", { for: "import-file" }, "Import a JSON Lines file"), file),
      importButton,
      bar,
      result,
    );
  }

  function showError(err) {
    message.hidden = false;
    message.textContent = err.message || String(err);
  }

  function setMode(value) {
    mode = value;
    modeButtons.forEach((b) => b.setAttribute("aria-pressed", String(b.dataset.value === mode)));
    load();
  }

  function columns() {
    const cols = ["Experience", "Landmarks", "Status", "Version", "Environment", "Updated"];
    if (mode === "search") cols.splice(1, 0, "Similarity");
    if (ctx.admin) cols.push("Actions");
    return cols;
  }

  function row(exp, similarity) {
    const actions = ctx.admin
      ? h(
          "td",
          { class: "row-actions" },
          (TRANSITIONS[exp.status] || []).map(([to, label]) =>
            h("button", { type: "button", class: "small", "aria-label": `${label} ${exp.id}`, onclick: (ev) => quick(exp, to, label, ev.currentTarget) }, label),
          ),
        )
      : null;
    return h(
      "tr",
      { dataset: { experience: exp.id, status: exp.status } },
      h("td", {}, h("a", { href: `#/experiences/${encodeURIComponent(exp.id)}` }, fmt.short(exp.instruction, 80)), h("span", { class: "id" }, exp.id)),
      similarity === undefined ? null : h("td", {}, fmt.num(similarity, 3)),
      h("td", {}, exp.landmarks.join(", ") || "–"),
      h("td", {}, h("span", { class: `badge ${exp.status}` }, exp.status)),
      h("td", {}, String(exp.version)),
      h("td", {}, exp.environment_id || "–"),
      h("td", {}, fmt.time(exp.updated_at)),
      actions,
    );
  }

  async function quick(exp, to, label, button) {
    button.disabled = true;
    try {
      const updated = await changeStatus(exp, to);
      okMessage.textContent = `${label}: ${updated.id} is now ${updated.status} (version ${updated.version}).`;
      message.hidden = true;
      load();
    } catch (err) {
      showError(err);
      button.disabled = false;
    }
  }

  function draw(rows) {
    replace(headRow, columns().map((c) => h("th", { scope: "col" }, c)));
    replace(tbody, rows);
  }

  let loads = 0;
  async function load(append = false) {
    const mine = ++loads; // an older answer arriving late never replaces a newer one
    message.hidden = true;
    try {
      if (mode === "search") {
        const landmarks = lm.value.split(",").map((x) => x.trim()).filter(Boolean);
        const body = { query: q.value.trim(), k: Number(k.value) || 10 };
        if (landmarks.length) body.landmarks = landmarks;
        const hits = await api("/v1/experiences/search", { method: "POST", body });
        if (gone || mine !== loads) return;
        heading.textContent = "Search results";
        note.textContent = `${hits.length} most similar active experiences (search never returns quarantined or archived ones).`;
        cursor = null;
        draw(hits.map((hit) => row(hit.experience, hit.similarity)));
        more.hidden = true;
        return;
      }
      const params = mode === "queue" ? { status: "quarantined" } : filters();
      const page = await api(`/v1/experiences${query({ ...params, limit: PAGE, cursor: append ? cursor : null })}`);
      if (gone || mine !== loads) return;
      items = append ? items.concat(page.items) : page.items;
      items = items.slice(0, MAX_ROWS);
      cursor = items.length < MAX_ROWS ? page.next_cursor : null;
      heading.textContent = mode === "queue" ? "Awaiting approval (quarantined)" : "Experiences";
      note.textContent =
        mode === "queue"
          ? `${items.length}${cursor ? "+" : ""} quarantined experiences: never retrieved until approved. Oldest first.`
          : `${items.length}${cursor ? "+" : ""} experiences, oldest first.`;
      draw(items.map((e) => row(e)));
      more.hidden = !cursor;
    } catch (err) {
      showError(err);
    }
  }

  load();
  return () => {
    gone = true;
  };
}
