// The Personalizer loop's page (#loop): the API key's loop (one loop per key; the one loop without
// authentication), its challengers over time with their anytime-valid intervals (GET
// /personalizer/v1.0/score-history), the promotions and rollbacks marked when the champion changed
// (GET .../history), the challengers' current scores (GET .../challengers), the loop's rollout
// settings (GET .../safe-rollout) and the audit log in words. The chart is the policy page's
// (rollout.js) on a time axis: a loop's events carry no version, so its points are placed at the
// time of the last event they read, and its promotions and rollbacks at their time.
// Refreshed every few seconds while it is open and the tab is visible.

import { personalizerGet } from "./api.js";
import { colors, onResize } from "./draw.js";
import { fmtInt, fmtNum, fmtTime, shortId } from "./format.js";
import { clearError, showError } from "./notify.js";
import { drawRolloutPlot, nameOf } from "./rollout.js";

const REFRESH_MS = 2500;
const BASE = "/personalizer/v1.0";
const ROW_LABELS = ["", "", "events", "estimate", "champion", "ESS", "eligible"];

const plural = (n, what) => `${fmtInt(n)} ${what}${n === 1 ? "" : "s"}`;
const clock = (ms) => new Date(ms).toLocaleTimeString(undefined, { hour: "2-digit", minute: "2-digit", second: "2-digit" });

function interval(e) {
  if (!e || e.estimate === null) return "\u2013";
  return `${fmtNum(e.estimate, 3)} [${fmtNum(e.lower, 3)}, ${fmtNum(e.upper, 3)}]`;
}

/** The time axis: points at the time of the last event they read, events at their own. */
function timeAxis(now) {
  return {
    point: (p) => Date.parse(p.logTime),
    event: (e) => Date.parse(e.createdAt),
    end: now,
    left: (x) => clock(x),
    right: (x) => `${clock(x)} (time of the loop's log)`,
  };
}

/** What a loop's audit event says in one line. */
function describeEvent(e, names) {
  const who = `${e.trigger}, ${e.actor}`;
  const versions = `v${fmtInt(e.fromVersion)} \u2192 v${fmtInt(e.toVersion)}`;
  const d = e.details || {};
  if (e.kind === "promotion") {
    const what = d.source === "applyFromEvaluation"
      ? `of ${d.policyName} from evaluation ${shortId(d.evaluationId)}`
      : `of ${names.get(e.challengerId) || shortId(e.challengerId)}`;
    const b = d.bound;
    const why = d.forced ? ": forced" : b
      ? `: lower ${fmtNum(b.challengerLower, 3)} > loop's ${d.rule === "lower_vs_lower" ? "lower" : "upper"} ` +
        `${fmtNum(d.rule === "lower_vs_lower" ? b.championLower : b.championUpper, 3)}`
      : "";
    return `${fmtTime(e.createdAt)} promotion ${what} (${who}), ${versions}${why}`;
  }
  const guard = e.trigger === "guard"
    ? `: window upper ${fmtNum(d.windowUpper, 3)} < previous lower ${fmtNum(d.previousChampionLower, 3)}`
    : "";
  return `${fmtTime(e.createdAt)} rollback (${who}), ${versions}${guard}`;
}

