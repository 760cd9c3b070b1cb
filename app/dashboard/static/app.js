// Entry point: the API-key dialog, shared select boxes, then the page's own module.
import { api, apiKey } from "./api.js";
import { $, h } from "./dom.js";

const PAGES = {
  datasets: () => import("./datasets.js").then((m) => m.datasetsPage()),
  dataset: () => import("./datasets.js").then((m) => m.datasetPage()),
  jobs: () => import("./jobs.js").then((m) => m.jobsPage()),
  job: () => import("./jobs.js").then((m) => m.jobPage()),
  policies: () => import("./policies.js").then((m) => m.policiesPage()),
  policy: () => import("./policies.js").then((m) => m.policyPage()),
  envs: () => import("./envs.js").then((m) => m.envsPage()),
};

function keyDialog() {
  const dialog = $("#key-dialog");
  const button = $("#key-button");
  const refresh = () => {
    button.textContent = apiKey.get() ? "API key ✓" : "API key";
    button.classList.toggle("warn", document.body.dataset.auth === "on" && !apiKey.get());
  };
  button.addEventListener("click", () => {
    $("#key-input").value = apiKey.get();
    dialog.showModal();
  });
  dialog.addEventListener("close", () => {
    if (dialog.returnValue === "save") apiKey.set($("#key-input").value.trim());
    if (dialog.returnValue === "clear") apiKey.set("");
    if (dialog.returnValue === "save" || dialog.returnValue === "clear") location.reload();
  });
  document.addEventListener("bcserve:unauthorized", (event) => {
    const banner = $("#banner");
    banner.replaceChildren(
      `${event.detail.message}. `,
      h("button", { type: "button", class: "link", onclick: () => button.click() }, "Enter an API key"),
    );
    banner.hidden = false;
  });
  refresh();
  if (document.body.dataset.auth === "on" && !apiKey.get()) dialog.showModal();
}

/** Fills every <select data-envs> with the supported environments (expert-only where asked). */
async function envSelects() {
  const selects = document.querySelectorAll("select[data-envs]");
  if (!selects.length) return;
  const envs = await api.get("/v1/envs");
  for (const select of selects) {
    const wanted = select.dataset.envs === "expert" ? envs.filter((e) => e.has_expert) : envs;
    select.append(...wanted.map((e) => h("option", { value: e.id }, e.id)));
    const preset = new URLSearchParams(location.search).get("env_id");
    if (preset) select.value = preset;
  }
}

async function policySelects() {
  const selects = document.querySelectorAll("select[data-policies]");
  if (!selects.length) return;
  const policies = await api.get("/v1/policies");
  const preset = new URLSearchParams(location.search).get("policy");
  for (const select of selects) {
    select.append(...policies.map((p) => h("option", { value: p.name }, p.name)));
    if (preset) select.value = preset;
  }
}

keyDialog();
Promise.all([envSelects(), policySelects()]).catch(() => {}); // the page shows API errors itself
PAGES[document.body.dataset.page]?.();
