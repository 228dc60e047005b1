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
import { drawRolloutPlot, nameOf, plural, renderRolloutLists } from "./rollout.js";

const REFRESH_MS = 2500;
const BASE = "/personalizer/v1.0";
const clock = (ms) => new Date(ms).toLocaleTimeString(undefined, { hour: "2-digit", minute: "2-digit", second: "2-digit" });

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
    const names = new Map(state.series.map((s) => [s.challengerId, nameOf(s)]));
    renderRolloutLists(el, state.series, board.value, state.events, {
      kind: (item) => item.arguments,
      ess: (estimate) => estimate.effectiveSampleSize,
      kindClass: "mono",
      championLabel: "the loop's champion, over each challenger's events (dashed)",
      describe: (e) => describeEvent(e, names),
    });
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
