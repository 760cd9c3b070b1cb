// Inline SVG charts: learning curves (every stored point drawn) and return histograms.

const NS = "http://www.w3.org/2000/svg";
const W = 520, H = 260, M = { top: 16, right: 16, bottom: 40, left: 64 };
const COLORS = ["#2563eb", "#ea580c", "#16a34a", "#9333ea", "#0891b2", "#be123c"];

function s(tag, attrs = {}, text) {
  const el = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  if (text !== undefined) el.textContent = text;
  return el;
}

/** About `count` round tick values covering [lo, hi]. */
function ticks(lo, hi, count = 5) {
  if (lo === hi) return [lo];
  const raw = (hi - lo) / count;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((f) => f * mag).find((st) => st >= raw) || raw;
  const out = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) out.push(+t.toPrecision(12));
  return out;
}

const label = (v) => (Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-3 && v !== 0) ? v.toExponential(1) : +v.toPrecision(4));

function frame(svg, x, y, xs, ys, xLabel, yLabel) {
  const g = s("g", { class: "axes" });
  for (const t of ys) {
    g.append(s("line", { x1: M.left, x2: W - M.right, y1: y(t), y2: y(t), class: "grid" }));
    g.append(s("text", { x: M.left - 6, y: y(t) + 4, "text-anchor": "end" }, label(t)));
  }
  for (const t of xs) {
    g.append(s("line", { x1: x(t), x2: x(t), y1: H - M.bottom, y2: H - M.bottom + 4, class: "tick" }));
    g.append(s("text", { x: x(t), y: H - M.bottom + 16, "text-anchor": "middle" }, label(t)));
  }
  g.append(s("line", { x1: M.left, x2: W - M.right, y1: H - M.bottom, y2: H - M.bottom, class: "axis" }));
  g.append(s("text", { x: (M.left + W - M.right) / 2, y: H - 6, "text-anchor": "middle", class: "axis-label" }, xLabel));
  g.append(s("text", { x: 14, y: (M.top + H - M.bottom) / 2, "text-anchor": "middle", class: "axis-label",
    transform: `rotate(-90 14 ${(M.top + H - M.bottom) / 2})` }, yLabel));
  svg.append(g);
}

/**
 * Lines over x = 1..n (epochs), or over `xs` (one x per value, e.g. env steps) when given.
 * series: [{name, values}] with every stored value drawn.
 * `mark` (an x value) draws a dashed vertical line, e.g. the epoch that was kept.
 */
export function lineChart({ series, xs = null, xLabel = "epoch", yLabel = "", mark = null, title = "" }) {
  const svg = s("svg", { viewBox: `0 0 ${W} ${H}`, class: "chart", role: "img", "aria-label": title || yLabel });
  const all = series.flatMap((d) => d.values.filter((v) => v !== null && isFinite(v)));
  const n = Math.max(...series.map((d) => d.values.length), 1);
  if (!all.length) return svg;
  let lo = Math.min(...all), hi = Math.max(...all);
  if (lo === hi) { lo -= Math.abs(lo) * 0.1 || 1; hi += Math.abs(hi) * 0.1 || 1; }
  const pad = (hi - lo) * 0.05;
  lo -= pad; hi += pad;
  const at = xs ? (j) => xs[j] : (j) => j + 1;
  const x0 = xs ? Math.min(...xs) : 1, x1 = xs ? Math.max(...xs) : n;
  const x = (v) => M.left + ((v - x0) / Math.max(x1 - x0, 1)) * (W - M.left - M.right);
  const y = (v) => H - M.bottom - ((v - lo) / (hi - lo)) * (H - M.top - M.bottom);
  frame(svg, x, y, ticks(x0, x1).filter((t) => Number.isInteger(t)), ticks(lo, hi), xLabel, yLabel);
  if (mark) svg.append(s("line", { x1: x(mark), x2: x(mark), y1: M.top, y2: H - M.bottom, class: "mark" }));
  series.forEach((d, i) => {
    const points = d.values.map((v, j) => (v === null || !isFinite(v) ? null : `${x(at(j)).toFixed(2)},${y(v).toFixed(2)}`));
    const color = COLORS[i % COLORS.length];
    svg.append(s("polyline", { points: points.filter(Boolean).join(" "), fill: "none", stroke: color,
      "stroke-width": 1.8, "data-series": d.name, "data-points": points.filter(Boolean).length }));
    if (d.values.length <= 60) {
      points.forEach((p) => p && svg.append(s("circle", { cx: p.split(",")[0], cy: p.split(",")[1], r: 2.2, fill: color })));
    }
    const lx = M.left + 10 + i * 130;
    svg.append(s("rect", { x: lx, y: M.top, width: 12, height: 3, fill: color }));
    svg.append(s("text", { x: lx + 16, y: M.top + 5, class: "legend" }, d.name));
  });
  return svg;
}

/** A histogram of episode returns, with the mean marked. */
export function histogram(values, { xLabel = "episode return", title = "" } = {}) {
  const svg = s("svg", { viewBox: `0 0 ${W} ${H}`, class: "chart", role: "img", "aria-label": title || xLabel });
  if (!values.length) return svg;
  let lo = Math.min(...values), hi = Math.max(...values);
  if (lo === hi) { lo -= 0.5; hi += 0.5; }
  const bins = Math.min(20, Math.max(5, Math.ceil(Math.sqrt(values.length))));
  const width = (hi - lo) / bins;
  const counts = new Array(bins).fill(0);
  for (const v of values) counts[Math.min(bins - 1, Math.floor((v - lo) / width))]++;
  const top = Math.max(...counts);
  const x = (v) => M.left + ((v - lo) / (hi - lo)) * (W - M.left - M.right);
  const y = (c) => H - M.bottom - (c / top) * (H - M.top - M.bottom);
  frame(svg, x, y, ticks(lo, hi), ticks(0, top).filter((t) => Number.isInteger(t)), xLabel, "episodes");
  counts.forEach((c, i) => {
    if (!c) return;
    const x0 = x(lo + i * width), x1 = x(lo + (i + 1) * width);
    svg.append(s("rect", { x: x0 + 1, y: y(c), width: Math.max(x1 - x0 - 2, 1), height: y(0) - y(c), class: "bar" },
    ));
  });
  const mean = values.reduce((a, b) => a + b, 0) / values.length;
  svg.append(s("line", { x1: x(mean), x2: x(mean), y1: M.top, y2: H - M.bottom, class: "mark" }));
  svg.append(s("text", { x: x(mean), y: M.top - 4, "text-anchor": "middle", class: "legend" }, `mean ${label(mean)}`));
  return svg;
}
