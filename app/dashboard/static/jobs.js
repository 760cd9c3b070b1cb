// Jobs: the live list, and one job with progress, curves, error text and result.
import { api } from "./api.js";
import { histogram, lineChart } from "./charts.js";
import { $, badge, clearError, duration, every, fill, h, link, num, progressBar, short, showError, when } from "./dom.js";

const TERMINAL = ["succeeded", "failed", "cancelled"];

function took(job) {
  if (!job.started_at) return null;
  const end = job.finished_at ? new Date(job.finished_at) : new Date();
  return (end - new Date(job.started_at)) / 1000;
}

const TRAINING_KINDS = (document.body.dataset.trainingKinds || "train").split(" ");  // from the algorithm registry

function about(job) {
  const p = job.params || {};
  if (TRAINING_KINDS.includes(job.kind)) {
    const policy = link(`/ui/policies/${encodeURIComponent(p.policy_name)}`, p.policy_name);
    if (p.reward && !p.dataset_id) {  // rl: trained on a stored learned reward, in env_id
      const r = p.reward;
      return h("span", {}, "policy ", policy, " on the learned reward of ",
        link(`/ui/policies/${encodeURIComponent(r.policy)}`, `${r.policy} v${r.version}`), ` in ${p.env_id}`);
    }
    return h("span", {}, "policy ", policy, " from ", link(`/ui/datasets/${p.dataset_id}`, short(p.dataset_id)));
  }
  if (job.kind === "evaluate") {
    return h("span", {}, link(`/ui/policies/${encodeURIComponent(p.policy)}`, `${p.policy} v${p.version}`), ` on ${p.env_id}`);
  }
  if (job.kind === "collect") return `${p.episodes} expert episodes of ${p.env_id}`;
  return "";
}

async function cancel(job, after) {
  try {
    await api.post(`/v1/jobs/${job.id}/cancel`);
  } catch (error) {
    alert(error.message);
  }
  after();
}

export function jobsPage() {
  const tbody = $("#jobs-table tbody");
  const filters = $("#job-filters");
  const load = async () => {
    const query = new URLSearchParams({ limit: "100" });
    for (const key of ["status", "kind"]) if (filters.elements[key].value) query.set(key, filters.elements[key].value);
    try {
      const { data, count } = await api.get(`/v1/jobs?${query}`);
      fill(tbody, data.map((j) => h("tr", { dataset: { job: j.id, status: j.status } },
        h("td", {}, link(`/ui/jobs/${j.id}`, h("code", {}, short(j.id)))),
        h("td", {}, j.kind),
        h("td", {}, badge(j.status)),
        h("td", {}, progressBar(j.progress), h("span", { class: "small muted" }, ` ${Math.round(100 * j.progress)}%`)),
        h("td", {}, about(j)),
        h("td", { class: "small when" }, when(j.created_at)),
        h("td", { class: "num" }, duration(took(j))),
        h("td", {}, TERMINAL.includes(j.status) ? "" :
          h("button", { type: "button", class: "danger small", onclick: () => cancel(j, load) }, "Cancel")),
      )), "No job yet.", 8);
      $("#jobs-count").textContent = `${count} job${count === 1 ? "" : "s"}`;
    } catch (error) {
      fill(tbody, [h("tr", {}, h("td", { colspan: 8, class: "form-error" }, error.message))], "", 8);
    }
  };
  filters.addEventListener("change", load);
  every(2000, load);
}

/** An IRL job's panels (airl, gail, rl): [y label, [[row key, line name], ...]], against env steps
 * (episode returns of the learned and the true reward side by side: their scales differ). */
const IRL_PANELS = [
  ["discriminator accuracy", [["disc_accuracy", "accuracy"]]],
  ["loss", [["actor_loss", "actor"], ["critic_loss", "critic"], ["disc_loss", "discriminator"]]],
  ["learned return", [["learned_return", "learned reward"]]],
  ["true return", [["true_return", "true reward"]]],
];

/** The rounds of an IRL job (`metrics.irl`), one row per round with its `env_steps`. */
export function irlRows(metrics) {
  const rows = Array.isArray(metrics.irl) ? metrics.irl : [];
  return rows.filter((r) => r && typeof r.env_steps === "number");
}

/** An IRL job's curves against env steps; a series the job does not have (rl: no
 * discriminator, an env without a reward: no true return) is left out, and so is an empty panel. */
function irlCurves(rows) {
  const xs = rows.map((r) => r.env_steps);
  const charts = [];
  for (const [name, keys] of IRL_PANELS) {
    const series = keys
      .filter(([key]) => rows.some((r) => typeof r[key] === "number"))
      .map(([key, label]) => ({ name: label, values: rows.map((r) => (typeof r[key] === "number" ? r[key] : null)) }));
    if (series.length) {
      charts.push(figure(name, lineChart({ series, xs, xLabel: "env steps", yLabel: name, title: `${name} per env step` })));
    }
  }
  return charts;
}

/** The per-epoch series of a training job's metrics, drawn against the epoch (IRL rounds:
 * against env steps). */
