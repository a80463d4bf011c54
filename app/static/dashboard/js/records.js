// How the parts of an experience and a session's metrics are shown (shared by the session and console views).

import { facts, fmt, h } from "./dom.js";

const METRICS = {
  ne: ["navigation error", "m"],
  sr: ["success", ""],
  osr: ["oracle success", ""],
  spl: ["success weighted by path length", ""],
  tl: ["trajectory length", "m"],
  ndtw: ["normalised dynamic time warping", ""],
  sdtw: ["success weighted by nDTW", ""],
  cls: ["coverage weighted by length score", ""],
};

// One line per lesson, as app/core/lessons.py's Lesson.render() words it (clients' text shown as text only).
function lessonText(l) {
  if (!l || typeof l !== "object") return String(l);
  const way = (text, dir) => `${dir ? `${dir} ` : ""}toward '${text}'`.replace(" toward ''", "");
  if (l.kind === "option") {
    const like = l.option_text ? `an option like '${l.option_text}'` : "an option";
    return `For '${l.goal}': ${like}${l.option_direction ? ` (${l.option_direction})` : ""} ${l.verdict === "the_way" ? "was" : "was not"} the way.`;
  }
  if (l.kind === "stop") {
    const where = l.place ? `a place like '${l.place}'` : "the place reached";
    return l.verdict === "stop_here" ? `For '${l.goal}': ${where} was the destination; stop there.` : `For '${l.goal}': ${where} was not the destination; keep going.`;
  }
  const wrong = l.wrong_text || l.wrong_direction ? `, not ${way(l.wrong_text || "", l.wrong_direction)}` : "";
  return `For '${l.goal}': go ${way(l.right_text || "", l.right_direction)}${wrong}.`;
}

// Move and stop lessons listed; option judgments (one per listed option of each place on the reference path,
// so the many) folded under a count of how many were the way.
export function lessonsList(exp) {
  if (!Array.isArray(exp.lessons) || !exp.lessons.length) return null;
  const options = exp.lessons.filter((l) => l && l.kind === "option");
  const others = exp.lessons.filter((l) => !l || l.kind !== "option");
  const out = [h("h4", {}, "Lessons")];
  if (others.length) out.push(h("ul", { class: "lessons" }, others.map((l) => h("li", {}, lessonText(l)))));
  if (options.length) {
    const right = options.filter((l) => l.verdict === "the_way").length;
    out.push(
      h(
        "details",
        { class: "option-judgments" },
        h("summary", {}, `${options.length} option judgments (${right} the way)`),
        h("ul", { class: "lessons" }, options.map((l) => h("li", {}, lessonText(l)))),
      ),
    );
  }
  return out;
}

export function revisedBlock(revised) {
  if (!revised) return h("p", {}, "Every decision was judged reasonable: no step was corrected.");
  return h(
    "div",
    { class: "revised" },
    h("p", {}, h("strong", {}, `First wrong step: ${revised.step_index}. `), revised.reason ? `Why: ${revised.reason}` : ""),
    h("h4", {}, "Corrected decision"),
    facts([
      ["Thinking", revised.thinking || "–"],
      ["Planning", revised.planning || "–"],
      ["Action", fmt.action(revised.action)],
      revised.sub_instruction ? ["Sub-instruction", revised.sub_instruction] : null,
      revised.wrong_text ? ["Wrong choice", revised.wrong_text] : null,
      revised.correct_text ? ["Correct choice", `${revised.correct_text}${revised.correct_direction ? ` (${revised.correct_direction})` : ""}`] : null,
    ]),
  );
}

export function metricsTable(metrics, caption) {
  if (!metrics || !Object.keys(metrics).length) return h("p", { class: "muted" }, "No metrics.");
  return h(
    "table",
    { class: "metrics" },
    h("caption", {}, caption),
    h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Metric"), h("th", { scope: "col" }, "Value"))),
    h(
      "tbody",
      {},
      Object.entries(metrics).map(([k, v]) => {
        const [name, unit] = METRICS[k] || [k, ""];
        return h("tr", {}, h("th", { scope: "row" }, `${k.toUpperCase()} (${name})`), h("td", {}, `${fmt.num(v, unit ? 2 : 3)}${unit ? ` ${unit}` : ""}`));
      }),
    ),
  );
}

