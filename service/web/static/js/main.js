// The dashboard's entry point: wires the examples together, the API key field, and the
// links #job=ID (watch a job), #policy=ID (a policy's page; a Puck World policy is also
// replayed) and #loop (the API key's Personalizer loop), which can be bookmarked.

import { apiKey, setApiKey } from "./api.js";
import { initHello } from "./hello.js";
import { initLists } from "./lists.js";
import { initLoopView } from "./loop.js";
import { initPolicyView } from "./policy.js";
import { initReplay, isPuckWorld } from "./replay.js";
import { initTraining } from "./training.js";

const keyForm = document.getElementById("key-form");
const keyInput = document.getElementById("api-key");
const keyState = document.getElementById("api-key-state");

function showKeyState() {
  keyState.textContent = apiKey() ? "set: sent as Authorization: Bearer" : "";
  keyInput.value = apiKey();
}

let lists = null;
const policyView = initPolicyView();
const loopView = initLoopView();
const replay = initReplay();
const training = initTraining({
  onWatch: (job) => {
    if (job.environment === "puck_world") replay.show(job.policy_id);
    if (lists) lists.refresh();
  },
  onJob: (job) => lists && lists.patchJob(job),
  onEnd: (job) => {
    if (job.environment === "puck_world" && replay.current() === job.policy_id) replay.refresh();
    if (lists) lists.refresh();
  },
});
initHello(() => lists && lists.refresh());
lists = initLists({
  selectedJob: () => (training.current() ? training.current().id : null),
  selectedPolicy: () => policyView.current() || replay.current(),
});

function route({ scroll }) {
  const loop = window.location.hash === "#loop";
  if (!loop) loopView.hide();
  else {
    loopView.show();
    if (scroll) document.getElementById("loop").scrollIntoView({ behavior: "smooth", block: "start" });
  }
  const m = window.location.hash.match(/^#(job|policy)=([A-Za-z0-9_-]{1,64})$/);
  if (!m || m[1] !== "policy") policyView.hide();   // the address bar says what is open
  if (!m) return;
  const section = document.getElementById(m[1] === "job" ? "training" : "policy");
  if (m[1] === "job") training.watch(m[2]);
  else {
    policyView.show(m[2]).then((policy) => {
      if (policy && isPuckWorld(policy)) replay.show(policy.id);
      lists.refresh();
    });
  }
  if (scroll) section.scrollIntoView({ behavior: "smooth", block: "start" });
}

function keyChanged() {
  showKeyState();
  keyInput.classList.remove("needs-key");
  lists.refresh();
  policyView.refresh();   // a 401 or another key's 404 may be over
  loopView.refresh();     // another key is another loop
  const job = training.current();
  if (job) training.watch(job.id);   // follow it again: with a key, by fetch streaming
}

keyForm.addEventListener("submit", (event) => {
  event.preventDefault();
  setApiKey(keyInput.value);
  keyChanged();
});
document.getElementById("api-key-clear").addEventListener("click", () => {
  setApiKey("");
  keyChanged();
});

window.addEventListener("hashchange", () => route({ scroll: true }));
showKeyState();
route({ scroll: false });
