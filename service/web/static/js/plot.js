// The article's "Average Reward per 10 Epochs": the mean trajectory return of each block of 10
// epochs, on the article's y-range [min(R, -1), max(R, 1)] with a dashed line at zero. The same
// drawing (drawMeanPlot) shows a policy's mean reward per block of rewards (policy.js).

import { get, withQuery } from "./api.js";
import { colors, drawAxes, fit } from "./draw.js";
import { fmtInt, fmtNum } from "./format.js";

export const WINDOW = 10;

const mean = (xs) => xs.reduce((a, b) => a + b, 0) / xs.length;

/**
 * A job's 10-epoch means, kept up to date incrementally: the first load reads the API's own
 * windows (`?window=10`, compact even for long jobs); after that only the epochs past the last
 * complete window are read (`?since=`), and new windows are completed here.
 */
export class RewardSeries {
  constructor(jobId) {
    this.jobId = jobId;
    this.windows = [];       // complete windows: {epoch, mean_return, count}
    this.partial = [];       // returns of the epochs after the last complete window
    this.lastEpoch = 0;
    this.loaded = false;
    this.busy = null;
    this.again = false;
  }

  /** Fetch what is new; concurrent calls share one request chain and the last one always runs. */
  refresh() {
    if (this.busy) {
      this.again = true;
      return this.busy;
    }
    this.busy = (async () => {
      do {
        this.again = false;
        await this.fetchNew();
      } while (this.again);
    })().finally(() => {
      this.busy = null;
    });
    return this.busy;
  }

  async fetchNew() {
    const base = `/v1/jobs/${encodeURIComponent(this.jobId)}/history`;
    if (!this.loaded) {
      const w = await get(withQuery(base, { window: WINDOW }));
      this.windows = w.points.filter((p) => p.count === WINDOW);
      this.lastEpoch = this.windows.length ? this.windows[this.windows.length - 1].epoch : 0;
      this.loaded = true;
    }
    const h = await get(withQuery(base, { since: this.lastEpoch }));
    for (const p of h.points) {
      if (p.epoch <= this.lastEpoch) continue;
      this.partial.push(p.return);
      this.lastEpoch = p.epoch;
      if (this.partial.length === WINDOW) {
        this.windows.push({ epoch: p.epoch, mean_return: mean(this.partial), count: WINDOW });
        this.partial = [];
      }
    }
  }

  /** Every point to plot; the last may be a partial window, as the API's own windows are. */
  points() {
    if (!this.partial.length) return this.windows;
    return [...this.windows, { epoch: this.lastEpoch, mean_return: mean(this.partial), count: this.partial.length }];
  }
}

/** The x-axis spans the epochs done so far, as the article's plot does: the curve keeps its
 * shape readable early in a long job; the progress bar says how far along the job is. */
export function drawRewardPlot(canvas, points) {
  drawMeanPlot(canvas, points.map((p) => ({ x: p.epoch, y: p.mean_return })), {
    unit: "epoch",
    empty: "waiting for the first epochs\u2026",
  });
}

/**
 * Means over blocks, in the article's style: y from min(y, -1) to max(y, 1) with a dashed line
 * at zero, x from 0 to the last point's x (`unit` names it: "epoch 60"), the latest value
 * written beside the curve with `digits` decimals. Points are {x, y}, x increasing.
 */
export function drawMeanPlot(canvas, points, { unit, empty, digits = 1 }) {
  const { ctx, w, h } = fit(canvas);
  const c = colors();
  const m = { left: 52, right: 14, top: 12, bottom: 24 };
  const pw = Math.max(10, w - m.left - m.right);
  const ph = Math.max(10, h - m.top - m.bottom);
  canvas.dataset.points = String(points.length);
  canvas.dataset.last = points.length ? String(points[points.length - 1].y) : "";

  let min = -1;   // the article's range: never narrower than [-1, 1]
  let max = 1;
  for (const p of points) {   // a loop, not Math.min(...): a long history has too many points to spread
    min = Math.min(min, p.y);
    max = Math.max(max, p.y);
  }
  const xMax = Math.max(points.length ? points[points.length - 1].x : 0, 1);
  const X = (x) => m.left + (pw * x) / xMax;
  const Y = (v) => m.top + ph * (1 - (v - min) / (max - min));

  drawAxes(ctx, c, m, pw, ph, [0, ...[max, min].filter((v) => Math.abs(Y(v) - Y(0)) > 14)], Y);
  ctx.textBaseline = "top";
  ctx.textAlign = "left";
  ctx.fillText("0", m.left, m.top + ph + 6);
  ctx.textAlign = "right";
  ctx.fillText(points.length ? `${unit} ${fmtInt(xMax)}` : `${unit}s`, m.left + pw, m.top + ph + 6);

  // the article's dashed zero line
  ctx.strokeStyle = c.muted;
  ctx.setLineDash([5, 15]);
  ctx.beginPath();
  ctx.moveTo(m.left, Y(0));
  ctx.lineTo(m.left + pw, Y(0));
  ctx.stroke();
  ctx.setLineDash([]);

  if (!points.length) {
    ctx.fillStyle = c.muted;
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillText(empty, m.left + pw / 2, m.top + ph / 3);
    return;
  }

  // the curve; long runs are drawn as the min-max envelope of each pixel column
  ctx.strokeStyle = c.fg;
  ctx.lineWidth = 2;
  ctx.lineJoin = "round";
  ctx.beginPath();
  if (points.length > pw * 2) {
    let column = -1;
    let lo = 0;
    let hi = 0;
    const flush = () => {
      if (column < 0) return;
      ctx.lineTo(column, Y(hi));
      ctx.lineTo(column, Y(lo));
    };
    ctx.moveTo(X(points[0].x), Y(points[0].y));
    for (const p of points) {
      const col = Math.round(X(p.x));
      if (col !== column) {
        flush();
        column = col;
        lo = hi = p.y;
      } else {
        lo = Math.min(lo, p.y);
        hi = Math.max(hi, p.y);
      }
    }
    flush();
  } else {
    points.forEach((p, i) => (i ? ctx.lineTo(X(p.x), Y(p.y)) : ctx.moveTo(X(p.x), Y(p.y))));
  }
  ctx.stroke();
  if (points.length === 1) {
    ctx.fillStyle = c.fg;
    ctx.beginPath();
    ctx.arc(X(points[0].x), Y(points[0].y), 3, 0, 2 * Math.PI);
    ctx.fill();
  }

  // the latest value, as the article labels it
  const last = points[points.length - 1];
  const label = fmtNum(last.y, digits);
  ctx.font = `bold 13px ${c.font}`;
  const tw = ctx.measureText(label).width;
  const lx = Math.min(X(last.x) + 6, m.left + pw - tw);
  const ly = Y(last.y) + (Y(last.y) < m.top + 20 ? 6 : -18);
  ctx.fillStyle = c.surface;
  ctx.globalAlpha = 0.85;
  ctx.fillRect(lx - 3, ly - 1, tw + 6, 17);
  ctx.globalAlpha = 1;
  ctx.fillStyle = c.accent;
  ctx.textAlign = "left";
  ctx.textBaseline = "top";
  ctx.fillText(label, lx, ly);
}

