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

function lessonText(lesson) {
  if (typeof lesson === "string") return lesson;
  if (lesson && typeof lesson === "object") return lesson.text || lesson.lesson || JSON.stringify(lesson);
  return String(lesson);
}

export function lessonsList(exp) {
  if (!Array.isArray(exp.lessons) || !exp.lessons.length) return null;
  return [h("h4", {}, "Lessons"), h("ul", { class: "lessons" }, exp.lessons.map((l) => h("li", {}, lessonText(l))))];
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

