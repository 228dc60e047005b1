// The one door to the service: every request of the page goes through `api()`, which adds the
// API key (when one is set) and turns every non-2xx answer into an ApiError carrying the
// problem+json body, so that callers can show it.

const KEY_STORAGE = "pgs.apiKey";

export function apiKey() {
  try {
    return localStorage.getItem(KEY_STORAGE) || "";
  } catch {
    return "";  // storage disabled: no key
  }
}

export function setApiKey(value) {
  const key = (value || "").trim();
  try {
    if (key) localStorage.setItem(KEY_STORAGE, key);
    else localStorage.removeItem(KEY_STORAGE);
  } catch {
    // storage disabled: the key cannot be kept, and the page says so through apiKey() being empty
  }
}

export function authHeaders() {
  const key = apiKey();
  return key ? { Authorization: `Bearer ${key}` } : {};
}

// Seeds go up to 2^63: beyond 2^53 a JSON number loses digits as a double. Integers that large
// are parsed as BigInt (from the number's source text) and written back digit for digit.
const BIG = "@@bigint@@";

export function parseJson(text) {
  return JSON.parse(text, (key, value, context) =>
    typeof value === "number" && Number.isInteger(value) && !Number.isSafeInteger(value) &&
    context && /^-?\d+$/.test(context.source || "") ? BigInt(context.source) : value);
}

export function toJson(value, indent) {
  return JSON.stringify(value, (key, v) => (typeof v === "bigint" ? `${BIG}${v}` : v), indent)
    .replace(new RegExp(`"${BIG}(-?\\d+)"`, "g"), "$1");
}

export class ApiError extends Error {
  constructor(status, problem, method, path) {
    super(describe(status, problem));
    this.name = "ApiError";
    this.status = status;        // 0: the service could not be reached
    this.problem = problem || {};
    this.method = method;
    this.path = path;
  }

  /** Field errors of a 422, keyed by JSON pointer ("/epochs"). */
  fieldErrors() {
    const out = {};
    for (const e of this.problem.errors || []) {
      if (e.pointer) out[e.pointer] = e.message || e.msg || "invalid";
    }
    return out;
  }
}

function describe(status, problem) {
  const p = problem || {};
  if (status === 0) return "Cannot reach the service: is it running? (network error)";
  if (status === 401) {
    return apiKey()
      ? "The service refused this API key (401). Check the key in the \u201cAPI key\u201d field, or clear it."
      : "This service needs an API key (401): enter it in the \u201cAPI key\u201d field at the top of the page.";
  }
  if (status === 403) return `This API key may not do that (403)${p.detail ? ": " + p.detail : "."}`;
  const title = p.title || `HTTP ${status}`;
  return p.detail ? `${title} (${status}): ${p.detail}` : `${title} (${status})`;
}

/**
 * fetch() a /v1 path; resolves to the parsed JSON (null for 204), rejects with ApiError.
 * AbortError is passed through untouched so that cancelled requests stay quiet.
 */
export async function api(method, path, body, { signal, headers: extra } = {}) {
  const headers = { Accept: "application/json", ...(extra || authHeaders()) };
  const init = { method, headers, signal, cache: "no-store" };
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = toJson(body);
  }
  let response;
  try {
    response = await fetch(path, init);
  } catch (error) {
    if (error && error.name === "AbortError") throw error;
    throw new ApiError(0, { detail: String(error) }, method, path);
  }
  if (response.status === 204) return null;
  const type = response.headers.get("content-type") || "";
  let data = null;
  try {
    const text = await response.text();
    data = type.includes("json") ? parseJson(text) : text;
  } catch (error) {
    if (error && error.name === "AbortError") throw error;
    data = null;
  }
  if (!response.ok) {
    let problem = data && typeof data === "object" ? data : { detail: data ? String(data).slice(0, 300) : "" };
    if (problem.error && typeof problem.error === "object") {   // Personalizer's {error: {code, message}}
      problem = { title: problem.error.code, detail: problem.error.message };
    }
    throw new ApiError(response.status, problem, method, path);
  }
  return data;
}

export const get = (path, opts) => api("GET", path, undefined, opts);

/** GET a Personalizer path: the same key, sent as Personalizer's Ocp-Apim-Subscription-Key. */
export function personalizerGet(path, opts) {
  const key = apiKey();
  return api("GET", path, undefined, { ...opts, headers: key ? { "Ocp-Apim-Subscription-Key": key } : {} });
}
export const post = (path, body, opts) => api("POST", path, body, opts);
export const del = (path, opts) => api("DELETE", path, undefined, opts);

/** Build a path with a query string, leaving out null/undefined/"" values. */
export function withQuery(path, params) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(params || {})) {
    if (v !== null && v !== undefined && v !== "") q.set(k, String(v));
  }
  const s = q.toString();
  return s ? `${path}?${s}` : path;
}

export const ACTIVE = new Set(["queued", "running"]);
