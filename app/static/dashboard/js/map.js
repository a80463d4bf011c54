// The verbal topological map as SVG, drawn from node positions (metres; +y is "ahead" at heading 0, drawn
// upwards). Nodes without a position (no environment registered and none reported) get a simple layout:
// the route along a line, each unvisited neighbour beside the place it was seen from.

import { s } from "./dom.js";

/** Positions for nodes that have none: the visit order along x, the others fanned out around a neighbour. */
export function layout(ids, edges, order, known) {
  const pos = new Map(known);
  let x = 0;
  for (const id of order) {
    if (!pos.has(id)) pos.set(id, [x, 0]);
    x = pos.get(id)[0] + 3;
  }
  const neighbours = new Map();
  for (const [a, b] of edges) {
    if (!neighbours.has(a)) neighbours.set(a, []);
    if (!neighbours.has(b)) neighbours.set(b, []);
    neighbours.get(a).push(b);
    neighbours.get(b).push(a);
  }
  const fanned = new Map();
  for (const id of ids) {
    if (pos.has(id)) continue;
    const anchor = (neighbours.get(id) || []).find((n) => pos.has(n));
    const [ax, ay] = anchor ? pos.get(anchor) : [x, 0];
    const k = fanned.get(anchor) || 0;
    fanned.set(anchor, k + 1);
    const angle = Math.PI / 2 + (k % 2 ? 1 : -1) * (0.5 + Math.floor(k / 2) * 0.6);
    pos.set(id, [ax + 2 * Math.cos(angle), ay + 2 * Math.sin(angle) * (k % 2 ? -1 : 1)]);
    if (!anchor) x += 3;
  }
  return pos;
}

function bounds(points) {
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  for (const [x, y] of points) {
    x0 = Math.min(x0, x);
    y0 = Math.min(y0, y);
    x1 = Math.max(x1, x);
    y1 = Math.max(y1, y);
  }
  if (!Number.isFinite(x0)) return [-5, -5, 5, 5];
  const pad = Math.max(1.5, 0.08 * Math.max(x1 - x0, y1 - y0));
  return [x0 - pad, y0 - pad, x1 + pad, y1 + pad];
}

/**
 * Draw one moment of the map. `view`: {positions: Map id→[x, y], background: [[a, b]] (the environment's edges),
 * edges: [[a, b]] (seen on this episode), order: [ids] (visited, in order), current, next (a move's target),
 * frontier: [ids], reference: [ids] or null, wrong: id or null, descriptions: Map id→text}.
 */
export function drawMap(view, label) {
  const { positions } = view;
  const at = (id) => positions.get(id);
  const focus = [...view.order, ...view.frontier, ...(view.reference || []), view.next].filter((id) => id && at(id));
  const [x0, y0, x1, y1] = bounds(focus.map(at));
  const span = Math.max(x1 - x0, y1 - y0);
  const r = Math.max(0.12, span / 55);
  const P = (id) => {
    const [x, y] = at(id);
    return [x, -y];
  };
  const line = (a, b, cls) => {
    if (!at(a) || !at(b)) return null;
    const [ax, ay] = P(a);
    const [bx, by] = P(b);
    return s("line", { x1: ax, y1: ay, x2: bx, y2: by, class: cls, "vector-effect": "non-scaling-stroke" });
  };
  const poly = (ids, cls) => {
    const pts = ids.filter(at).map((id) => P(id).join(","));
    return pts.length > 1 ? s("polyline", { points: pts.join(" "), class: cls, "vector-effect": "non-scaling-stroke" }) : null;
  };
  const visitedAt = new Map();
  view.order.forEach((id, i) => {
    if (!visitedAt.has(id)) visitedAt.set(id, []);
    visitedAt.get(id).push(i);
  });
  const node = (id, cls, text) => {
    const [x, y] = P(id);
    const orders = visitedAt.get(id);
    const title = [id, orders ? `visited at step ${orders.join(", ")}` : "seen, not visited", view.descriptions.get(id)]
      .filter(Boolean)
      .join(" — ");
    return s(
      "g",
      { class: `node ${cls}`, dataset: { vp: id, ...(orders ? { order: String(orders[0]) } : {}) } },
      s("title", {}, title),
      s("circle", { cx: x, cy: y, r: cls.includes("current") ? r * 1.5 : r, "vector-effect": "non-scaling-stroke" }),
      text === undefined ? null : s("text", { x, y: y + r * 0.42, "font-size": r * 1.15, "text-anchor": "middle" }, text),
    );
  };
  const frontier = new Set(view.frontier);
  const visited = new Set(view.order);
  const background = view.background.length <= 20000 ? view.background : [];
  return s(
    "svg",
    {
      class: "map",
      viewBox: `${x0} ${-y1} ${x1 - x0} ${y1 - y0}`,
      preserveAspectRatio: "xMidYMid meet",
      role: "img",
      "aria-label": label,
    },
    s("g", { class: "env" }, background.map(([a, b]) => line(a, b, "env-edge"))),
    s("g", { class: "seen" }, view.edges.map(([a, b]) => line(a, b, "seen-edge"))),
    view.reference ? poly(view.reference, "reference") : null,
    poly(view.order, "route"),
    view.next && view.current ? line(view.current, view.next, "next-move") : null,
    s("g", { class: "frontier" }, [...frontier].filter(at).map((id) => node(id, "frontier"))),
    view.reference ? s("g", { class: "ref-nodes" }, view.reference.filter((id) => at(id) && !visited.has(id) && !frontier.has(id)).map((id) => node(id, "ref"))) : null,
    s(
      "g",
      { class: "visited" },
      [...visited].filter(at).map((id) => {
        const cls = ["visited", id === view.current ? "current" : "", id === view.wrong ? "wrong" : ""].join(" ");
        return node(id, cls, String(visitedAt.get(id)[0]));
      }),
    ),
  );
}