function curves(metrics) {
  const rows = irlRows(metrics);
  if (rows.length) return irlCurves(rows);
  const charts = [];
  const pairs = [["loss", "train_loss", "val_loss"], ["accuracy", "train_accuracy", "val_accuracy"]];
  const mark = bestEpoch(metrics);
  for (const [name, train, val] of pairs) {
    const series = [[train, "train"], [val, "validation"]]
      .filter(([key]) => Array.isArray(metrics[key]) && metrics[key].length)
      .map(([key, label]) => ({ name: label, values: metrics[key] }));
    if (series.length) charts.push(figure(name, lineChart({ series, yLabel: name, mark, title: `${name} per epoch` })));
  }
  const known = new Set(pairs.flatMap((p) => p.slice(1)).concat(["resumed_at_epoch", "resumed_at_env_step", "dagger"]));
  for (const [key, values] of Object.entries(metrics)) {
    if (known.has(key) || !Array.isArray(values) || !values.length || typeof values[0] !== "number") continue;
    charts.push(figure(key, lineChart({ series: [{ name: key, values }], yLabel: key.replaceAll("_", " ") })));
  }
  return charts;
}

function bestEpoch(metrics) {
  const val = metrics.val_loss;
  if (!Array.isArray(val) || !val.length) return null;
  let best = 0;
  val.forEach((v, i) => { if (v < val[best]) best = i; });
  return best + 1;
}

function figure(name, svg) {
  return h("figure", { class: "chart-box", dataset: { metric: name } }, svg, h("figcaption", {}, name));
}

export function evaluationSummary(result) {
  const facts = [
    ["Mean return", `${num(result.mean_return)} ± ${num(result.std_return)}`],
    ["Min / max", `${num(result.min_return)} / ${num(result.max_return)}`],
    ["Success rate", result.success_rate === null || result.success_rate === undefined ? "—" : `${Math.round(100 * result.success_rate)}%`],
    ["Normalized score", num(result.normalized_score)],
    ["Mean length", num(result.mean_length)],
    ["Episodes", (result.returns || []).length],
  ];
  return h("div", { class: "evaluation" },
    h("dl", { class: "facts" }, ...facts.flatMap(([k, v]) => [h("dt", {}, k), h("dd", {}, v)])),
    (result.returns || []).length ? figure("returns", histogram(result.returns, { title: "return distribution" })) : "");
}

function resultView(job) {
  const r = job.result || {};
  if (job.kind === "evaluate") return evaluationSummary(r);
  if (r.policy) {
    return h("p", {}, "Trained ", link(`/ui/policies/${encodeURIComponent(r.policy)}`, `${r.policy} version ${r.version}`), ".");
  }
  if (r.dataset_id) return h("p", {}, "Collected ", link(`/ui/datasets/${r.dataset_id}`, `dataset ${short(r.dataset_id)}`), ".");
  return h("pre", {}, JSON.stringify(r, null, 2));
}

export function jobPage() {
  const id = $("#job").dataset.id;
  const cancelButton = $("#cancel");
  let drawn = "";
  const render = (job) => {
    $("#job-title").replaceChildren(`${job.kind} job `, h("code", {}, short(job.id)));
    const status = $("#job-status");
    status.textContent = job.status;
    status.className = `badge ${job.status}`;
    $("#job-progress").firstElementChild.style.width = `${Math.round(100 * job.progress)}%`;
    $("#job-percent").textContent = `${Math.round(100 * job.progress)}%`;
    const m = job.metrics || {};
    const facts = [
      ["About", about(job)],
      ["Created", when(job.created_at)],
      ["Started", when(job.started_at)],
      ["Finished", when(job.finished_at)],
      ["Took", duration(took(job))],
      ["Attempts", job.attempts],
      ...(m.epoch !== undefined ? [["Epoch", m.epoch]] : []),
      ...(m.step ? [["Step", num(m.step)]] : []),
      ...(m.best_val_loss !== undefined && m.best_val_loss !== null ? [["Best val loss", num(m.best_val_loss, 4)]] : []),
      ...(m.best_epoch ? [["Kept epoch", m.best_epoch]] : []),
      ...(m.samples_per_s ? [["Samples / s", num(Math.round(m.samples_per_s))]] : []),
      ...(m.resumed_at_epoch ? [["Resumed at epoch", m.resumed_at_epoch.join(", ")]] : []),
      ...(irlRows(m).length ? [["Env steps", num(irlRows(m).at(-1).env_steps)]] : []),
      ...(m.resumed_at_env_step ? [["Resumed at env step", m.resumed_at_env_step.join(", ")]] : []),
    ];
    $("#job-facts").replaceChildren(...facts.flatMap(([k, v]) => [h("dt", {}, k), h("dd", { dataset: { fact: k } }, v)]));
    const error = $("#job-error");
    error.hidden = !job.error;
    error.textContent = job.error || "";
    cancelButton.hidden = TERMINAL.includes(job.status);
    const key = JSON.stringify([m.epoch, (m.train_loss || []).length, m.step, irlRows(m).length]);
    if (key !== drawn) {
      drawn = key;
      const charts = curves(m);
      $("#curves-card").hidden = !charts.length;
      $("#curves").replaceChildren(...charts);
    }
    if (job.status === "succeeded" && job.result) {
      $("#result-card").hidden = false;
      $("#result").replaceChildren(resultView(job));
    }
  };
  const stop = every(1000, async () => {
    try {
      const job = await api.get(`/v1/jobs/${id}`);
      clearError($("#job-load-error"));
      render(job);
      return !TERMINAL.includes(job.status);
    } catch (error) {
      showError($("#job-load-error"), error);
      return error.status !== 404;
    }
  });
  cancelButton.addEventListener("click", async () => {
    try {
      render(await api.post(`/v1/jobs/${id}/cancel`));
    } catch (error) {
      showError($("#job-load-error"), error);
    }
  });
  window.addEventListener("pagehide", stop);
}
