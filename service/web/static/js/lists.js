// The lists of jobs and policies (GET /v1/jobs, GET /v1/policies: items, total, limit, offset),
// refreshed every few seconds while the page is visible, so a job started with curl shows up
// here and can be watched.

import { get, withQuery } from "./api.js";
import { fmtInt, fmtNum, fmtTime, shortId } from "./format.js";
import { jsonLink } from "./jsonview.js";
import { clearError, showError } from "./notify.js";

const LIMIT = 10;
const REFRESH_MS = 2500;

function cell(row, content, className, label) {
  const td = document.createElement("td");
  if (className) td.className = className;
  if (label) td.dataset.label = label;   // shown before the value where the header is hidden
  if (content instanceof Node) td.append(content);
  else td.textContent = content;
  row.append(td);
  return td;
}

function link(href, text, title) {
  const a = document.createElement("a");
  a.href = href;
  a.textContent = text;
  if (title) a.title = title;
  return a;
}

/** An id link over a smaller second line (environment, name). */
function labelled(anchor, sub) {
  const box = document.createElement("span");
  box.className = "labelled";
  anchor.classList.add("mono");
  const small = document.createElement("span");
  small.className = "sub";
  small.textContent = sub;
  small.title = sub;
  box.append(anchor, small);
  return box;
}

function badge(status) {
  const b = document.createElement("span");
  b.className = "badge";
  b.dataset.status = status;
  b.textContent = status;
  return b;
}

function jobRow(job, selected) {
  const tr = document.createElement("tr");
  tr.dataset.id = job.id;
  tr.dataset.status = job.status;
  tr.classList.toggle("selected", job.id === selected);
  cell(tr, labelled(link(`#job=${job.id}`, shortId(job.id), `Watch job ${job.id}`), job.environment.replace("_", " ")));
  cell(tr, badge(job.status));
  const progress = document.createElement("span");
  progress.className = "mini-progress";
  const bar = document.createElement("progress");
  bar.max = job.progress.epochs;
  bar.value = job.progress.epoch;
  const text = document.createElement("span");
  text.textContent = `${fmtInt(job.progress.epoch)} / ${fmtInt(job.progress.epochs)}`;
  progress.append(bar, text);
  cell(tr, progress);
  cell(tr, fmtNum(job.mean_return_10, 1), "num", "return (10)");
  cell(tr, fmtTime(job.created_at), "wide", "created");
  const links = document.createElement("span");
  links.className = "row-links";
  links.append(jsonLink(`/v1/jobs/${job.id}`, "JSON"), jsonLink(`/v1/jobs/${job.id}/history?window=10`, "history"));
  links.lastChild.title = "The article's 10-epoch means";
  cell(tr, links);
  return tr;
}

function policyRow(policy, selected) {
  const tr = document.createElement("tr");
  tr.dataset.id = policy.id;
  tr.classList.toggle("selected", policy.id === selected);
  cell(tr, labelled(link(`#policy=${policy.id}`, shortId(policy.id), `Open policy ${policy.id}`), policy.name));
  cell(tr, policy.template ? policy.template.replace("_", " ") : "custom");
  cell(tr, fmtInt(policy.version), "num", "version");
  const heads = cell(tr, policy.heads.map((h) => String(h.actions.length)).join(" + "), "wide", "actions");
  heads.title = policy.heads.map((h) => `${h.name}: ${h.actions.join(", ")}`).join("\n");
  cell(tr, fmtTime(policy.updated_at), "wide", "updated");
  const links = document.createElement("span");
  links.className = "row-links";
  links.append(jsonLink(`/v1/policies/${policy.id}`, "JSON"), jsonLink(`/v1/policies/${policy.id}/theta`, "theta"));
  cell(tr, links);
  return tr;
}

function pagedList({ name, path, table, total, render, query }) {
  const tbody = table.querySelector("tbody");
  const pager = document.querySelector(`.pager[data-list="${name}"]`);
  const prev = pager.querySelector('[data-page="prev"]');
  const next = pager.querySelector('[data-page="next"]');
  const label = pager.querySelector('[data-page="label"]');
  let offset = 0;
  let busy = false;

  async function refresh() {
    if (busy) return;
    busy = true;
    try {
      const page = await get(withQuery(path, { limit: LIMIT, offset, ...(query ? query() : {}) }));
      if (page.items.length === 0 && offset > 0 && page.total > 0) {   // the page emptied: step back
        offset = Math.max(0, offset - LIMIT);
        busy = false;
        return refresh();
      }
      tbody.replaceChildren(...page.items.map(render));
      if (!page.items.length) {
        const tr = document.createElement("tr");
        const td = cell(tr, `No ${name} yet.`, "empty");
        td.colSpan = table.querySelectorAll("thead th").length;
        tbody.append(tr);
      }
      total.textContent = `(${fmtInt(page.total)})`;
      label.textContent = page.total ? `${fmtInt(offset + 1)}\u2013${fmtInt(offset + page.items.length)} of ${fmtInt(page.total)}` : "";
      prev.disabled = offset === 0;
      next.disabled = offset + page.items.length >= page.total;
      table.dataset.total = String(page.total);
      clearError(`${name}-list`);
      return page;
    } catch (error) {
      showError(`${name}-list`, error);
      return undefined;
    } finally {
      busy = false;
    }
  }

  prev.addEventListener("click", () => {
    offset = Math.max(0, offset - LIMIT);
    refresh();
  });
  next.addEventListener("click", () => {
    offset += LIMIT;
    refresh();
  });
  /** Redraw one row from a fresher copy of its item (a live job), if it is on this page. */
  function patch(item) {
    const row = tbody.querySelector(`tr[data-id="${item.id}"]`);
    if (row) row.replaceWith(render(item));
  }

  return { refresh, patch, reset: () => { offset = 0; return refresh(); } };
}

export function initLists({ selectedJob, selectedPolicy }) {
  const filter = document.getElementById("jobs-filter");
  const jobs = pagedList({
    name: "jobs",
    path: "/v1/jobs",
    table: document.getElementById("jobs-table"),
    total: document.getElementById("jobs-total"),
    render: (j) => jobRow(j, selectedJob()),
    query: () => ({ status: filter.value }),
  });
  const policies = pagedList({
    name: "policies",
    path: "/v1/policies",
    table: document.getElementById("policies-table"),
    total: document.getElementById("policies-total"),
    render: (p) => policyRow(p, selectedPolicy()),
  });
  filter.addEventListener("change", () => jobs.reset());

  const refresh = () => Promise.all([jobs.refresh(), policies.refresh()]);
  let timer = null;
  const schedule = () => {
    clearTimeout(timer);
    timer = setTimeout(async () => {
      if (!document.hidden) await refresh();
      schedule();
    }, REFRESH_MS);
  };
  document.addEventListener("visibilitychange", () => {
    if (!document.hidden) refresh();
  });
  refresh();
  schedule();
  const patchJob = (job) => {
    if (!filter.value || filter.value === job.status) jobs.patch(job);   // else the next refresh drops it
  };
  return { refresh, patchJob };
}
