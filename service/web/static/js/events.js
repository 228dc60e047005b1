// Follow a job live. Three ways, best first:
//  - EventSource on /v1/jobs/{id}/events (server-sent events), when no API key is set;
//  - fetch() streaming the same event stream, when a key is set (EventSource cannot send headers);
//  - polling GET /v1/jobs/{id}, when streaming is not possible or breaks.
// `onJob(job)` gets every new state of the job; `onEnd(job)` once, when it has ended.

import { ACTIVE, ApiError, apiKey, authHeaders, get, parseJson } from "./api.js";

const POLL_MS = 1000;

export function followJob(jobId, { onJob, onEnd, onError, onMode }) {
  const path = `/v1/jobs/${encodeURIComponent(jobId)}/events`;
  let closed = false;
  let ended = false;
  let source = null;
  let controller = null;
  let timer = null;

  function deliver(job) {
    if (closed || ended) return;
    onJob(job);
    if (!ACTIVE.has(job.status)) {
      ended = true;
      onEnd && onEnd(job);
      close();
    }
  }

  function close() {
    closed = true;
    if (source) source.close();
    if (controller) controller.abort();
    if (timer) clearTimeout(timer);
  }

  function poll() {
    if (closed) return;
    onMode && onMode(`polling every ${POLL_MS / 1000} s`);
    const tick = async () => {
      if (closed) return;
      try {
        deliver(await get(`/v1/jobs/${encodeURIComponent(jobId)}`));
      } catch (error) {
        onError && onError(error);
        if (error.status === 404) {   // deleted: nothing left to follow
          close();
          return;
        }
      }
      if (!closed) timer = setTimeout(tick, POLL_MS);
    };
    tick();
  }

  function eventSource() {
    onMode && onMode("live: server-sent events");
    source = new EventSource(path);
    let heard = false;
    const handle = (e) => {
      heard = true;
      deliver(parseJson(e.data));
    };
    source.addEventListener("progress", handle);
    source.addEventListener("end", handle);
    source.onerror = () => {
      if (closed || ended) return;
      // CLOSED: refused (401, 404, ...), EventSource gives up; CONNECTING: it retries by itself,
      // but a stream that never delivered anything is not worth retrying: poll, which reports why.
      if (source.readyState === EventSource.CLOSED || !heard) {
        source.close();
        poll();
      }
    };
  }

  async function fetchStream() {
    onMode && onMode("live: event stream (fetch)");
    controller = new AbortController();
    try {
      const response = await fetch(path, {
        headers: { Accept: "text/event-stream", ...authHeaders() },
        signal: controller.signal,
        cache: "no-store",
      });
      if (!response.ok || !response.body) {
        let problem = {};
        try { problem = parseJson(await response.text()); } catch { problem = {}; }
        throw new ApiError(response.status, problem, "GET", path);
      }
      const reader = response.body.getReader();
      const decoder = new TextDecoder();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += decoder.decode(value, { stream: true }).replace(/\r\n?/g, "\n");
        let cut;
        while ((cut = buffer.indexOf("\n\n")) >= 0) {
          const block = buffer.slice(0, cut);
          buffer = buffer.slice(cut + 2);
          const lines = block.split("\n");
          const event = (lines.find((l) => l.startsWith("event:")) || "event: message").slice(6).trim();
          const data = lines.filter((l) => l.startsWith("data:")).map((l) => l.slice(5).trimStart());
          if (!data.length) continue;
          const payload = parseJson(data.join("\n"));
          if (event === "unauthorized") {   // the key was revoked while the stream was open
            onError && onError(new ApiError(401, payload, "GET", path));
            onMode && onMode("stopped: the API key was refused (401)");
            close();
            return;
          }
          deliver(payload);
        }
      }
      if (!ended && !closed) poll();   // the stream closed early (server restart): carry on by polling
    } catch (error) {
      if (closed || (error && error.name === "AbortError")) return;
      if (error instanceof ApiError) onError && onError(error);
      poll();
    }
  }

  if (apiKey()) fetchStream();
  else if ("EventSource" in window) eventSource();
  else poll();

  return { close };
}
