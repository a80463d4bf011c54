// The dashboard's shell: asks for a key when the server needs one, learns the key's role from the API, and
// routes between the views (#/sessions, #/sessions/<id>, #/experiences, #/experiences/<id>, #/overview).

import { ApiError, api, setKey } from "./api.js";
import { h, replace } from "./dom.js";

const VIEWS = {
  sessions: () => import("./sessions.js"),
  session: () => import("./session.js"),
  experiences: () => import("./experiences.js"),
  experience: () => import("./experience.js"),
  overview: () => import("./overview.js"),
};
const SECTIONS = [
  ["#/sessions", "Sessions", "sessions"],
  ["#/overview", "Overview", "overview"],
  ["#/experiences", "Experiences", "experiences"],
];

const main = document.getElementById("main");
const nav = document.getElementById("nav");
const who = document.getElementById("who");
const banner = document.getElementById("banner");
let ctx = null;
let unmount = null;
let generation = 0;

function parseRoute() {
  const hash = location.hash.startsWith("#/") ? location.hash.slice(2) : "sessions";
  const [path] = hash.split("?");
  const [section, id] = path.split("/").map(decodeURIComponent);
  if (section === "sessions" && id) return { view: "session", section, id };
  if (section === "experiences" && id) return { view: "experience", section, id };
  if (VIEWS[section]) return { view: section, section };
  return { view: "sessions", section: "sessions" };
}

async function route(moveFocus = false) {
  if (!ctx) return;
  const mine = ++generation;
  const { view, section, id } = parseRoute();
  for (const a of nav.querySelectorAll("a")) {
    if (a.dataset.section === section) a.setAttribute("aria-current", "page");
    else a.removeAttribute("aria-current");
  }
  if (unmount) unmount();
  unmount = null;
  const module = await VIEWS[view]();
  if (mine !== generation) return;
  const el = h("div", { class: "view" });
  replace(main, el);
  unmount = module.mount(el, ctx, id) || null;
  if (moveFocus) main.focus({ preventScroll: false }); // a new view: keyboard and screen reader start at it
}

function renderShell() {
  replace(
    nav,
    h(
      "ul",
      {},
      SECTIONS.map(([href, label, section]) => h("li", {}, h("a", { href, dataset: { section } }, label))),
    ),
  );
  const role = ctx.open ? `${ctx.role} (open mode: the server has no keys)` : ctx.role;
  replace(
    banner,
    ctx.open
      ? h(
          "p",
          { class: "notice open-mode", role: "alert" },
          h("strong", {}, "Open mode: "),
          "the server runs without API keys, so everyone who reaches it is admin and operator. " +
            "Set SEVLN_API_KEYS (and SEVLN_REQUIRE_KEYS=true) before it serves anyone else.",
        )
      : null,
  );
  replace(
    who,
    h("span", { class: "role", title: ctx.actor }, "Role: ", h("strong", {}, role), " · Fleet: ", h("strong", {}, ctx.fleet)),
    ctx.open
      ? null
      : h("button", { type: "button", class: "link", onclick: () => signOut() }, "Use another key"),
  );
}

function signOut(message) {
  setKey("");
  ctx = null;
  if (unmount) unmount();
  unmount = null;
  replace(nav);
  replace(who);
  replace(banner);
  keyForm(message || "Enter the API key to use in this tab.");
}

function keyForm(explanation) {
  const input = h("input", {
    id: "api-key",
    name: "api-key",
    type: "password",
    autocomplete: "off",
    required: true,
    spellcheck: "false",
  });
  const form = h(
    "form",
    {
      class: "key-form",
      onsubmit: (ev) => {
        ev.preventDefault();
        setKey(input.value.trim());
        boot();
      },
    },
    h("label", { for: "api-key" }, "API key"),
    input,
    h("button", { type: "submit" }, "Use this key"),
  );
  replace(
    main,
    h(
      "section",
      { class: "signin", "aria-labelledby": "signin-h" },
      h("h1", { id: "signin-h" }, "Sign in with an API key"),
      h("p", { class: "notice", role: "alert" }, explanation),
      form,
      h(
        "p",
        { class: "muted" },
        "The key stays in this browser tab (sessionStorage). It is sent as an Authorization: Bearer header, " +
          "and to the event streams as their token (browsers cannot set headers on a WebSocket). " +
          "Robot keys cannot watch sessions: use a viewer key, or an admin key to curate experiences.",
      ),
    ),
  );
  input.focus();
}

function roleSentence(err) {
  if (err.status === 403 && /robot role/.test(err.detail || ""))
    return (
      "This key has the robot role: robots drive sessions but may not watch them or read the experience " +
      `store. Enter a viewer or admin key. (The server said: “${err.detail}”)`
    );
  return err.message;
}

async function boot() {
  replace(main, h("p", { class: "muted" }, "Connecting to the server…"));
  try {
    const overview = await api("/v1/overview?window_s=60");
    const { role, actor, fleet_id: fleet = "default" } = overview.caller;
    const open = overview.open_mode ?? actor === "admin:open";
    ctx = { role, actor, fleet, open, admin: role === "admin", overview };
  } catch (err) {
    if (err instanceof ApiError && (err.status === 401 || err.status === 403)) {
      setKey("");
      keyForm(roleSentence(err));
      return;
    }
    replace(
      main,
      h("p", { class: "notice", role: "alert" }, err.message || String(err)),
      h("button", { type: "button", onclick: () => boot() }, "Try again"),
    );
    return;
  }
  renderShell();
  if (!location.hash.startsWith("#/")) history.replaceState(null, "", "#/sessions");
  route();
}

window.addEventListener("hashchange", () => {
  if (location.hash.startsWith("#/")) route(true);
});
document.getElementById("skip").addEventListener("click", (ev) => {
  ev.preventDefault();
  main.focus();
});
export { signOut };
boot();