export function initLoopView() {
  const el = {
    section: document.getElementById("loop"),
    status: document.getElementById("loop-status"),
    body: document.getElementById("loop-body"),
    plot: document.getElementById("loop-plot"),
    legend: document.getElementById("loop-legend"),
    rows: document.getElementById("loop-rows"),
    events: document.getElementById("loop-events"),
  };
  let open = false;
  let generation = 0;
  let timer = null;
  let state = null;   // {scores, events, board, settings, policy, series}

  function draw() {
    if (!state || el.body.hidden) return;
    drawRolloutPlot(el.plot, state.series, state.events, state.scores.rewardRange, timeAxis(Date.now()));
  }

  function render() {
    const { scores, history, board, settings, policy } = state;
    const c = colors();
    // rollout.js's drawing reads a challenger's id and an event's challenger as /v1 names them.
    state.series = scores.value.map((item, i) => ({
      ...item, challenger_id: item.challengerId, color: c.series[i % c.series.length],
    }));
    state.events = history.value.map((e) => ({ ...e, challenger_id: e.challengerId }));
    const guard = settings.rollbackGuard
      ? `rollback guard: window ${fmtInt(settings.rollbackGuard.window)} at ${settings.rollbackGuard.confidence}` +
        (settings.guardArmed ? " (armed)" : "")
      : "no rollback guard";
    el.status.textContent =
      `Champion ${policy.name}: ${policy.arguments} (version ${fmtInt(board.championVersion)}). ` +
      `Rule ${settings.rule}, confidence ${settings.confidence}, reward range [${settings.rewardRange.join(", ")}], ` +
      `${guard}, auto-optimization ${board.isAutoOptimizationEnabled ? "on" : "off"}; ` +
      `${plural(board.value.length, "active challenger")}, ` +
      `${plural(state.events.filter((e) => e.kind === "promotion").length, "promotion")}, ` +
      `${plural(state.events.filter((e) => e.kind === "rollback").length, "rollback")}.`;
    const anything = scores.value.length || state.events.length;
    el.body.hidden = !anything;
    if (!anything) {
      el.status.textContent += " No challengers: POST /personalizer/v1.0/challengers adds one (docs/rollout.md).";
      return;
    }
    el.legend.replaceChildren(
      ...state.series.map((s) => {
        const li = document.createElement("li");
        li.dataset.challenger = s.challengerId;
        const swatch = document.createElement("span");
        swatch.className = "swatch";
        swatch.style.background = s.color;
        li.append(swatch, `${nameOf(s)} (${s.arguments}${s.status === "promoted" ? ", promoted" : ""})`);
        return li;
      }),
      (() => {
        const li = document.createElement("li");
        const swatch = document.createElement("span");
        swatch.className = "swatch";
        swatch.style.background = c.muted;
        li.append(swatch, "the loop's champion, over each challenger's events (dashed)");
        return li;
      })(),
    );
    el.rows.replaceChildren(...(board.value.length ? board.value.map((item) => {
      const tr = document.createElement("tr");
      tr.dataset.challenger = item.id;
      tr.dataset.eligible = String(item.eligible);
      const cells = [nameOf(item), item.arguments, fmtInt(item.estimate.events), interval(item.estimate),
        interval(item.champion), fmtNum(item.estimate.effectiveSampleSize, 0), item.eligible ? "yes" : "no"];
      cells.forEach((text, i) => {
        const td = document.createElement("td");
        td.textContent = text;
        if (i >= 2 && i <= 5) td.className = "num";
        if (i === 1) td.className = "mono";
        if (ROW_LABELS[i]) td.dataset.label = ROW_LABELS[i];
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
    const names = new Map(scores.value.map((s) => [s.challengerId, nameOf(s)]));
    el.events.replaceChildren(...state.events.map((e) => {
      const li = document.createElement("li");
      li.dataset.kind = e.kind;
      li.dataset.trigger = e.trigger;
      li.textContent = describeEvent(e, names);
      return li;
    }));
    draw();
  }

  async function refresh() {
    if (!open || document.hidden) return;
    const gen = generation;
    try {
      const [scores, history, board, settings, policy] = await Promise.all([
        personalizerGet(`${BASE}/score-history`),
        personalizerGet(`${BASE}/history`),
        personalizerGet(`${BASE}/challengers`),
        personalizerGet(`${BASE}/safe-rollout`),
        personalizerGet(`${BASE}/configurations/policy`),
      ]);
      if (gen !== generation) return;
      state = { scores, history, board, settings, policy };
      render();
      clearError("loop");
    } catch (error) {
      if (gen !== generation) return;
      showError("loop", error);
    }
  }

  function schedule() {
    clearTimeout(timer);
    timer = setTimeout(async () => {
      await refresh();
      if (open) schedule();
    }, REFRESH_MS);
  }

  document.addEventListener("visibilitychange", () => {
    if (!document.hidden && open) refresh();
  });
  onResize([el.plot], () => draw());

  function show() {
    if (!open) {
      generation += 1;
      open = true;
      state = null;
      el.body.hidden = true;
      el.status.textContent = "Loading the loop\u2026";
    }
    el.section.hidden = false;
    schedule();
    return refresh();
  }

  function hide() {
    if (!open) return;
    generation += 1;
    open = false;
    state = null;
    clearTimeout(timer);
    el.section.hidden = true;
    clearError("loop");
  }

  return { show, hide, refresh };
}
