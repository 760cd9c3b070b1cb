// Datasets: the list with upload form, and one dataset with its stats and the train form.
import { api } from "./api.js";
import { $, fill, formValues, h, link, num, onSubmit, short, showError, when } from "./dom.js";

export function actionText(action) {
  if (!action) return "—";
  if (action.type === "discrete") return `discrete (${action.num_actions})`;
  if (action.type === "none") return "none (observations only)";
  return `continuous (${action.dim})`;
}

function returnText(r) {
  return r ? `${num(r.mean)} ± ${num(r.std)}` : "—";
}

async function download(dataset) {
  const blob = await api.blob(`/v1/datasets/${dataset.id}/download`);
  const url = URL.createObjectURL(blob);
  const a = h("a", { href: url, download: `${dataset.name}.${dataset.format === "hdf5" ? "hdf5" : dataset.format}` });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

export async function datasetsPage() {
  const tbody = $("#datasets-table tbody");
  const load = async () => {
    try {
      const { data } = await api.get("/v1/datasets?limit=200");
      fill(tbody, data.map((d) => h("tr", {},
        h("td", {}, link(`/ui/datasets/${d.id}`, d.name), h("div", { class: "muted small mono" }, short(d.id))),
        h("td", {}, d.env_id || "—"),
        h("td", {}, d.format),
        h("td", { class: "num" }, num(d.num_episodes)),
        h("td", { class: "num" }, num(d.num_transitions)),
        h("td", {}, `${d.observation_dim} → ${actionText(d.action)}`),
        h("td", { class: "num" }, returnText(d.episode_return)),
        h("td", {}, d.warnings.length ? h("span", { class: "badge warn", title: d.warnings.join("\n") },
          `${d.warnings.length} warning${d.warnings.length > 1 ? "s" : ""}`) : h("span", { class: "muted" }, "none")),
        h("td", { class: "small when" }, when(d.created_at)),
        h("td", {}, h("button", { type: "button", class: "ghost small", onclick: () => download(d) }, "Download")),
      )), "No dataset yet: upload one below, or collect expert demonstrations on the Environments page.", 10);
    } catch (error) {
      fill(tbody, [h("tr", {}, h("td", { colspan: 10, class: "form-error" }, error.message))], "", 10);
    }
  };
  const form = $("#upload-form");
  onSubmit(form, async () => {
    const data = new FormData(form);
    for (const key of ["env_id", "goal_dims"]) if (!data.get(key)) data.delete(key);
    const dataset = await api.upload("/v1/datasets", data);
    location.href = `/ui/datasets/${dataset.id}`;
  });
  await load();
}

/** {"mean": 60, "std": 0, ...} → "mean 60 · std 0 · …"; numbers as they are. */
function statText(value) {
  if (value && typeof value === "object") return Object.entries(value).map(([k, v]) => `${k} ${num(v)}`).join(" · ");
  return num(value);
}

const FRAMES_PER_CAMERA = 6;

/** Rows spread over the dataset, first and last included. */
export function frameRows(count, n = FRAMES_PER_CAMERA) {
  if (count <= n) return [...Array(count).keys()];
  return [...Array(n).keys()].map((i) => Math.round((i * (count - 1)) / (n - 1)));
}

/** A few frames of each camera (fetched with the API key, shown from blob: URLs). */
async function showFrames(dataset) {
  const cameras = Object.entries(dataset.images || {});
  if (!cameras.length) return;
  $("#frames-card").hidden = false;
  const rows = frameRows(dataset.num_transitions);
  const box = $("#dataset-frames");
  box.replaceChildren(...cameras.flatMap(([camera, [height, width, channels]]) => [
    h("h3", {}, camera, " ", h("span", { class: "muted small" }, `${height}×${width}×${channels}`)),
    h("div", { class: "frames-row", dataset: { camera } }, ...rows.map((row) => h("figure", {},
      h("img", { alt: `${camera}, row ${row}`, width: String(width), height: String(height), dataset: { row } }),
      h("figcaption", {}, `row ${row}`)))),
  ]));
  await Promise.all([...box.querySelectorAll("img")].map(async (img) => {
    const camera = img.closest(".frames-row").dataset.camera;
    const path = `/v1/datasets/${dataset.id}/frames?camera=${encodeURIComponent(camera)}&index=${img.dataset.row}`;
    try {
      img.src = URL.createObjectURL(await api.blob(path));
    } catch (error) {
      img.replaceWith(h("span", { class: "form-error small" }, error.message));
    }
  }));
}

function facts(dl, pairs) {
  dl.replaceChildren(...pairs.flatMap(([k, v]) => [h("dt", {}, k), h("dd", {}, v)]));
}

export async function datasetPage() {
  const id = $("#dataset").dataset.id;
  let dataset;
  try {
    dataset = await api.get(`/v1/datasets/${id}`);
  } catch (error) {
    showError($("#dataset-error"), error);
    return;
  }
  document.title = `${dataset.name} · bcserve`;
  $("#dataset-name").textContent = dataset.name;
  const action = dataset.action;
  const stats = dataset.stats || {};
  facts($("#dataset-facts"), [
    ["Id", h("code", {}, dataset.id)],
    ["Environment", dataset.env_id || "—"],
    ["Format", dataset.format],
    ["Episodes", num(dataset.num_episodes)],
    ["Transitions", num(dataset.num_transitions)],
    ["Observation dim", dataset.observation_dim],
    ...(Object.keys(dataset.images || {}).length ? [["Cameras", Object.entries(dataset.images)
      .map(([camera, shape]) => `${camera} ${shape.join("×")}`).join(", ")]] : []),
    ["Action", actionText(action)],
    ...(action.low ? [["Action range", `[${action.low.map((v) => num(v)).join(", ")}] … [${action.high.map((v) => num(v)).join(", ")}]`]] : []),
    ["Goal dims", dataset.goal_dims.length ? dataset.goal_dims.join(", ") : "—"],
    ["Episode return", dataset.episode_return
      ? `${returnText(dataset.episode_return)} (min ${num(dataset.episode_return.min)}, max ${num(dataset.episode_return.max)})` : "—"],
    ...Object.entries(stats).map(([k, v]) => [k.replaceAll("_", " "), statText(v)]),
    ["Size", `${num(dataset.size_bytes / 1024)} KiB`],
    ["SHA-256", h("code", { class: "small" }, dataset.sha256)],
    ["Uploaded", when(dataset.created_at)],
  ]);
  const warnings = $("#dataset-warnings");
  warnings.replaceChildren(...dataset.warnings.map((w) => h("li", {}, w)));
  $("#download").addEventListener("click", () => download(dataset).catch((e) => showError($("#dataset-error"), e)));
  showFrames(dataset);

  const form = $("#train-form");
  form.elements.policy_name.value ||= dataset.name.replace(/[^A-Za-z0-9._-]/g, "-").replace(/^[^A-Za-z0-9]+/, "") || "policy";
  onSubmit(form, async () => {
    const v = formValues(form, ["epochs", "ensemble_size"]);
    let config = {};
    if (v.config) {
      try {
        config = JSON.parse(v.config);
      } catch {
        throw new Error("More config: not valid JSON");
      }
    }
    for (const key of ["epochs", "ensemble_size", "policy_type"]) if (key in v) config[key] = v[key];
    const body = { dataset_id: id, policy_name: v.policy_name, algorithm: v.algorithm, preset: v.preset, config };
    if (v.env_id) body.env_id = v.env_id;
    const job = await api.post("/v1/training-jobs", body);
    location.href = `/ui/jobs/${job.id}`;
  });
}
