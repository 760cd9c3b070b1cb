// Environments: the supported list, and the "collect demos" and "evaluate" forms.
import { api } from "./api.js";
import { $, fill, formValues, h, onSubmit } from "./dom.js";
import { actionText } from "./datasets.js";

function space(s) {
  return s.type ? actionText(s) : `${s.dim} dims`;
}

export async function envsPage() {
  const collect = $("#collect-form");
  onSubmit(collect, async () => {
    const job = await api.post("/v1/datasets/collect", formValues(collect, ["episodes", "seed"]));
    location.href = `/ui/jobs/${job.id}`;
  });

  const evaluate = $("#evaluate-form");
  const version = new URLSearchParams(location.search).get("version");
  if (version) evaluate.elements.version.value = version;
  onSubmit(evaluate, async () => {
    const body = formValues(evaluate, ["episodes", "seed"]);
    if (body.version && /^\d+$/.test(body.version)) body.version = Number(body.version);
    const job = await api.post("/v1/evaluations", body);
    location.href = `/ui/jobs/${job.id}`;
  });

  const tbody = $("#envs-table tbody");
  try {
    const envs = await api.get("/v1/envs");
    fill(tbody, envs.map((e) => h("tr", {},
      h("td", {}, h("strong", {}, e.id), e.max_episode_steps ? h("div", { class: "muted small" }, `${e.max_episode_steps} steps per episode`) : ""),
      h("td", {}, space(e.observation)),
      h("td", {}, actionText(e.action)),
      h("td", {}, e.has_expert ? h("span", { class: "badge succeeded" }, "yes") : h("span", { class: "muted" }, "no")),
      h("td", { class: "small" }, e.success_rule || "—"),
    )), "No supported environment.", 5);
  } catch (error) {
    fill(tbody, [h("tr", {}, h("td", { colspan: 5, class: "form-error" }, error.message))], "", 5);
  }
}
