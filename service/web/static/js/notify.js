// Errors shown to the user, never swallowed. Each alert has a key (what failed: "jobs-list",
// "hello", ...): a repeated failure updates its alert instead of stacking copies, and the next
// success of the same thing clears it.

const alerts = new Map();

function container() {
  return document.getElementById("alerts");
}

export function showError(key, error) {
  if (error && error.name === "AbortError") return;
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
    entry = { el, text, meta, count: 0 };
    alerts.set(key, entry);
  }
  entry.count += 1;
  entry.el.dataset.status = error && error.status !== undefined ? String(error.status) : "";
  entry.text.textContent = entry.count > 1 ? `${message} (\u00d7${entry.count})` : message;
  entry.meta.textContent = where;
  if (error && error.status === 401) flagKeyField();
}

export function clearError(key) {
  const entry = alerts.get(key);
  if (!entry) return;
  entry.el.remove();
  alerts.delete(key);
  if (![...alerts.values()].some((e) => e.el.dataset.status === "401")) {
    document.getElementById("api-key").classList.remove("needs-key");
  }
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
