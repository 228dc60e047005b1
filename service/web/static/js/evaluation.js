// The policy page's offline evaluation: start one on the policy's logged decisions
// (POST /v1/policies/{id}/evaluations) with the candidates ticked, follow it (GET
// /v1/evaluations/{id}, once a second while it is queued or running), and show the latest one's
// candidates side by side: each estimator's estimate and 95% interval (drawIntervalPlot), with
// the observed mean reward as the reference line, and a table with ESS, the largest weight and
// the unsupported share.

import { ACTIVE, get, post, withQuery } from "./api.js";
import { onResize } from "./draw.js";
import { fmtInt, fmtNum, fmtPercent, shortId } from "./format.js";
import { clearError, showError } from "./notify.js";
import { drawIntervalPlot } from "./plot.js";

const POLL_MS = 1000;
const ESTIMATORS = ["ips", "snips", "dr"];
const CHOICES = {   // a checkbox's value -> the candidate it asks for
  current: { kind: "current" },
  greedy: { kind: "current", mode: "greedy" },
  uniform: { kind: "uniform" },
  logging: { kind: "logging" },
};

function label(c) {
  const name = c.kind === "policy" ? `policy ${shortId(c.policy_id)}` : c.kind;
  return ["current", "theta", "policy"].includes(c.kind) && c.mode === "greedy" ? `${name}, greedy` : name;
}

function interval(e) {
  if (!e) return "\u2013";
  return `${fmtNum(e.estimate, 3)} [${fmtNum(e.low, 3)}, ${fmtNum(e.high, 3)}]`;
}

export function initEvaluationPanel() {
  const el = {
    form: document.getElementById("evaluation-form"),
    start: document.getElementById("evaluation-start"),
    status: document.getElementById("evaluation-status"),
    progress: document.getElementById("evaluation-progress"),
    plot: document.getElementById("evaluation-plot"),
    table: document.getElementById("evaluation-table"),
    rows: document.getElementById("evaluation-rows"),
    warnings: document.getElementById("evaluation-warnings"),
  };
  let policyId = null;
  let shown = null;        // the evaluation on screen
  let generation = 0;      // bumps when another policy is shown: late answers are dropped
  let timer = null;

  function render() {
    const ev = shown;
    el.form.dataset.evaluation = ev ? ev.id : "";
    el.form.dataset.status = ev ? ev.status : "";
    if (!ev) {
      el.status.textContent = "No evaluation yet: tick the candidates and press Evaluate.";
      el.progress.hidden = true;
      el.table.hidden = true;
      el.warnings.replaceChildren();
      drawIntervalPlot(el.plot, [], { names: ESTIMATORS, empty: "no evaluation yet" });
      return;
    }
    const { done, total } = ev.progress;
    el.progress.hidden = !ACTIVE.has(ev.status);
    el.progress.max = total || 1;
    el.progress.value = done;
    if (ACTIVE.has(ev.status)) {
      el.status.textContent = `Evaluation ${shortId(ev.id)} ${ev.status}: ` +
        (total === null ? "counting the window\u2026" : `${fmtInt(done)} of ${fmtInt(total)} decision reads`);
    } else if (ev.status === "succeeded") {
      el.status.textContent = `Evaluation ${shortId(ev.id)}: ${fmtInt(ev.decisions)} rewarded decisions, ` +
        `observed mean reward ${fmtNum(ev.observed_mean, 3)} (the dashed line).`;
    } else {
      el.status.textContent = `Evaluation ${shortId(ev.id)} ${ev.status}${ev.error ? `: ${ev.error}` : "."}`;
    }
    el.status.dataset.status = ev.status;
    const rows = ev.candidates.map((c) => ({ label: label(c), estimates: c.estimates }));
    drawIntervalPlot(el.plot, ev.status === "succeeded" ? rows : [], {
      names: ESTIMATORS,
      reference: ev.observed_mean,
      empty: ev.status === "succeeded" ? "no rewarded decisions in the window" : "estimates come when it ends",
    });
    el.table.hidden = ev.status !== "succeeded";
    el.rows.replaceChildren(...ev.candidates.map((c) => {
      const tr = document.createElement("tr");
      tr.dataset.kind = c.kind;
      tr.dataset.mode = c.mode;
      const cells = [label(c), ...ESTIMATORS.map((n) => interval(c.estimates && c.estimates[n])),
        fmtNum(c.effective_sample_size, 0), fmtNum(c.max_weight, 2),
        c.unsupported_share === null ? "\u2013" : fmtPercent(c.unsupported_share)];
      cells.forEach((text, i) => {
        const td = document.createElement("td");
        td.textContent = text;
        if (i) td.className = "num";
        if (i >= 1 && i <= ESTIMATORS.length) {
          const e = c.estimates && c.estimates[ESTIMATORS[i - 1]];
          td.dataset.estimator = ESTIMATORS[i - 1];
          td.dataset.value = e ? String(e.estimate) : "";
        }
        tr.append(td);
      });
      return tr;
    }));
    const notes = [];
    for (const c of ev.candidates) for (const w of c.warnings) notes.push(`${label(c)}: ${w}`);
    el.warnings.replaceChildren(...notes.map((text) => {
      const li = document.createElement("li");
      li.textContent = text;
      return li;
    }));
  }

  function follow(gen) {
    clearTimeout(timer);
    if (!shown || !ACTIVE.has(shown.status)) return;
    timer = setTimeout(async () => {
      try {
        const ev = await get(`/v1/evaluations/${encodeURIComponent(shown.id)}`);
        if (gen !== generation) return;
        shown = ev;
        render();
        clearError("evaluation");
      } catch (error) {
        if (gen !== generation) return;
        showError("evaluation", error);
      }
      follow(gen);
    }, POLL_MS);
  }

  async function loadLatest(gen) {
    try {
      const page = await get(withQuery(`/v1/policies/${encodeURIComponent(policyId)}/evaluations`, { limit: 1 }));
      if (gen !== generation) return;
      shown = page.items.length ? page.items[0] : null;
      render();
      follow(gen);
    } catch (error) {
      if (gen !== generation || error.status === 404) return;   // the policy page says it is gone
      showError("evaluation", error);
    }
  }

  el.form.addEventListener("submit", async (event) => {
    event.preventDefault();
    if (!policyId) return;
    const ticked = [...el.form.querySelectorAll("input[name=candidate]:checked")].map((i) => CHOICES[i.value]);
    if (!ticked.length) {
      el.status.textContent = "Tick at least one candidate.";
      return;
    }
    const gen = generation;
    el.start.disabled = true;
    try {
      const ev = await post(`/v1/policies/${encodeURIComponent(policyId)}/evaluations`, { candidates: ticked });
      if (gen !== generation) return;
      shown = ev;
      render();
      clearError("evaluation");
      follow(gen);
    } catch (error) {
      if (gen === generation) showError("evaluation", error);
    } finally {
      el.start.disabled = false;
    }
  });
  onResize([el.plot], () => render());

  return {
    show(id) {
      if (id === policyId) return;
      generation += 1;
      policyId = id;
      shown = null;
      render();
      loadLatest(generation);
    },
    hide() {
      generation += 1;
      policyId = null;
      shown = null;
      clearTimeout(timer);
      clearError("evaluation");
    },
  };
}
