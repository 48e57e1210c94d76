// Small SVG plots (points joined by a line), so that every point is an element a person (and a
// test) can find: <circle class="point"> or, for tracked frames, <path class="tracked">.
const NS = "http://www.w3.org/2000/svg";
const W = 360;
const H = 170;
const PAD = { l: 46, r: 10, t: 10, b: 26 };

function el(name, attrs, parent) {
  const e = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
  if (parent) parent.appendChild(e);
  return e;
}

function fmt(v) {
  if (v === 0) return "0";
  const a = Math.abs(v);
  return a >= 1000 || a < 0.01 ? v.toExponential(1) : v.toPrecision(3).replace(/\.?0+$/, "");
}

/**
 * Plot `points` ([{x, y, kind?, title?}]) into `container`. `kind`: "point" (default),
 * "tracked" (a triangle), "provisional" (hollow) or "refined" (tracked first, then refitted). `opts`: xlabel, ylabel, ymin, ymax, log.
 * Returns {svg, x(xv) -> pixel} for cursors.
 */
export function plot(container, points, opts = {}) {
  container.replaceChildren();
  const svg = el("svg", { viewBox: `0 0 ${W} ${H}`, role: "img", "aria-label": opts.label || "plot" });
  container.appendChild(svg);
  const xs = points.map((p) => p.x);
  const log = !!opts.log;
  const tr = (y) => (log ? Math.log10(Math.max(y, 1e-300)) : y);
  const ys = points.map((p) => tr(p.y));
  const x0 = Math.min(...xs, opts.xmin ?? Infinity);
  const x1 = Math.max(...xs, opts.xmax ?? -Infinity);
  let y0 = opts.ymin !== undefined ? tr(opts.ymin) : Math.min(...ys);
  let y1 = opts.ymax !== undefined ? tr(opts.ymax) : Math.max(...ys);
  if (!(y1 > y0)) {
    y0 -= 0.5;
    y1 += 0.5;
  }
  const px = (x) => PAD.l + (x1 > x0 ? ((x - x0) / (x1 - x0)) * (W - PAD.l - PAD.r) : (W - PAD.l - PAD.r) / 2);
  const py = (y) => H - PAD.b - ((tr(y) - y0) / (y1 - y0)) * (H - PAD.t - PAD.b);
  el("line", { class: "axis", x1: PAD.l, y1: H - PAD.b, x2: W - PAD.r, y2: H - PAD.b }, svg);
  el("line", { class: "axis", x1: PAD.l, y1: PAD.t, x2: PAD.l, y2: H - PAD.b }, svg);
  const yl = (v) => (log ? 10 ** v : v);
  for (const v of [y0, y1]) {
    el("text", { x: PAD.l - 4, y: H - PAD.b - ((v - y0) / (y1 - y0)) * (H - PAD.t - PAD.b) + 4, "text-anchor": "end" }, svg).textContent = fmt(yl(v));
  }
  for (const v of [x0, x1]) {
    el("text", { x: px(v), y: H - PAD.b + 14, "text-anchor": "middle" }, svg).textContent = fmt(v);
  }
  if (opts.xlabel) el("text", { x: (PAD.l + W - PAD.r) / 2, y: H - 2, "text-anchor": "middle" }, svg).textContent = opts.xlabel;
  if (opts.ylabel) el("text", { x: PAD.l + 6, y: PAD.t + 2, "dominant-baseline": "hanging" }, svg).textContent = opts.ylabel;
  if (points.length > 1) {
    el("polyline", { class: "line", points: points.map((p) => `${px(p.x)},${py(p.y)}`).join(" ") }, svg);
  }
  for (const p of points) {
    const x = px(p.x);
    const y = py(p.y);
    let mark;
    if (p.kind === "tracked") {
      mark = el("path", { class: "tracked", d: `M${x},${y - 5}L${x + 4.5},${y + 3.5}L${x - 4.5},${y + 3.5}Z` }, svg);
    } else {
      const cls = p.kind === "provisional" || p.kind === "refined" ? p.kind : "point";
      mark = el("circle", { class: cls, cx: x, cy: y, r: 3.5 }, svg);
    }
    mark.dataset.x = String(p.x);
    el("title", {}, mark).textContent = p.title || `${fmt(p.x)}: ${fmt(p.y)}`;
  }
  let cursor = null;
  return {
    svg,
    cursorAt(xv) {
      if (!cursor) cursor = el("line", { class: "cursor", y1: PAD.t, y2: H - PAD.b }, svg);
      cursor.setAttribute("x1", px(xv));
      cursor.setAttribute("x2", px(xv));
    },
  };
}
