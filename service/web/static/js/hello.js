// Hello World, as in the article: each step asks the service for a decision on the constant
// state [1], rewards it (+1 for the chosen target, -1 otherwise) with one online update, and
// shows the three probabilities moving toward the target.

import { del, get, post } from "./api.js";
import { drawDistribution, onResize } from "./draw.js";
import { fmtInt, fmtProb, fmtSigned, shortId } from "./format.js";
import { clearError, showError } from "./notify.js";

const STORE = "pgs.helloPolicy";   // the page's own Hello World policy, kept across reloads
const RECENT = 100;                // mean reward over this many steps

export function initHello(onPolicyChange) {
  const el = {
    canvas: document.getElementById("hello-canvas"),
    list: document.getElementById("hello-probabilities"),
    run: document.getElementById("hello-run"),
    reset: document.getElementById("hello-reset"),
    speed: document.getElementById("hello-speed"),
    status: document.getElementById("hello-status"),
    targets: [...document.querySelectorAll("#hello .target")],
  };
  let policy = null;
  let target = 1;                   // the article's default: middle
  let running = false;
  let loop = null;                  // the promise of the running loop
  let steps = 0;
  let recent = [];
  let shown = null;                 // {probabilities, chosen, reward, version}

  const names = () => (policy ? policy.heads[0].actions : ["left", "middle", "right"]);

  function draw() {
    drawDistribution(el.canvas, shown && shown.probabilities, names(), {
      chosen: shown && shown.chosen !== undefined ? shown.chosen : -1,
      target,
    });
  }

  function render() {
    const labels = names();
    [...el.list.children].forEach((li, i) => {
      const p = shown ? shown.probabilities[i] : null;
      li.dataset.action = labels[i];
      li.dataset.probability = p === null ? "" : String(p);
      li.classList.toggle("is-target", i === target);
      li.classList.toggle("is-chosen", !!shown && shown.chosen === i);
      li.querySelector(".name").textContent = labels[i];
      li.querySelector(".value").textContent = p === null ? "\u2013" : fmtProb(p);
    });
    el.targets.forEach((b, i) => {
      b.textContent = labels[i];
      b.setAttribute("aria-pressed", String(i === target));
    });
    el.run.textContent = running ? "Pause" : "Start";
    el.run.setAttribute("aria-pressed", String(running));
    if (!policy) {
      el.status.textContent = "No policy yet: pick the rewarded action or press Start.";
    } else {
      const mean = recent.length ? recent.reduce((a, b) => a + b, 0) / recent.length : null;
      const parts = [`Policy ${shortId(policy.id)}`, `version ${fmtInt(shown ? shown.version : policy.version)}`,
        `${fmtInt(steps)} steps on this page`];
      if (mean !== null) parts.push(`mean reward of the last ${fmtInt(recent.length)}: ${fmtSigned(mean, 2)}`);
      if (shown && shown.reward !== undefined) parts.push(`last: ${labels[shown.chosen]} ${fmtSigned(shown.reward, 0)}`);
      el.status.textContent = parts.join(" \u00b7 ");
      el.status.title = policy.id;
    }
    draw();
  }

  async function loadStored() {
    let id = null;
    try { id = localStorage.getItem(STORE); } catch { id = null; }
    if (!id) return null;
    try {
      return await get(`/v1/policies/${encodeURIComponent(id)}`);
    } catch (error) {
      if (error.status === 404) {
        forget();
        return null;
      }
      throw error;
    }
  }

  function remember(p) {
    try { localStorage.setItem(STORE, p.id); } catch { /* not kept across reloads, still works */ }
  }

  function forget() {
    try { localStorage.removeItem(STORE); } catch { /* nothing kept */ }
  }

  async function create() {
    const p = await post("/v1/policies", { template: "hello_world", name: "dashboard hello world" });
    remember(p);
    return p;
  }

  function adopt(p) {
    policy = p;
    steps = 0;
    recent = [];
    shown = null;
    onPolicyChange && onPolicyChange();
  }

  /** The probabilities now, from a dry-run decision (not stored, changes nothing). */
  async function peek() {
    const d = await post(`/v1/policies/${policy.id}/decisions`, { state: [1], record: false });
    shown = { probabilities: d.heads[0].probabilities, version: d.policy_version };
  }

  async function step() {
    const d = await post(`/v1/policies/${policy.id}/decisions`, { state: [1] });
    const head = d.heads[0];
    const reward = head.index === target ? 1 : -1;
    const r = await post(`/v1/decisions/${d.id}/reward`, { reward });
    steps += 1;
    recent.push(reward);
    if (recent.length > RECENT) recent.shift();
    shown = { probabilities: head.probabilities, chosen: head.index, reward, version: r.policy_version };
  }

  function pause(ms) {
    return new Promise((resolve) => setTimeout(resolve, Math.max(0, ms)));
  }

  function start() {
    if (running) return;
    running = true;
    render();
    loop = (async () => {
      try {
        if (!policy) adopt((await loadStored()) || (await create()));
        while (running) {
          const t0 = performance.now();
          await step();
          clearError("hello");
          requestAnimationFrame(render);
          const rate = Number(el.speed.value);
          await pause(rate > 0 ? 1000 / rate - (performance.now() - t0) : 0);
        }
      } catch (error) {
        if (error.status === 404) {   // deleted elsewhere: the next start makes a new one
          forget();
          policy = null;
        }
        showError("hello", error);
      } finally {
        running = false;
        render();
      }
    })();
  }

  async function stop() {
    running = false;
    if (loop) await loop;
    loop = null;
  }

  el.run.addEventListener("click", () => (running ? stop() : start()));
  el.targets.forEach((b, i) =>
    b.addEventListener("click", () => {
      target = i;
      render();
      start();
    }),
  );
  el.reset.addEventListener("click", async () => {
    const wasRunning = running;
    el.reset.disabled = true;
    try {
      await stop();
      const old = policy;
      adopt(await create());
      await peek();
      render();
      if (old) {
        // The page's scratch policy: a reset throws it away rather than leave one per click.
        await del(`/v1/policies/${old.id}`).catch((error) => {
          if (error.status !== 404) throw error;
        });
      }
      clearError("hello");
      if (wasRunning) start();
    } catch (error) {
      showError("hello", error);
    } finally {
      el.reset.disabled = false;
      render();
    }
  });

  onResize([el.canvas], draw);
  render();
  // Show where a policy kept from an earlier visit stands, without changing it.
  (async () => {
    try {
      const p = await loadStored();
      if (p && !policy) {
        adopt(p);
        await peek();
        render();
      }
    } catch (error) {
      showError("hello", error);
    }
  })();

  return { policyId: () => (policy ? policy.id : null) };
}
