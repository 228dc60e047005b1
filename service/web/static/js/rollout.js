// The policy page's safe rollout: each challenger and the champion over the policy's versions,
// with their anytime-valid intervals (GET /v1/policies/{id}/score-history), the promotions and
// rollbacks marked where the champion changed (GET /v1/policies/{id}/history), the challengers'
// current scores (GET /v1/policies/{id}/challengers) and the audit log written out.
// policy.js refreshes it with the rest of the page.

import { get } from "./api.js";
import { colors, drawAxes, fit, onResize } from "./draw.js";
import { fmtInt, fmtNum, fmtTime, shortId } from "./format.js";
import { clearError, showError } from "./notify.js";

const BAND_ALPHA = 0.16;     // a challenger's interval, under its line
const CHAMPION_ALPHA = 0.12;
const ROW_LABELS = ["", "", "events", "estimate", "champion", "ESS", "eligible"];

export function nameOf(c) {
  return c.name || shortId(c.challenger_id || c.id);
}

export const plural = (n, what) => `${fmtInt(n)} ${what}${n === 1 ? "" : "s"}`;

function interval(e) {
  if (!e || e.estimate === null) return "\u2013";
  return `${fmtNum(e.estimate, 3)} [${fmtNum(e.lower, 3)}, ${fmtNum(e.upper, 3)}]`;
}

/** What an audit event says in one line. */
function describeEvent(e, names) {
  const who = `${e.trigger}, ${e.actor}`;
  const versions = `v${fmtInt(e.from_version)} \u2192 v${fmtInt(e.to_version)}`;
  if (e.kind === "promotion") {
    const b = e.details.bound || {};
    const why = e.details.forced ? "forced" :
      `lower ${fmtNum(b.challenger_lower, 3)} > champion's ${e.details.rule === "lower_vs_lower" ? "lower" : "upper"} ` +
      `${fmtNum(e.details.rule === "lower_vs_lower" ? b.champion_lower : b.champion_upper, 3)}`;
    return `${fmtTime(e.created_at)} promotion of ${names.get(e.challenger_id) || shortId(e.challenger_id)} ` +
      `(${who}), ${versions}: ${why}`;
  }
  const guard = e.trigger === "guard"
    ? `: window upper ${fmtNum(e.details.window_upper, 3)} < previous lower ${fmtNum(e.details.previous_champion_lower, 3)}`
    : "";
  return `${fmtTime(e.created_at)} rollback (${who}), ${versions}${guard}`;
}

/**
 * The x-axis of a policy's chart: its versions (the reward log's position, which every
 * challenger's points and every event share), up to the current one; an event's line sits just
 * after the version it replaced.
 */
export function versionAxis(lastVersion) {
  return {
    point: (p) => p.log_version,
    event: (e) => e.from_version + 0.5,
    end: lastVersion,
    left: (x) => `v${fmtInt(x)}`,
    right: (x) => `policy version ${fmtInt(x)}`,
  };
}

/**
 * The chart: x is given by `axis` (versionAxis for a policy; a loop's is time: loop.js), y the
 * reward range the bounds assume. Each challenger is a line
 * at its estimate over a band from its lower to its upper bound, broken where its scores started
 * afresh; the champion, scored beside each challenger over the same decisions, is the grey
 * dashed line and band; a promotion is a vertical line in the challenger's colour at the version
 * it replaced, a rollback a red one.
 */
