// Puck World replay: an episode of the policy's current theta (GET /v1/policies/{id}/rollout),
// drawn as the article draws it (target x, puck o, dashed trail), one step per frame; when an
// episode ends the next one is fetched, so a policy in training shows its progress. Beside it,
// the policy's two distributions at the puck's position, from dry-run decisions
// (`record: false`: nothing stored, nothing learned).

import { get, post, withQuery } from "./api.js";
import { colors, drawDistribution, fit, onResize } from "./draw.js";
import { fmtInt, fmtNum, shortId } from "./format.js";
import { clearError, showError } from "./notify.js";

const WORLD = 500;          // the article's arena, 500 x 500, y down
const MARGIN = 20;          // world units shown beyond each edge (the puck is not clipped)
const HOLD_FRAMES = 45;     // frames the end of an episode stays on screen
const ASK_EVERY_MS = 100;   // distributions are refreshed at most this often
const RETRY_MS = 3000;

/** A policy of Puck World's shape: a 4-number state, a horizontal and a vertical head. */
export function isPuckWorld(policy) {
  return policy.features === 4 && policy.heads.length === 2;
}

export function initReplay() {
  const el = {
    canvas: document.getElementById("replay-canvas"),
    status: document.getElementById("replay-status"),
    horizontal: document.getElementById("dist-horizontal"),
    vertical: document.getElementById("dist-vertical"),
    distStatus: document.getElementById("dist-status"),
  };
  let policy = null;
  let rollout = null;
  let t = 0;
  let hold = 0;
  let fetching = false;
  let retryAt = 0;
  let visible = true;
  let probe = null;          // [x, y] in world units while the pointer asks about a position
  let probeUntil = 0;
  let asking = false;
  let askedAt = 0;
  let dist = null;           // {probabilities: [prx, pry], chosen: [ax, ay] | null}
  let generation = 0;        // bumps when another policy is shown: late answers are dropped

  const view = WORLD + 2 * MARGIN;
  const toCanvas = (w) => (v) => ((v + MARGIN) / view) * w;

  function drawWorld() {
    const { ctx, w, h } = fit(el.canvas);
    const c = colors();
    const X = toCanvas(w);
    const Y = toCanvas(h);
    ctx.strokeStyle = c.faint;
    ctx.lineWidth = 1;
    ctx.strokeRect(X(0) + 0.5, Y(0) + 0.5, X(WORLD) - X(0), Y(WORLD) - Y(0));
    if (!rollout) {
      ctx.fillStyle = c.muted;
      ctx.font = `14px ${c.font}`;
      ctx.textAlign = "center";
      ctx.fillText(policy ? "fetching an episode\u2026" : "no policy to replay", w / 2, h / 2);
      return;
    }
    const states = rollout.states;
    const s = states[Math.min(t, states.length - 1)];
    // target x
    ctx.strokeStyle = c.fg;
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(X(s[2]) - 6, Y(s[3]) - 6);
    ctx.lineTo(X(s[2]) + 6, Y(s[3]) + 6);
    ctx.moveTo(X(s[2]) - 6, Y(s[3]) + 6);
    ctx.lineTo(X(s[2]) + 6, Y(s[3]) - 6);
    ctx.stroke();
    // trail, dashed as in the article
    ctx.strokeStyle = c.muted;
    ctx.lineWidth = 1.5;
    ctx.setLineDash([5, 15]);
    ctx.beginPath();
    ctx.moveTo(X(states[0][0]), Y(states[0][1]));
    for (let i = 1; i <= Math.min(t, states.length - 1); i++) ctx.lineTo(X(states[i][0]), Y(states[i][1]));
    ctx.stroke();
    ctx.setLineDash([]);
    // puck o
    ctx.strokeStyle = c.accent;
    ctx.lineWidth = 2.5;
    ctx.beginPath();
    ctx.arc(X(s[0]), Y(s[1]), 5, 0, 2 * Math.PI);
    ctx.stroke();
    if (probe) {
      ctx.strokeStyle = c.good;
      ctx.setLineDash([3, 3]);
      ctx.beginPath();
      ctx.arc(X(probe[0]), Y(probe[1]), 7, 0, 2 * Math.PI);
      ctx.stroke();
      ctx.setLineDash([]);
    }
    ctx.fillStyle = c.muted;
    ctx.font = `12px ${c.font}`;
    ctx.textAlign = "left";
    ctx.textBaseline = "top";
    ctx.fillText(`step ${fmtInt(Math.min(t, states.length - 1))} / ${fmtInt(states.length - 1)}`, 6, 6);
    el.canvas.dataset.step = String(t);
  }

  function drawDistributions() {
    const heads = policy ? policy.heads : [{ actions: ["left", "none", "right"] }, { actions: ["up", "none", "down"] }];
    const chosen = dist && dist.chosen ? dist.chosen : [-1, -1];
    drawDistribution(el.horizontal, dist && dist.probabilities[0], heads[0].actions, { chosen: chosen[0] });
    drawDistribution(el.vertical, dist && dist.probabilities[1], heads[1].actions, { chosen: chosen[1] });
  }

  function describe(r) {
    const end = r.reached ? "reached the target" : `did not reach the target in ${fmtInt(r.steps)} steps`;
    return `Policy ${shortId(r.policy_id)}, version ${fmtInt(r.policy_version)}: an episode of ${fmtInt(r.steps)} steps, ` +
      `return ${fmtNum(r.return, 1)}, ${end}.`;
  }

  async function fetchRollout() {
    if (!policy || fetching) return;
    fetching = true;
    const gen = generation;
    try {
      const r = await get(withQuery(`/v1/policies/${policy.id}/rollout`, { max_steps: 300 }));
      if (gen !== generation) return;
      rollout = r;
      t = 0;
      hold = 0;
      el.status.textContent = describe(r);
      el.canvas.dataset.rollouts = String(Number(el.canvas.dataset.rollouts || 0) + 1);
      clearError("replay");
    } catch (error) {
      if (gen !== generation) return;
      if (error.status === 422) {  // not a Puck World policy: say so, and stop asking
        el.status.textContent = error.problem.detail || error.message;
        policy = null;
      } else {
        showError("replay", error);
        retryAt = performance.now() + RETRY_MS;
      }
    } finally {
      fetching = false;
    }
  }

  async function ask() {
    if (!policy || asking) return;
    const state = probe ? [probe[0], probe[1], WORLD / 2, WORLD / 2] : rollout && rollout.states[Math.min(t, rollout.states.length - 1)];
    if (!state) return;
    const chosen = !probe && rollout && t < rollout.actions.length ? rollout.actions[t] : null;
    if (probe && rollout) {
      state[2] = rollout.states[0][2];
      state[3] = rollout.states[0][3];
    }
    const where = probe ? `at (${fmtInt(state[0])}, ${fmtInt(state[1])})` : `at step ${fmtInt(t)}`;
    asking = true;
    askedAt = performance.now();
    const gen = generation;
    try {
      const d = await post(`/v1/policies/${policy.id}/decisions`, { state, record: false });
      if (gen !== generation) return;
      dist = { probabilities: d.heads.map((hd) => hd.probabilities), chosen };
      drawDistributions();
      el.distStatus.textContent = `${where}, from a dry-run decision of version ${fmtInt(d.policy_version)}` +
        (chosen ? "; the action the episode took is highlighted" : "");
      clearError("distributions");
    } catch (error) {
      if (gen === generation) showError("distributions", error);
      askedAt = performance.now() + RETRY_MS;
    } finally {
      asking = false;
    }
  }

  function tick(now) {
    requestAnimationFrame(tick);
    if (!visible || !policy) return;
    if (probe && probeUntil && now > probeUntil) probe = null;
    if (!rollout) {
      if (!fetching && now >= retryAt) fetchRollout();
      return;
    }
    if (t < rollout.states.length - 1) t += 1;
    else if (++hold >= HOLD_FRAMES && !fetching && now >= retryAt) fetchRollout();
    drawWorld();
    if (now - askedAt >= ASK_EVERY_MS) ask();
  }

  async function show(policyId) {
    if (policy && policy.id === policyId) return;
    generation += 1;
    rollout = null;
    dist = null;
    policy = null;
    el.distStatus.textContent = "";
    el.status.textContent = "Loading the policy\u2026";
    drawDistributions();
    const gen = generation;
    try {
      const p = await get(`/v1/policies/${encodeURIComponent(policyId)}`);
      if (gen !== generation) return;
      if (!isPuckWorld(p)) {
        el.status.textContent = `Policy ${shortId(p.id)} is not a Puck World policy: nothing to replay.`;
        drawWorld();
        return;
      }
      policy = p;
      clearError("replay");
      drawWorld();
      fetchRollout();
    } catch (error) {
      if (gen === generation) showError("replay", error);
    }
  }

  function worldAt(event) {
    const r = el.canvas.getBoundingClientRect();
    return [((event.clientX - r.left) / r.width) * view - MARGIN, ((event.clientY - r.top) / r.height) * view - MARGIN];
  }

  el.canvas.addEventListener("pointermove", (event) => {
    if (event.pointerType === "touch") return;
    probe = worldAt(event);
    probeUntil = 0;
  });
  el.canvas.addEventListener("pointerleave", () => {
    if (!probeUntil) probe = null;
  });
  el.canvas.addEventListener("pointerdown", (event) => {
    if (event.pointerType !== "touch") return;
    probe = worldAt(event);
    probeUntil = performance.now() + 2500;
  });

  if ("IntersectionObserver" in window) {
    new IntersectionObserver((entries) => {
      visible = entries.some((e) => e.isIntersecting);
    }).observe(el.canvas);
  }
  onResize([el.canvas, el.horizontal, el.vertical], () => {
    drawWorld();
    drawDistributions();
  });
  drawWorld();
  drawDistributions();
  requestAnimationFrame(tick);
  /** Start a new episode now (the policy changed a lot, e.g. its job ended). */
  function refresh() {
    if (policy) fetchRollout();
  }

  return { show, refresh, current: () => (policy ? policy.id : null) };
}