/**
 * Estimates with their intervals, side by side: one band per candidate, one line per estimator
 * in it (a dot at the estimate, a bar from low to high), on a shared value axis, with a dashed
 * vertical line at `reference` (the observed mean reward). `rows` are
 * {label, estimates: {name: {estimate, low, high} | null}}; `names` orders the estimators.
 */
export function drawIntervalPlot(canvas, rows, { names, reference = null, empty = "no estimates yet" }) {
  const { ctx, w, h } = fit(canvas);
  const c = colors();
  const m = { left: 150, right: 16, top: 10, bottom: 24 };
  const pw = Math.max(10, w - m.left - m.right);
  const ph = Math.max(10, h - m.top - m.bottom);
  const values = [];
  for (const row of rows) {
    for (const name of names) {
      const e = row.estimates && row.estimates[name];
      if (e) values.push(e.estimate, e.low ?? e.estimate, e.high ?? e.estimate);
    }
  }
  if (reference !== null) values.push(reference);
  canvas.dataset.rows = String(rows.length);
  canvas.dataset.intervals = String(values.length ? (values.length - (reference !== null ? 1 : 0)) / 3 : 0);
  canvas.dataset.reference = reference === null ? "" : String(reference);
  ctx.font = `12px ${c.font}`;
  if (!values.length) {
    ctx.fillStyle = c.muted;
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillText(empty, w / 2, h / 2);
    return;
  }
  let lo = Math.min(...values);
  let hi = Math.max(...values);
  const pad = (hi - lo) * 0.08 || Math.abs(hi) * 0.1 || 0.5;
  lo -= pad;
  hi += pad;
  const X = (v) => m.left + (pw * (v - lo)) / (hi - lo);
  const band = ph / rows.length;
  const line = band / (names.length + 1);

  // the value axis: its ends, and zero when it is in range
  ctx.strokeStyle = c.faint;
  ctx.lineWidth = 1;
  ctx.beginPath();
  ctx.moveTo(m.left, m.top + ph + 0.5);
  ctx.lineTo(m.left + pw, m.top + ph + 0.5);
  ctx.stroke();
  ctx.fillStyle = c.muted;
  ctx.textBaseline = "top";
  ctx.textAlign = "left";
  ctx.fillText(fmtNum(lo, 2), m.left, m.top + ph + 6);
  ctx.textAlign = "right";
  ctx.fillText(fmtNum(hi, 2), m.left + pw, m.top + ph + 6);
  if (lo < 0 && hi > 0) {
    ctx.textAlign = "center";
    ctx.fillText("0", X(0), m.top + ph + 6);
  }

  rows.forEach((row, i) => {
    const top = m.top + band * i;
    if (i) {
      ctx.strokeStyle = c.faint;
      ctx.beginPath();
      ctx.moveTo(0, top + 0.5);
      ctx.lineTo(w, top + 0.5);
      ctx.stroke();
    }
    ctx.fillStyle = c.fg;
    ctx.textAlign = "left";
    ctx.textBaseline = "middle";
    ctx.font = `bold 12px ${c.font}`;
    ctx.fillText(row.label, 4, top + line);
    ctx.font = `11px ${c.font}`;
    names.forEach((name, j) => {
      const y = top + line * (j + 1);
      ctx.fillStyle = c.muted;
      ctx.textAlign = "right";
      ctx.fillText(name.toUpperCase(), m.left - 8, y);
      const e = row.estimates && row.estimates[name];
      if (!e) return;
      ctx.strokeStyle = c.accent;
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(X(e.low ?? e.estimate), y);
      ctx.lineTo(X(e.high ?? e.estimate), y);
      ctx.stroke();
      ctx.fillStyle = c.accent;
      ctx.beginPath();
      ctx.arc(X(e.estimate), y, 3.5, 0, 2 * Math.PI);
      ctx.fill();
    });
  });

  // the observed mean, the line every candidate is read against
  if (reference !== null) {
    ctx.strokeStyle = c.fg;
    ctx.lineWidth = 1;
    ctx.setLineDash([4, 4]);
    ctx.beginPath();
    ctx.moveTo(X(reference) + 0.5, m.top);
    ctx.lineTo(X(reference) + 0.5, m.top + ph);
    ctx.stroke();
    ctx.setLineDash([]);
  }
}