export function drawRolloutPlot(canvas, series, events, range, axis) {
  const { ctx, w, h } = fit(canvas);
  const c = colors();
  const m = { left: 52, right: 14, top: 22, bottom: 24 };
  const pw = Math.max(10, w - m.left - m.right);
  const ph = Math.max(10, h - m.top - m.bottom);
  const [low, high] = range;
  let xMin = Infinity;
  let xMax = -Infinity;
  let points = 0;
  for (const s of series) {
    for (const p of s.points) {
      xMin = Math.min(xMin, axis.point(p));
      xMax = Math.max(xMax, axis.point(p));
      points += 1;
    }
  }
  for (const e of events) {
    xMin = Math.min(xMin, Math.floor(axis.event(e)));
    xMax = Math.max(xMax, Math.ceil(axis.event(e)));
  }
  xMax = Math.max(xMax, axis.end);
  if (!Number.isFinite(xMin)) xMin = 0;
  if (xMax <= xMin) xMax = xMin + 1;
  canvas.dataset.series = String(series.filter((s) => s.points.length).length);
  canvas.dataset.points = String(points);
  canvas.dataset.promotions = String(events.filter((e) => e.kind === "promotion").length);
  canvas.dataset.rollbacks = String(events.filter((e) => e.kind === "rollback").length);
  const X = (v) => m.left + (pw * (v - xMin)) / (xMax - xMin);
  const Y = (v) => m.top + ph * (1 - (Math.min(Math.max(v, low), high) - low) / (high - low));

  drawAxes(ctx, c, m, pw, ph, [low, high, ...(low < 0 && high > 0 ? [0] : [])], Y);
  if (low < 0 && high > 0) {
    ctx.strokeStyle = c.faint;
    ctx.setLineDash([5, 15]);
    ctx.beginPath();
    ctx.moveTo(m.left, Y(0));
    ctx.lineTo(m.left + pw, Y(0));
    ctx.stroke();
    ctx.setLineDash([]);
  }
  ctx.textBaseline = "top";
  ctx.textAlign = "left";
  ctx.fillText(axis.left(xMin), m.left, m.top + ph + 6);
  ctx.textAlign = "right";
  ctx.fillText(axis.right(xMax), m.left + pw, m.top + ph + 6);

  if (!points) {
    ctx.fillStyle = c.muted;
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillText("no scores yet: the workers score challengers as rewards arrive", m.left + pw / 2, m.top + ph / 3);
  }

  // Runs of points of one segment (a board started afresh begins a new run).
  const runs = (s) => {
    const out = [];
    for (const p of s.points) {
      if (!out.length || out[out.length - 1][0].segment !== p.segment) out.push([]);
      out[out.length - 1].push(p);
    }
    return out;
  };
  const band = (run, side, color, alpha) => {
    const shown = run.filter((p) => p[side].estimate !== null);
    if (!shown.length) return;
    ctx.fillStyle = color;
    ctx.globalAlpha = alpha;
    ctx.beginPath();
    shown.forEach((p, i) => (i ? ctx.lineTo : ctx.moveTo).call(ctx, X(axis.point(p)), Y(p[side].upper)));
    for (let i = shown.length - 1; i >= 0; i--) ctx.lineTo(X(axis.point(shown[i])), Y(shown[i][side].lower));
    ctx.closePath();
    ctx.fill();
    ctx.globalAlpha = 1;
  };
  const line = (run, side, color, width, dash) => {
    const shown = run.filter((p) => p[side].estimate !== null);
    if (!shown.length) return;
    ctx.strokeStyle = color;
    ctx.fillStyle = color;
    ctx.lineWidth = width;
    ctx.setLineDash(dash);
    ctx.beginPath();
    shown.forEach((p, i) => (i ? ctx.lineTo : ctx.moveTo).call(ctx, X(axis.point(p)), Y(p[side].estimate)));
    ctx.stroke();
    ctx.setLineDash([]);
    if (shown.length === 1) {
      ctx.beginPath();
      ctx.arc(X(axis.point(shown[0])), Y(shown[0][side].estimate), 3, 0, 2 * Math.PI);
      ctx.fill();
    }
  };
  series.forEach((s) => runs(s).forEach((run) => band(run, "champion", c.muted, CHAMPION_ALPHA)));
  series.forEach((s) => runs(s).forEach((run) => band(run, "estimate", s.color, BAND_ALPHA)));
  series.forEach((s) => runs(s).forEach((run) => line(run, "champion", c.muted, 1.5, [6, 4])));
  series.forEach((s) => runs(s).forEach((run) => line(run, "estimate", s.color, 2, [])));

  // The promotions and rollbacks, where the champion changed, labelled above the plot.
  const byId = new Map(series.map((s) => [s.challenger_id, s]));
  let labelRight = -Infinity;
  for (const e of [...events].sort((a, b) => axis.event(a) - axis.event(b))) {
    const x = Math.round(X(axis.event(e))) + 0.5;
    const promoted = e.kind === "promotion" ? byId.get(e.challenger_id) : null;
    const color = e.kind === "rollback" ? c.bad : promoted ? promoted.color : c.fg;
    ctx.strokeStyle = color;
    ctx.lineWidth = 1.5;
    ctx.setLineDash(e.trigger === "manual" ? [3, 3] : []);
    ctx.beginPath();
    ctx.moveTo(x, m.top - 4);
    ctx.lineTo(x, m.top + ph);
    ctx.stroke();
    ctx.setLineDash([]);
    const label = e.kind === "promotion" ? `\u25b2 ${promoted ? nameOf(promoted) : "promotion"}` : `\u21a9 rollback`;
    ctx.font = `bold 11px ${c.font}`;
    const tw = ctx.measureText(label).width;
    const lx = Math.min(Math.max(x - tw / 2, m.left), m.left + pw - tw);
    const ly = lx < labelRight + 4 ? m.top + 4 : m.top - 18;   // a second row when they would touch
    if (ly === m.top - 18) labelRight = lx + tw;
    ctx.fillStyle = c.surface;
    ctx.globalAlpha = 0.85;
    ctx.fillRect(lx - 2, ly - 1, tw + 4, 14);
    ctx.globalAlpha = 1;
    ctx.fillStyle = color;
    ctx.textAlign = "left";
    ctx.textBaseline = "top";
    ctx.fillText(label, lx, ly);
  }
}

/**
 * The legend, the challengers' table and the audit log of a safe-rollout panel: the policy page's
 * (here) and the loop page's (loop.js), whose APIs name the same fields differently (snake_case
 * under /v1, camelCase under /personalizer). `series` is the chart's (`challenger_id` and `color`
 * set), `rows` the challengers' current scores, `events` the audit log; `how` says what differs:
 * `kind(item)` the learner shown, `ess(estimate)` its effective sample size, `kindClass` the
 * learner cell's class if any, `championLabel` the champion's legend entry and `describe(event)`
 * an event's line.
 */
