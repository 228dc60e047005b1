// A policy's page (#policy=ID, any policy): is it learning? The mean reward per block of
// rewards (GET /v1/policies/{id}/rewards?window=N), the counts, the version and the options
// that shape its updates (GET /v1/policies/{id}), and each head's probabilities for a state the
// user types, from dry-run decisions (`record: false`: nothing stored, nothing learned),
// its challengers over time (rollout.js) and offline evaluations of candidates on its logged
// decisions (evaluation.js).
// Refreshed every few seconds while it is open and the tab is visible, as the lists are.

import { get, post, withQuery } from "./api.js";
import { drawDistribution, onResize } from "./draw.js";
import { initEvaluationPanel } from "./evaluation.js";
import { fmtInt, fmtNum, fmtPercent, fmtProb, shortId } from "./format.js";
import { showJson } from "./jsonview.js";
import { clearError, showError } from "./notify.js";
import { drawMeanPlot } from "./plot.js";
import { isPuckWorld } from "./replay.js";
import { initRolloutPanel } from "./rollout.js";

const REFRESH_MS = 2500;
const MAX_FIELDS = 32;          // beyond this many features, one text box takes the whole state
const MAX_PREFILLED = 1000;     // a longer state starts empty: a box of a million ones helps nobody
const PUCK_FIELDS = ["puck x", "puck y", "target x", "target y"];
const PUCK_STATE = [100, 100, 400, 400];   // puck at the top left, target at the bottom right
const SHOWN_STATE = 8;          // numbers of the asked state written out in the status line

const OBJECTIVES = {   // [shown, title]
  probability: ["probability (the article's)", "updates follow \u2207pr_a"],
  log_probability: ["log probability (REINFORCE)", "updates follow \u2207log pr_a"],
};
const MANY_ACTIONS = 6;         // beyond this, a head's values wrap rather than sit under each bar

/** The state the form starts with: Hello World's [1], a Puck World position, else ones. */
function prefilled(policy) {
  if (isPuckWorld(policy)) return PUCK_STATE;
  return policy.features <= MAX_PREFILLED ? Array(policy.features).fill(1) : [];
}

function describeState(state) {
  const shown = state.slice(0, SHOWN_STATE).map(String);   // as typed: 0.1, not a rounded 0.10
  return `[${shown.join(", ")}${state.length > SHOWN_STATE ? ", \u2026" : ""}]`;
}

const argmax = (xs) => xs.reduce((best, x, i) => (x > xs[best] ? i : best), 0);

