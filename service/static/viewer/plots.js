// Interactive line plots in SVG, from the numbers of result.json (no images): linear or log axes,
// a legend, markers, and the nearest point's values under the mouse.
import { el, fmt } from './common.js';

const NS = 'http://www.w3.org/2000/svg';
const W = 500; const H = 320;
const PAD = { left: 62, right: 34, top: 58, bottom: 46 };
export const COLOURS = ['#0072b2', '#d55e00', '#009e73', '#cc79a7', '#e69f00', '#56b4e9', '#000000', '#f0e442'];
const MARKERS = ['circle', 'square', 'triangle', 'diamond'];

function svg(tag, attrs = {}, text = null) {
  const node = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text !== null) node.textContent = text;
  return node;
}

function niceTicks(lo, hi, count = 6) {
  if (!(hi > lo)) { const d = Math.abs(lo) || 1; lo -= d / 2; hi += d / 2; }
  const raw = (hi - lo) / count;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || 10 * mag;
  const ticks = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) ticks.push(Number(t.toPrecision(12)));
  return { lo: Math.min(lo, ticks[0]), hi: Math.max(hi, ticks[ticks.length - 1]), ticks };
}

function logTicks(lo, hi) {
  const a = Math.floor(Math.log10(lo)); const b = Math.ceil(Math.log10(hi));
  const ticks = [];
  const every = Math.max(1, Math.ceil((b - a) / 6));
  for (let e = a; e <= b; e += every) ticks.push(10 ** e);
  return { lo: 10 ** a, hi: 10 ** b, ticks };
}

/** A tick's label: whole numbers as they are, powers of ten as 1e-3, others with 3 digits. */
function tickLabel(t) {
  if (Number.isInteger(t) && Math.abs(t) < 1e5) return String(t);
  const e = Math.log10(Math.abs(t));
  if (Math.abs(e - Math.round(e)) < 1e-9) return `1e${Math.round(e)}`;
  return String(Number(t.toPrecision(3)));
}

function marker(kind, x, y, colour) {
  const r = 3.6;
  if (kind === 'square') return svg('rect', { x: x - r, y: y - r, width: 2 * r, height: 2 * r, fill: colour });
  if (kind === 'triangle') return svg('path', { d: `M${x},${y - r - 1} L${x + r + 1},${y + r} L${x - r - 1},${y + r} Z`, fill: colour });
  if (kind === 'diamond') return svg('path', { d: `M${x},${y - r - 1} L${x + r + 1},${y} L${x},${y + r + 1} L${x - r - 1},${y} Z`, fill: colour });
  return svg('circle', { cx: x, cy: y, r, fill: colour });
}

/**
 * A plot: ``series`` = [{name, x: [...], y: [...], colour?, marker?, dash?}], ``logX``/``logY``,
 * ``integerX`` (ticks at whole numbers: K).  Returns the element (class "plot", data-series = count).
 */
