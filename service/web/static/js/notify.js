// Errors shown to the user, never swallowed. Each alert has a key (what failed: "jobs-list",
// "hello", ...): a repeated failure updates its alert instead of stacking copies, and the next
// success of the same thing clears it. Every 401 shares one alert ("auth"): it is about the
// key, not about what was asked, and any success shows that the key is fine now.

const alerts = new Map();

function container() {
  return document.getElementById("alerts");
}

export function showError(key, error) {
  if (error && error.name === "AbortError") return;
  if (error && error.status === 401) key = "auth";
  const message = error && error.message ? error.message : String(error);
  const where = error && error.method ? `${error.method} ${error.path}` : "";
  let entry = alerts.get(key);
  if (!entry) {
    const el = document.createElement("div");
    el.className = "alert";
    el.dataset.key = key;
    el.dataset.status = error && error.status !== undefined ? String(error.status) : "";
    const text = document.createElement("span");
    text.className = "alert-text";
    const meta = document.createElement("code");
    meta.className = "alert-where";
    const close = document.createElement("button");
    close.type = "button";
    close.className = "quiet";
    close.textContent = "Dismiss";
    close.addEventListener("click", () => clearError(key));
    el.append(text, meta, close);
    container().append(el);
    entry = { el, text, meta, count: 0, message: null };
    alerts.set(key, entry);
  }
  entry.count = entry.message === message ? entry.count + 1 : 1;   // "(x3)": the same failure again
  entry.message = message;
  entry.el.dataset.status = error && error.status !== undefined ? String(error.status) : "";
  entry.text.textContent = entry.count > 1 ? `${message} (\u00d7${entry.count})` : message;
  entry.meta.textContent = where;
  if (error && error.status === 401) flagKeyField();
}

export function clearError(key) {
  for (const k of key === "auth" ? [key] : [key, "auth"]) {
    const entry = alerts.get(k);
    if (!entry) continue;
    entry.el.remove();
    alerts.delete(k);
  }
  if (!alerts.has("auth")) document.getElementById("api-key").classList.remove("needs-key");
}

/** Run `fn`; on failure show the error under `key`, on success clear it. Returns fn's value or undefined. */
export async function guarded(key, fn) {
  try {
    const value = await fn();
    clearError(key);
    return value;
  } catch (error) {
    showError(key, error);
    return undefined;
  }
}

function flagKeyField() {
  document.getElementById("api-key").classList.add("needs-key");
}