export function initPolicyView() {
  const el = {
    section: document.getElementById("policy"),
    id: document.getElementById("policy-id"),
    name: document.getElementById("policy-name"),
    replay: document.getElementById("policy-replay"),
    json: document.getElementById("policy-json"),
    status: document.getElementById("policy-status"),
    body: document.getElementById("policy-body"),
    facts: document.getElementById("policy-facts"),
    plotTitle: document.getElementById("policy-plot-title"),
    window: document.getElementById("policy-window"),
    plot: document.getElementById("policy-plot"),
    form: document.getElementById("policy-state-form"),
    fields: document.getElementById("policy-state-fields"),
    heads: document.getElementById("policy-heads"),
    headsStatus: document.getElementById("policy-heads-status"),
  };
  let policyId = null;        // the id asked for (shown even when it does not exist)
  let policy = null;          // its latest GET, once found
  let history = null;         // its latest /rewards
  let notFound = false;       // a 404: nothing to refresh until the key changes
  let generation = 0;         // bumps when another policy is shown: late answers are dropped
  let loading = null;
  let again = false;
  let timer = null;
  let asked = null;           // {state, version} of the probabilities shown
  let askSeq = 0;             // only the latest dry run is shown
  let decision = null;
  let headViews = [];         // per head: {head, figure, canvas, items}
  const evaluation = initEvaluationPanel();   // offline evaluation of candidates on this log
  const rollout = initRolloutPanel();         // its challengers over time, promotions, rollbacks

  const fact = (name) => el.facts.querySelector(`[data-fact="${name}"]`);

  function setFact(name, text, value) {
    const dd = fact(name);
    dd.textContent = text;
    dd.dataset.value = value === undefined ? "" : String(value);
  }

  function renderFacts() {
    const p = policy;
    const h = history;
    el.name.textContent = `${p.name} \u00b7 ${p.template ? p.template.replace("_", " ") : "custom"}`;
    setFact("decisions", fmtInt(h.decisions), h.decisions);
    setFact("rewards", fmtInt(h.count), h.count);
    setFact("reward-rate", h.decisions ? fmtPercent(h.count / h.decisions) : "\u2013",
      h.decisions ? h.count / h.decisions : undefined);
    const defaults = h.by_source ? h.by_source.default : 0;
    setFact("default-share", h.count ? `${fmtInt(defaults)} (${fmtPercent(defaults / h.count)})` : "\u2013",
      defaults);
    setFact("window", p.reward_wait_seconds === null ? "none: waits forever"
      : `${p.reward_wait_seconds} s, then ${p.default_reward === null ? "no default" : `default ${p.default_reward}`}`,
      p.reward_wait_seconds ?? undefined);
    setFact("mean-reward", fmtNum(h.mean_reward, 3), h.mean_reward ?? undefined);
    setFact("version", fmtInt(p.version), p.version);
    setFact("learning-rate", String(p.learning_rate), p.learning_rate);
    const [objective, gradient] = OBJECTIVES[p.objective] || [p.objective, ""];
    setFact("objective", objective, p.objective);
    fact("objective").title = gradient;
    const b = p.baseline;
    setFact("baseline", b.kind === "running_mean"
      ? `running mean (rate ${b.rate}), b = ${fmtNum(b.value, 4)}`
      : "none (the article's rule)", b.value);
    fact("baseline").dataset.kind = b.kind;
    setFact("floor", p.min_probability ? `${p.min_probability} per action` : "none", p.min_probability);
    setFact("heads", p.heads.map((hd) => `${hd.name} (${hd.actions.length})`).join(", "));
    fact("heads").title = p.heads.map((hd) => `${hd.name}: ${hd.actions.join(", ")}`).join("\n");
  }

  function drawPlot() {
    const points = history
      ? history.windows.map((w) => ({ x: w.index * history.window + w.count, y: w.mean_reward }))
      : [];
    drawMeanPlot(el.plot, points, { unit: "reward", empty: "no rewards yet", digits: 2 });
  }

  /** The form's fields: one per feature (named for Puck World), or one box for a long state. */
  function buildForm() {
    const start = prefilled(policy);
    const names = isPuckWorld(policy) ? PUCK_FIELDS : null;
    const fields = [];
    if (policy.features <= MAX_FIELDS) {
      for (let i = 0; i < policy.features; i++) {
        const label = document.createElement("label");
        label.append(names ? names[i] : `state[${i}]`);
        const input = document.createElement("input");
        Object.assign(input, { type: "number", step: "any", name: `x${i}`, value: String(start[i]) });
        input.inputMode = "decimal";
        input.dataset.index = String(i);
        label.append(input);
        fields.push(label);
      }
    } else {
      const label = document.createElement("label");
      label.className = "wide-field";
      label.append(`State: ${fmtInt(policy.features)} numbers, separated by commas or spaces`);
      const box = document.createElement("textarea");
      box.name = "state";
      box.rows = 3;
      box.spellcheck = false;
      box.value = start.join(", ");
      label.append(box);
      fields.push(label);
    }
    el.fields.replaceChildren(...fields);
  }

  function buildHeads() {
    headViews = policy.heads.map((head) => {
      const figure = document.createElement("figure");
      figure.dataset.head = head.name;
      const caption = document.createElement("figcaption");
      caption.textContent = head.name;
      const canvas = document.createElement("canvas");
      canvas.className = "canvas-dist";
      canvas.setAttribute("aria-label", `${head.name}: each action's probability`);
      const list = document.createElement("ol");
      list.className = head.actions.length > MANY_ACTIONS ? "probabilities many" : "probabilities";
      const items = head.actions.map((action) => {
        const li = document.createElement("li");
        li.dataset.action = action;
        li.dataset.probability = "";
        const name = document.createElement("span");
        name.className = "name";
        name.textContent = action;
        const value = document.createElement("span");
        value.className = "value";
        value.textContent = "\u2013";
        li.append(name, " ", value);
        list.append(li);
        return li;
      });
      figure.append(caption, canvas, list);
      return { head, figure, canvas, items };
    });
    el.heads.replaceChildren(...headViews.map((v) => v.figure));
  }

  function drawHeads() {
    headViews.forEach((view, h) => {
      const probabilities = decision ? decision.heads[h].probabilities : null;
      drawDistribution(view.canvas, probabilities, view.head.actions, {
        chosen: probabilities ? argmax(probabilities) : -1,
      });
      view.items.forEach((li, a) => {
        const p = probabilities ? probabilities[a] : null;
        li.dataset.probability = p === null ? "" : String(p);
        li.classList.toggle("is-chosen", !!probabilities && argmax(probabilities) === a);
        li.querySelector(".value").textContent = p === null ? "\u2013" : fmtProb(p);
      });
    });
  }

  /** The typed state, or null with the bad fields marked. */
  function readState() {
    const inputs = [...el.fields.querySelectorAll("input, textarea")];
    for (const input of inputs) input.removeAttribute("aria-invalid");
    let state;
    let bad = [];
    if (inputs.length === 1 && inputs[0].name === "state") {
      const words = inputs[0].value.split(/[\s,;]+/).filter(Boolean);
      state = words.map(Number);
      if (state.length !== policy.features || !state.every(Number.isFinite)) bad = inputs;
    } else {
      state = inputs.map((input) => (input.value.trim() === "" ? NaN : Number(input.value)));
      bad = inputs.filter((input, i) => !Number.isFinite(state[i]));
    }
    for (const input of bad) input.setAttribute("aria-invalid", "");
    if (bad.length) {
      el.headsStatus.textContent = `The state needs ${fmtInt(policy.features)} finite number${policy.features > 1 ? "s" : ""}.`;
      el.headsStatus.dataset.error = "";
      return null;
    }
    return state;
  }

  /** A 422's errors point at /state/i: mark those fields. */
  function markStateErrors(error) {
    const pointers = Object.keys(error.fieldErrors ? error.fieldErrors() : {});
    for (const input of el.fields.querySelectorAll("input, textarea")) {
      const index = input.dataset.index;
      const hit = pointers.some((p) => p === "/state" || (index !== undefined && p === `/state/${index}`));
      if (hit) input.setAttribute("aria-invalid", "");
    }
  }

  async function ask(state) {
    const seq = ++askSeq;
    const gen = generation;
    try {
      const d = await post(`/v1/policies/${encodeURIComponent(policyId)}/decisions`, { state, record: false });
      if (gen !== generation || seq !== askSeq) return;
      decision = d;
      asked = { state, version: d.policy_version };
      drawHeads();
      el.heads.dataset.version = String(d.policy_version);
      el.headsStatus.textContent = `For ${describeState(state)}: a dry-run decision of version ` +
        `${fmtInt(d.policy_version)} (nothing recorded); the most probable action is highlighted.`;
      delete el.headsStatus.dataset.error;
      clearError("policy-state");
    } catch (error) {
      if (gen !== generation || seq !== askSeq) return;
      markStateErrors(error);
      showError("policy-state", error);
    }
  }

  async function fetchBoth(gen) {
    const id = encodeURIComponent(policyId);
    try {
      const [p, h] = await Promise.all([
        get(`/v1/policies/${id}`),
        get(withQuery(`/v1/policies/${id}/rewards`, { window: Number(el.window.value) })),
      ]);
      if (gen !== generation) return;
      const first = !policy;
      policy = p;
      history = h;
      el.status.textContent = "";
      el.body.hidden = false;   // before drawing: a hidden canvas has no size
      if (first) {
        buildForm();
        buildHeads();
        drawHeads();
        el.replay.hidden = !isPuckWorld(p);
      }
      renderFacts();
      el.plotTitle.textContent = `Mean reward per ${fmtInt(h.window)} rewards`;
      drawPlot();
      rollout.refresh();   // not awaited: its three reads need not hold up the probabilities
      clearError("policy");
      // Keep the probabilities current: ask again for the same state when theta has moved.
      if (first) {
        const start = prefilled(p);
        if (start.length) await ask(start);
      } else if (asked && asked.version !== p.version) {
        await ask(asked.state);
      }
    } catch (error) {
      if (gen !== generation) return;
      if (error.status === 404) {
        notFound = true;
        policy = null;
        el.body.hidden = true;
        el.replay.hidden = true;
        el.status.textContent = error.problem.detail || error.message;
        el.status.dataset.status = "404";
        clearError("policy");
      } else {
        showError("policy", error);
      }
    }
  }

  /** Fetch what is new; concurrent calls share one request chain and the last one always runs. */
  function refresh() {
    if (!policyId) return Promise.resolve(null);
    notFound = false;
    delete el.status.dataset.status;
    if (loading) {
      again = true;
    } else {
      loading = (async () => {
        do {
          again = false;
          await fetchBoth(generation);
        } while (again);
      })().finally(() => {
        loading = null;
      });
    }
    return loading.then(() => policy);
  }

  function schedule() {
    clearTimeout(timer);
    timer = setTimeout(async () => {
      if (policyId && !notFound && !document.hidden) await refresh();
      if (policyId) schedule();
    }, REFRESH_MS);
  }

  /** Open the page of a policy; resolves to the policy, or null when there is none. */
  function show(id) {
    if (id !== policyId) {
      generation += 1;
      policyId = id;
      policy = null;
      history = null;
      decision = null;
      asked = null;
      headViews = [];
      el.heads.replaceChildren();
      el.fields.replaceChildren();
      el.headsStatus.textContent = "";
      el.body.hidden = true;
      el.replay.hidden = true;
      el.id.textContent = shortId(id);
      el.id.title = id;
      el.name.textContent = "";
      el.json.href = `/v1/policies/${encodeURIComponent(id)}`;
      el.status.textContent = "Loading the policy\u2026";
    }
    el.section.hidden = false;
    evaluation.show(id);
    rollout.show(id);
    schedule();
    return refresh();
  }

  function hide() {
    if (!policyId) return;
    generation += 1;
    policyId = null;
    policy = null;
    clearTimeout(timer);
    evaluation.hide();
    rollout.hide();
    el.section.hidden = true;
    clearError("policy");
    clearError("policy-state");
  }

  el.form.addEventListener("submit", (event) => {
    event.preventDefault();
    if (!policy) return;
    const state = readState();
    if (state) ask(state);
  });
  el.window.addEventListener("change", () => refresh());
  el.json.addEventListener("click", (event) => {
    event.preventDefault();
    if (policyId) showJson(`/v1/policies/${encodeURIComponent(policyId)}`);
  });
  el.replay.addEventListener("click", (event) => {
    event.preventDefault();   // #replay in the address bar would close this page
    document.getElementById("replay").scrollIntoView({ behavior: "smooth", block: "start" });
  });
  document.addEventListener("visibilitychange", () => {
    if (!document.hidden && policyId && !notFound) refresh();
  });
  // The heads' canvases come and go with the policy; their box follows the container's.
  onResize([el.plot, el.heads], () => {
    drawPlot();
    drawHeads();
  });

  return { show, hide, refresh, current: () => (policy ? policy.id : null) };
}
