// Policies: the list, and one policy with versions, aliases, history and evaluations.
import { api } from "./api.js";
import { $, clearError, fill, h, link, num, onSubmit, short, showError, submitting, when } from "./dom.js";
import { evaluationSummary } from "./jobs.js";

const PRODUCTION = "production";

export async function policiesPage() {
  const tbody = $("#policies-table tbody");
  try {
    const policies = await api.get("/v1/policies");
    fill(tbody, policies.map((p) => h("tr", {},
      h("td", {}, link(`/ui/policies/${encodeURIComponent(p.name)}`, p.name)),
      h("td", { class: "num" }, p.latest_version ?? "—"),
      h("td", {}, ...Object.entries(p.aliases).map(([a, v]) => h("span", { class: "badge alias" }, `${a} → v${v}`))),
    )), "No policy yet: train one from a dataset's page.", 3);
  } catch (error) {
    fill(tbody, [h("tr", {}, h("td", { colspan: 3, class: "form-error" }, error.message))], "", 3);
  }
}

function bestEvaluation(version) {
  const evals = version.evaluations || [];
  if (!evals.length) return null;
  return evals.reduce((best, e) => (e.mean_return > best.mean_return ? e : best));
}

function evaluationText(e) {
  if (!e) return h("span", { class: "muted" }, "—");
  const success = e.success_rate === null || e.success_rate === undefined ? "" : `, ${Math.round(100 * e.success_rate)}% success`;
  return h("span", { title: `job ${e.job_id}` }, `${num(e.mean_return)} ± ${num(e.std_return)}${success}`);
}

/** What a version takes in predict: its state's size and the cameras it expects (H×W×C). */
/** A version's learned reward (airl, gail), served at .../reward and by POST /v1/rewards. */
function rewardBadge(reward) {
  if (!reward) return [];
  const what = `${reward.kind || "learned"} reward${reward.state_only ? ", state only" : ""}`;
  return [" ", h("span", { class: "badge reward", title: `${what}: GET …/reward, POST /v1/rewards` }, "reward")];
}

export function inputsOf(version) {
  const cameras = Object.entries(version.images || {});
  const parts = [];
  if (version.observation_dim || !cameras.length) parts.push(h("span", { class: "small" }, `state ${version.observation_dim}`));
  for (const [camera, [height, width, channels]] of cameras) {
    parts.push(h("span", { class: "badge camera", title: `camera ${camera}: ${height}×${width}, ${channels} channel${channels > 1 ? "s" : ""}` },
      `${camera} ${height}×${width}×${channels}`));
  }
  return parts;
}

function tagList(tags) {
  return Object.entries(tags || {}).map(([k, v]) => h("span", { class: "badge tag" }, v ? `${k}=${v}` : k));
}

/** "team=arm, stage=candidate" → {team: "arm", stage: "candidate"} */
function parseTags(text) {
  const tags = {};
  for (const part of text.split(",").map((p) => p.trim()).filter(Boolean)) {
    const [key, ...rest] = part.split("=");
    tags[key.trim()] = rest.join("=").trim();
  }
  return tags;
}

