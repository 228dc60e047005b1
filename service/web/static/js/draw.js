// Canvas helpers shared by the examples: crisp drawing at any devicePixelRatio, the page's
// colours (CSS custom properties, so light and dark themes both work), and the article's
// probability view.

import { fmtNum, fmtPercent } from "./format.js";

/** Size the canvas's backing store to its CSS box; returns a context in CSS pixels. */
export function fit(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth));
  const h = Math.max(1, Math.round(canvas.clientHeight));
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  return { ctx, w, h };
}

let palette = null;

export function colors() {
  if (!palette) {
    const css = getComputedStyle(document.documentElement);
    const v = (name) => css.getPropertyValue(name).trim();
    palette = {
      fg: v("--fg"), muted: v("--muted"), faint: v("--faint"), accent: v("--accent"),
      good: v("--good"), bad: v("--bad"), surface: v("--surface"), font: v("--font-mono"),
      series: [1, 2, 3, 4].map((i) => v(`--series-${i}`)),
    };
  }
  return palette;
}

if (window.matchMedia) {
  window.matchMedia("(prefers-color-scheme: dark)").addEventListener("change", () => { palette = null; });
}

/** Redraw `draw` whenever any of `elements` changes size. */
export function onResize(elements, draw) {
  if (!("ResizeObserver" in window)) {
    window.addEventListener("resize", draw);
    return;
  }
  const observer = new ResizeObserver(() => draw());
  for (const el of elements) observer.observe(el);
}

/**
 * One head's probabilities as bars, each labelled "name: 42%"; `chosen` (an index or -1) is
 * drawn in the accent colour, `target` (an index or -1) is outlined.
 */
export function drawDistribution(canvas, probabilities, names, { chosen = -1, target = -1 } = {}) {
  const { ctx, w, h } = fit(canvas);
  const c = colors();
  const n = names.length;
  const pad = 6;
  const labelH = 18;
  const slot = (w - pad * 2) / n;
  const barW = Math.min(slot * 0.6, 90);
  const top = labelH + 4;
  const bottom = h - labelH - 2;
  ctx.font = `13px ${c.font}`;
  // Names too wide for their slot (a head of many actions) shrink, then give way to indices.
  const fits = () => names.every((name) => ctx.measureText(name).width <= slot - 2);
  let labels = names;
  if (!fits()) ctx.font = `10px ${c.font}`;
  if (!fits()) labels = names.map((_, i) => String(i));
  ctx.textAlign = "center";
  ctx.lineWidth = 1;
  ctx.strokeStyle = c.faint;
  ctx.beginPath();
  ctx.moveTo(pad, bottom + 0.5);
  ctx.lineTo(w - pad, bottom + 0.5);
  ctx.stroke();
  for (let i = 0; i < n; i++) {
    const p = probabilities ? probabilities[i] : null;
    const cx = pad + slot * (i + 0.5);
    const x = cx - barW / 2;
    if (p !== null && p !== undefined) {
      const bh = Math.max(1, (bottom - top) * p);
      ctx.fillStyle = i === chosen ? c.accent : c.muted;
      ctx.globalAlpha = i === chosen ? 1 : 0.55;
      ctx.fillRect(x, bottom - bh, barW, bh);
      ctx.globalAlpha = 1;
      ctx.fillStyle = c.fg;
      ctx.textBaseline = "bottom";
      ctx.fillText(fmtPercent(p), cx, bottom - bh - 3);
    }
    if (i === target) {
      ctx.strokeStyle = c.good;
      ctx.lineWidth = 2;
      ctx.strokeRect(x - 3, top - 2, barW + 6, bottom - top + 4);
      ctx.lineWidth = 1;
    }
    ctx.fillStyle = i === chosen ? c.accent : c.fg;
    ctx.textBaseline = "top";
    ctx.fillText(labels[i], cx, bottom + 3);
  }
}

/** A plot's left and bottom axes in the plot box (margins `m`, width `pw`, height `ph`), and the
 * value of each of `ticks` written left of the axis at height `Y(value)`; leaves the font set. */
export function drawAxes(ctx, c, m, pw, ph, ticks, Y) {
  ctx.font = `12px ${c.font}`;
  ctx.lineWidth = 1;
  ctx.strokeStyle = c.faint;
  ctx.beginPath();
  ctx.moveTo(m.left + 0.5, m.top);
  ctx.lineTo(m.left + 0.5, m.top + ph);
  ctx.lineTo(m.left + pw, m.top + ph + 0.5);
  ctx.stroke();
  ctx.fillStyle = c.muted;
  ctx.textAlign = "right";
  ctx.textBaseline = "middle";
  for (const v of ticks) ctx.fillText(fmtNum(v, Math.abs(v) < 10 && v !== 0 ? 1 : 0), m.left - 6, Y(v));
}