export function renderRolloutLists(el, series, rows, events, { kind, ess, kindClass, championLabel, describe }) {
  const c = colors();
  el.legend.replaceChildren(
    ...series.map((s) => {
      const li = document.createElement("li");
      li.dataset.challenger = s.challenger_id;
      const swatch = document.createElement("span");
      swatch.className = "swatch";
      swatch.style.background = s.color;
      li.append(swatch, `${nameOf(s)} (${kind(s)}${s.status === "promoted" ? ", promoted" : ""})`);
      return li;
    }),
    (() => {
      const li = document.createElement("li");
      const swatch = document.createElement("span");
      swatch.className = "swatch";
      swatch.style.background = c.muted;
      li.append(swatch, championLabel);
      return li;
    })(),
  );
  el.rows.replaceChildren(...(rows.length ? rows.map((item) => {
    const tr = document.createElement("tr");
    tr.dataset.challenger = item.id;
    tr.dataset.eligible = String(item.eligible);
    const cells = [nameOf(item), kind(item), fmtInt(item.estimate.events), interval(item.estimate),
      interval(item.champion), fmtNum(ess(item.estimate), 0), item.eligible ? "yes" : "no"];
    cells.forEach((text, i) => {
      const td = document.createElement("td");
      td.textContent = text;
      if (i >= 2 && i <= 5) td.className = "num";
      if (i === 1 && kindClass) td.className = kindClass;
      if (ROW_LABELS[i]) td.dataset.label = ROW_LABELS[i];   // shown before the value on a phone
      tr.append(td);
    });
    return tr;
  }) : [(() => {
    const tr = document.createElement("tr");
    const td = document.createElement("td");
    td.colSpan = 7;
    td.className = "empty";
    td.textContent = "no active challengers";
    tr.append(td);
    return tr;
  })()]));
  el.events.replaceChildren(...events.map((e) => {
    const li = document.createElement("li");
    li.dataset.kind = e.kind;
    li.dataset.trigger = e.trigger;
    li.textContent = describe(e);
    return li;
  }));
}

export function initRolloutPanel() {
  const el = {
    status: document.getElementById("rollout-status"),
    body: document.getElementById("rollout-body"),
    plot: document.getElementById("rollout-plot"),
    legend: document.getElementById("rollout-legend"),
    rows: document.getElementById("rollout-rows"),
    events: document.getElementById("rollout-events"),
  };
  let policyId = null;
  let generation = 0;
  let state = null;   // {scores, events, board}: the latest answers

  function draw() {
    if (!state || el.body.hidden) return;
    const { scores, events } = state;
    drawRolloutPlot(el.plot, state.series, events, scores.reward_range, versionAxis(scores.champion_version));
  }

  function render() {
    const { scores, events, board } = state;
    const c = colors();
    state.series = scores.items.map((item, i) => ({ ...item, color: c.series[i % c.series.length] }));
    const anything = scores.items.length || events.length;
    el.body.hidden = !anything;
    el.status.textContent = anything
      ? `Rule ${board.rule}, confidence ${board.confidence}, reward range [${board.reward_range.join(", ")}]; ` +
        `${plural(board.items.length, "active challenger")}, ` +
        `${plural(events.filter((e) => e.kind === "promotion").length, "promotion")}, ` +
        `${plural(events.filter((e) => e.kind === "rollback").length, "rollback")}.`
      : "No challengers: POST /v1/policies/{id}/challengers adds one (docs/rollout.md).";
    if (!anything) return;
    const names = new Map(scores.items.map((s) => [s.challenger_id, nameOf(s)]));
    renderRolloutLists(el, state.series, board.items, events, {
      kind: (item) => item.learner.kind,
      ess: (estimate) => estimate.effective_sample_size,
      championLabel: "champion, over each challenger's decisions (dashed)",
      describe: (e) => describeEvent(e, names),
    });
    draw();
  }

  async function refresh() {
    if (!policyId) return;
    const gen = generation;
    const id = encodeURIComponent(policyId);
    try {
      const [scores, history, board] = await Promise.all([
        get(`/v1/policies/${id}/score-history`),
        get(`/v1/policies/${id}/history`),
        get(`/v1/policies/${id}/challengers`),
      ]);
      if (gen !== generation) return;
      state = { scores, events: history.items, board };
      render();
      clearError("rollout");
    } catch (error) {
      if (gen !== generation || error.status === 404) return;   // the policy page says it is gone
      showError("rollout", error);
    }
  }

  onResize([el.plot], () => draw());

  return {
    show(id) {
      if (id === policyId) return;
      generation += 1;
      policyId = id;
      state = null;
      el.body.hidden = true;
      el.status.textContent = "";
    },
    refresh,
    hide() {
      generation += 1;
      policyId = null;
      state = null;
      clearError("rollout");
    },
  };
}
