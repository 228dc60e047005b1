// Puck World training: the form that launches a job (POST /v1/jobs), and the panel that follows
// one job (status, progress, the reward plot, cancel).

import { ACTIVE, get, post } from "./api.js";
import { onResize } from "./draw.js";
import { followJob } from "./events.js";
import { fmtDuration, fmtInt, fmtNum, shortId } from "./format.js";
import { showJson } from "./jsonview.js";
import { clearError, showError } from "./notify.js";
import { drawRewardPlot, RewardSeries } from "./plot.js";

export function initTraining({ onWatch, onJob, onEnd }) {
  const form = document.getElementById("train-form");
  const el = {
    submit: document.getElementById("train-submit"),
    panel: document.getElementById("job-panel"),
    empty: document.getElementById("job-empty"),
    status: document.getElementById("job-status"),
    link: document.getElementById("job-link"),
    stream: document.getElementById("job-stream"),
    cancel: document.getElementById("job-cancel"),
    progress: document.getElementById("job-progress"),
    figures: document.getElementById("job-figures"),
    error: document.getElementById("job-error"),
    plot: document.getElementById("reward-plot"),
  };
  let job = null;
  let series = null;
  let follower = null;
  let watching = 0;

  function drawPlot() {
    drawRewardPlot(el.plot, series ? series.points() : []);
  }

  function render() {
    if (!job) return;
    el.panel.hidden = false;
    el.empty.hidden = true;
    el.status.textContent = job.cancel_requested && ACTIVE.has(job.status) ? "cancelling" : job.status;
    el.status.dataset.status = job.status;
    el.link.textContent = `${job.environment.replace("_", " ")} \u00b7 job ${shortId(job.id)}`;
    el.link.title = job.id;
    el.link.href = `/v1/jobs/${job.id}`;
    const { epoch, epochs } = job.progress;
    el.progress.max = epochs;
    el.progress.value = epoch;
    el.progress.textContent = `${fmtInt(epoch)} / ${fmtInt(epochs)}`;
    const parts = [`epoch ${fmtInt(epoch)} of ${fmtInt(epochs)}`, `${fmtDuration(job.elapsed_seconds)} of training`];
    if (ACTIVE.has(job.status) && job.remaining_seconds !== null) parts.push(`about ${fmtDuration(job.remaining_seconds)} left`);
    if (job.mean_return_10 !== null) parts.push(`mean return of the last 10: ${fmtNum(job.mean_return_10, 1)}`);
    parts.push(`attempt ${fmtInt(job.attempts)} of ${fmtInt(job.max_attempts)}`, `seed ${job.seed}`);
    el.figures.textContent = parts.join(" \u00b7 ");
    el.error.hidden = !job.error;
    el.error.textContent = job.error || "";
    el.cancel.disabled = !ACTIVE.has(job.status) || job.cancel_requested;
  }

  async function update(next) {
    job = next;
    render();
    onJob && onJob(next);
    if (!series) return;
    try {
      await series.refresh();
      clearError("history");
    } catch (error) {
      showError("history", error);
    }
    drawPlot();
  }

  async function watch(jobId) {
    if (follower) follower.close();
    follower = null;
    const token = ++watching;
    let first;
    try {
      first = await get(`/v1/jobs/${encodeURIComponent(jobId)}`);
      clearError("job");
    } catch (error) {
      showError("job", error);
      return;
    }
    if (token !== watching) return;   // another job was picked meanwhile
    series = new RewardSeries(jobId);
    job = first;
    if (window.location.hash !== `#job=${jobId}`) history.replaceState(null, "", `#job=${jobId}`);
    onWatch && onWatch(first);
    drawPlot();
    await update(first);
    follower = followJob(jobId, {
      onJob: (j) => {
        if (job && job.id === j.id) update(j);
      },
      onError: (error) => showError("job", error),
      onMode: (mode) => {
        el.stream.textContent = mode;
      },
      onEnd: (j) => {
        el.stream.textContent = "ended";
        onEnd && onEnd(j);
      },
    });
  }

  function readForm() {
    const data = new FormData(form);
    const body = { environment: "puck_world" };
    const num = (name, parse) => {
      const raw = String(data.get(name) || "").trim();
      return raw === "" ? undefined : parse(raw);
    };
    body.epochs = num("epochs", Number);
    const lr = num("learning_rate", Number);
    if (lr !== undefined) body.learning_rate = lr;
    const seed = num("seed", (raw) => (/^\d+$/.test(raw) ? BigInt(raw) : Number(raw)));
    if (seed !== undefined) body.seed = seed;
    body.objective = data.get("objective");
    body.trajectories_per_update = num("trajectories_per_update", Number) ?? 1;
    return body;
  }

  function markFields(errors) {
    for (const input of form.querySelectorAll("input, select")) {
      const message = errors[`/${input.name}`];
      input.toggleAttribute("aria-invalid", !!message);
      let note = input.parentElement.querySelector(".field-error");
      if (message) {
        if (!note) {
          note = document.createElement("span");
          note.className = "field-error";
          input.parentElement.append(note);
        }
        note.textContent = message;
      } else if (note) {
        note.remove();
      }
    }
  }

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    el.submit.disabled = true;
    try {
      const created = await post("/v1/jobs", readForm());
      markFields({});
      clearError("train");
      await watch(created.id);
    } catch (error) {
      markFields(error.fieldErrors ? error.fieldErrors() : {});
      showError("train", error);
    } finally {
      el.submit.disabled = false;
    }
  });

  el.cancel.addEventListener("click", async () => {
    if (!job) return;
    el.cancel.disabled = true;
    try {
      await update(await post(`/v1/jobs/${job.id}/cancel`));
      clearError("cancel");
    } catch (error) {
      showError("cancel", error);
      render();
    }
  });

  el.link.addEventListener("click", (event) => {
    if (!job) return;
    event.preventDefault();
    showJson(`/v1/jobs/${job.id}`);
  });

  onResize([el.plot], drawPlot);
  return { watch, current: () => job };
}
