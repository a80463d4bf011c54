// DOM helpers. Text from the API (instructions, thinking, experience text) is robot-controlled: it only ever
// reaches the page as text nodes or textContent, never as HTML.

const SVG_NS = "http://www.w3.org/2000/svg";

function build(el, attrs, children) {
  for (const [name, value] of Object.entries(attrs || {})) {
    if (value === null || value === undefined || value === false) continue;
    if (name.startsWith("on") && typeof value === "function") el.addEventListener(name.slice(2), value);
    else if (name === "dataset") Object.assign(el.dataset, value);
    else if (name === "text") el.textContent = String(value);
    else el.setAttribute(name === "className" ? "class" : name, value === true ? "" : String(value));
  }
  append(el, children);
  return el;
}

export function append(el, children) {
  for (const child of children.flat(Infinity)) {
    if (child === null || child === undefined || child === false) continue;
    el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return el;
}

/** An HTML element: h("p", {class: "x"}, "text", h("b", {}, "bold")). Strings become text nodes. */
export function h(tag, attrs, ...children) {
  return build(document.createElement(tag), attrs, children);
}

/** An SVG element, the same way. */
export function s(tag, attrs, ...children) {
  return build(document.createElementNS(SVG_NS, tag), attrs, children);
}

export function clear(el) {
  while (el.firstChild) el.firstChild.remove();
  return el;
}

export function replace(el, ...children) {
  clear(el);
  return append(el, children);
}

/** Say something to screen readers (the page's polite live region). */
export function announce(text) {
  const region = document.getElementById("announce");
  if (region) region.textContent = text;
}

export const fmt = {
  num(v, digits = 0) {
    return v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits);
  },
  ms(v) {
    return v === null || v === undefined ? "–" : `${Number(v).toFixed(v < 10 ? 1 : 0)} ms`;
  },
  pct(v) {
    return v === null || v === undefined ? "–" : `${(100 * v).toFixed(1)} %`;
  },
  time(iso) {
    if (!iso) return "–";
    const d = new Date(iso);
    return Number.isNaN(d.getTime()) ? String(iso) : d.toLocaleString();
  },
  clock(iso) {
    if (!iso) return "–";
    const d = new Date(iso);
    return Number.isNaN(d.getTime()) ? String(iso) : d.toLocaleTimeString();
  },
  action(a) {
    if (!a) return "–";
    return a.type === "move" ? `move → ${a.viewpoint_id}` : "stop";
  },
  short(text, n = 90) {
    const t = String(text ?? "");
    return t.length > n ? `${t.slice(0, n - 1)}…` : t;
  },
};

/** A <dl> of label/value pairs (values are text or nodes). */
export function facts(pairs, attrs = {}) {
  return h(
    "dl",
    { class: "facts", ...attrs },
    pairs.filter(Boolean).map(([k, v]) => [h("dt", {}, k), h("dd", {}, v)]),
  );
}

/** Run `fn` at most once per animation frame, however often `schedule()` is called (hidden tabs get no
 * frames: then at most once a second, so work queued while hidden is still bounded). */
export function frameBatcher(fn) {
  let pending = false;
  const run = () => {
    pending = false;
    fn();
  };
  return function schedule() {
    if (pending) return;
    pending = true;
    if (document.hidden) setTimeout(run, 1000);
    else requestAnimationFrame(run);
  };
}
