// A resource's JSON in a dialog, fetched with the API key (a plain link could not send it).

import { get, toJson } from "./api.js";
import { showError } from "./notify.js";

export async function showJson(path) {
  const dialog = document.getElementById("json-dialog");
  const title = document.getElementById("json-title");
  const body = document.getElementById("json-body");
  title.textContent = `GET ${path}`;
  body.textContent = "loading\u2026";
  if (!dialog.open) dialog.showModal();
  try {
    body.textContent = toJson(await get(path), 2);
  } catch (error) {
    body.textContent = error.message;
    showError("json", error);
  }
}

/** Make a link open its target in the dialog on a plain click (other clicks keep the browser's way). */
export function jsonLink(path, text, title) {
  const a = document.createElement("a");
  a.href = path;
  a.textContent = text;
  if (title) a.title = title;
  a.addEventListener("click", (event) => {
    if (event.button !== 0 || event.metaKey || event.ctrlKey || event.shiftKey || event.altKey) return;
    event.preventDefault();
    showJson(path);
  });
  return a;
}