export function linePlot({ title, xLabel, yLabel, series, logX = false, logY = false, integerX = false }) {
  const shown = series.map((s, i) => ({ colour: COLOURS[i % COLOURS.length], marker: MARKERS[i % MARKERS.length], ...s }))
    .map((s) => ({ ...s, points: s.x.map((x, i) => [x, s.y[i]]).filter(([x, y]) => Number.isFinite(x) && Number.isFinite(y)
      && (!logX || x > 0) && (!logY || y > 0)) }))
    .filter((s) => s.points.length);
  const box = el('div', { class: 'plot', 'data-series': String(shown.length), 'data-title': title });
  const root = svg('svg', { viewBox: `0 0 ${W} ${H}`, role: 'img', 'aria-label': title });
  box.append(root);
  root.append(svg('text', { x: W / 2, y: 18, 'text-anchor': 'middle', 'font-weight': 600 }, title));
  if (!shown.length) {
    root.append(svg('text', { x: W / 2, y: H / 2, 'text-anchor': 'middle' }, 'no data'));
    return box;
  }
  const xs = shown.flatMap((s) => s.points.map((p) => p[0]));
  const ys = shown.flatMap((s) => s.points.map((p) => p[1]));
  const xa = logX ? logTicks(Math.min(...xs), Math.max(...xs)) : niceTicks(Math.min(...xs), Math.max(...xs));
  const ya = logY ? logTicks(Math.min(...ys), Math.max(...ys)) : niceTicks(Math.min(0, Math.min(...ys)), Math.max(...ys));
  if (integerX && !logX) xa.ticks = xa.ticks.filter((t) => Number.isInteger(t));
  const sx = (x) => PAD.left + (W - PAD.left - PAD.right) * (logX ? Math.log10(x / xa.lo) / Math.log10(xa.hi / xa.lo) : (x - xa.lo) / (xa.hi - xa.lo));
  const sy = (y) => H - PAD.bottom - (H - PAD.top - PAD.bottom) * (logY ? Math.log10(y / ya.lo) / Math.log10(ya.hi / ya.lo) : (y - ya.lo) / (ya.hi - ya.lo));
  const grid = svg('g', { class: 'grid' });
  const axis = svg('g', { class: 'axis' });
  for (const t of xa.ticks) {
    grid.append(svg('line', { x1: sx(t), x2: sx(t), y1: PAD.top, y2: H - PAD.bottom }));
    axis.append(svg('text', { x: sx(t), y: H - PAD.bottom + 16, 'text-anchor': 'middle' }, tickLabel(t)));
  }
  for (const t of ya.ticks) {
    grid.append(svg('line', { x1: PAD.left, x2: W - PAD.right, y1: sy(t), y2: sy(t) }));
    axis.append(svg('text', { x: PAD.left - 6, y: sy(t) + 4, 'text-anchor': 'end' }, tickLabel(t)));
  }
  axis.append(svg('path', { d: `M${PAD.left},${PAD.top} V${H - PAD.bottom} H${W - PAD.right}`, fill: 'none' }));
  axis.append(svg('text', { x: (PAD.left + W - PAD.right) / 2, y: H - 10, 'text-anchor': 'middle' }, xLabel));
  axis.append(svg('text', { x: 14, y: (PAD.top + H - PAD.bottom) / 2, 'text-anchor': 'middle',
    transform: `rotate(-90 14 ${(PAD.top + H - PAD.bottom) / 2})` }, yLabel));
  root.append(grid, axis);
  // legend, in rows above the axes
  let lx = PAD.left; let ly = 36;
  shown.forEach((s) => {
    const width = 34 + 6.6 * s.name.length;
    if (lx + width > W - PAD.right) { lx = PAD.left; ly += 15; }
    const g = svg('g', { class: 'legend-entry' });
    g.append(svg('line', { x1: lx, x2: lx + 20, y1: ly - 4, y2: ly - 4, stroke: s.colour, 'stroke-width': 2, 'stroke-dasharray': s.dash || '' }));
    g.append(marker(s.marker, lx + 10, ly - 4, s.colour));
    g.append(svg('text', { x: lx + 26, y: ly }, s.name));
    root.append(g);
    lx += width;
  });
  for (const s of shown) {
    const d = s.points.map(([x, y], i) => `${i ? 'L' : 'M'}${sx(x).toFixed(1)},${sy(y).toFixed(1)}`).join(' ');
    root.append(svg('path', { class: 'series', 'data-name': s.name, d, fill: 'none', stroke: s.colour, 'stroke-width': 2,
      'stroke-dasharray': s.dash || '' }));
    const every = Math.max(1, Math.ceil(s.points.length / 30));
    s.points.forEach(([x, y], i) => { if (i % every === 0 || i === s.points.length - 1) root.append(marker(s.marker, sx(x), sy(y), s.colour)); });
  }
  // the nearest point under the mouse
  const tip = el('div', { class: 'tip' });
  box.append(tip);
  root.addEventListener('mousemove', (event) => {
    const r = root.getBoundingClientRect();
    const mx = ((event.clientX - r.left) / r.width) * W; const my = ((event.clientY - r.top) / r.height) * H;
    let best = null;
    for (const s of shown) {
      for (const [x, y] of s.points) {
        const d = (sx(x) - mx) ** 2 + (sy(y) - my) ** 2;
        if (!best || d < best.d) best = { d, s, x, y };
      }
    }
    if (!best || best.d > 900) { tip.style.display = 'none'; return; }
    tip.textContent = `${best.s.name}: ${xLabel} ${fmt(best.x, 4)}, ${yLabel} ${fmt(best.y, 4)}`;
    tip.style.display = 'block';
    tip.style.left = `${(sx(best.x) / W) * r.width + 8}px`;
    tip.style.top = `${(sy(best.y) / H) * r.height - 24}px`;
  });
  root.addEventListener('mouseleave', () => { tip.style.display = 'none'; });
  return box;
}