export function policyPage() {
  const name = $("#policy").dataset.name;
  const base = `/v1/policies/${encodeURIComponent(name)}`;
  const errorBox = $("#policy-error");
  let state = { versions: [], aliases: {}, history: [] };

  const moveAlias = async (alias, version, box = errorBox) => {
    try {
      clearError(box);
      await api.put(`${base}/aliases/${encodeURIComponent(alias)}`, { version });
      await load();
    } catch (error) {
      showError(box, error);
    }
  };

  const editNotes = (version) => {
    const dialog = $("#notes-dialog");
    const form = $("#notes-form");
    $("#notes-version").textContent = version.version;
    form.elements.description.value = version.description || "";
    form.elements.tags.value = Object.entries(version.tags || {}).map(([k, v]) => (v ? `${k}=${v}` : k)).join(", ");
    clearError(form.querySelector(".form-error"));
    form.onsubmit = (event) => {
      if (event.submitter?.value !== "save") return;
      event.preventDefault();
      submitting(form, async () => {
        await api.patch(`${base}/versions/${version.version}`, {
          description: form.elements.description.value.trim() || null,
          tags: parseTags(form.elements.tags.value),
        });
        dialog.close();
        await load();
      });
    };
    dialog.showModal();
  };

  const renderVersions = () => {
    const byVersion = {};
    for (const [alias, v] of Object.entries(state.aliases)) (byVersion[v] ||= []).push(alias);
    const rows = [...state.versions].reverse().map((v) => h("tr", { dataset: { version: v.version } },
      h("td", { class: "num" }, h("strong", {}, `v${v.version}`)),
      h("td", { class: "small when" }, when(v.created_at)),
      h("td", {}, v.job_id ? link(`/ui/jobs/${v.job_id}`, h("code", {}, short(v.job_id))) : "—"),
      h("td", {}, v.dataset_id ? link(`/ui/datasets/${v.dataset_id}`, h("code", {}, short(v.dataset_id))) : "—"),
      h("td", {}, v.algorithm + (v.ensemble_size > 1 ? ` ×${v.ensemble_size}` : ""), ...rewardBadge(v.reward)),
      h("td", {}, v.policy_type),
      h("td", { class: "inputs" }, ...inputsOf(v)),
      h("td", { class: "num" }, num((v.metrics || {}).best_val_loss, 4)),
      h("td", {}, evaluationText(bestEvaluation(v))),
      h("td", { class: "notes" }, v.description ? h("div", {}, v.description) : h("span", { class: "muted" }, "—"), ...tagList(v.tags)),
      h("td", {}, ...(byVersion[v.version] || []).map((a) => h("span", { class: `badge alias ${a === PRODUCTION ? "production" : ""}` }, a))),
      h("td", { class: "actions-cell" },
        state.aliases[PRODUCTION] === v.version ? "" :
          h("button", { type: "button", class: "primary small", "data-action": "promote",
            onclick: () => moveAlias(PRODUCTION, v.version) }, "Promote"),
        h("button", { type: "button", class: "ghost small", onclick: () => editNotes(v) }, "Edit"),
        h("a", { class: "button ghost small", href: `/ui/envs?policy=${encodeURIComponent(name)}&version=${v.version}` }, "Evaluate")),
    ));
    fill($("#versions-table tbody"), rows, "No version.", 12);
  };

  const rollbackTarget = (alias) => {
    const last = [...state.history].reverse().find((c) => c.alias === alias);
    return last && last.previous_version && last.previous_version !== state.aliases[alias] ? last.previous_version : null;
  };

  const renderAliases = () => {
    const rows = Object.entries(state.aliases).map(([alias, version]) => {
      const back = rollbackTarget(alias);
      return h("tr", { dataset: { alias } },
        h("td", {}, h("span", { class: `badge alias ${alias === PRODUCTION ? "production" : ""}` }, alias)),
        h("td", { class: "num" }, `v${version}`),
        h("td", { class: "actions-cell" },
          back ? h("button", { type: "button", class: "small", "data-action": "rollback",
            onclick: () => moveAlias(alias, back, $("#alias-error")) }, `Roll back to v${back}`) : "",
          h("button", { type: "button", class: "ghost small", onclick: async () => {
            try {
              await api.del(`${base}/aliases/${encodeURIComponent(alias)}`);
              await load();
            } catch (error) {
              showError($("#alias-error"), error);
            }
          } }, "Remove")));
    });
    fill($("#aliases-table tbody"), rows, "No alias: predict serves the latest version.", 3);
    const history = [...state.history].reverse().map((c) => h("tr", {},
      h("td", { class: "small when" }, when(c.changed_at)),
      h("td", {}, c.alias),
      h("td", {}, c.version === null ? `v${c.previous_version} → removed`
        : c.previous_version === null ? `set to v${c.version}` : `v${c.previous_version} → v${c.version}`),
      h("td", { class: "small" }, c.key_name || h("span", { class: "muted" }, "no auth")),
    ));
    fill($("#history-table tbody"), history, "No change yet.", 4);
  };

  const renderEvaluations = () => {
    const blocks = [...state.versions].reverse().flatMap((v) => (v.evaluations || []).slice().reverse().map((e) =>
      h("div", { class: "evaluation-block" },
        h("h3", {}, `v${v.version} on ${e.env_id || v.env_id || "its env"}`,
          h("span", { class: "muted small" }, ` · ${when(e.created_at)} · `, link(`/ui/jobs/${e.job_id}`, short(e.job_id)))),
        evaluationSummary(e))));
    $("#evaluations").replaceChildren(...(blocks.length ? blocks : [h("p", { class: "muted" }, "No evaluation yet.")]));
  };

  const load = async () => {
    try {
      const [policy, versions, history] = await Promise.all([
        api.get(base), api.get(`${base}/versions`), api.get(`${base}/aliases/history`),
      ]);
      state = { versions, aliases: policy.aliases, history };
      renderVersions();
      renderAliases();
      renderEvaluations();
    } catch (error) {
      showError(errorBox, error);
    }
  };

  const aliasForm = $("#alias-form");
  onSubmit(aliasForm, () =>
    moveAlias(aliasForm.elements.alias.value.trim(), Number(aliasForm.elements.version.value), $("#alias-error")));
  load();
}
