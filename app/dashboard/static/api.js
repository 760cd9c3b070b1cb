// The API as the dashboard uses it: bearer key from sessionStorage, problem+json errors.

const KEY = "bcserve.apiKey";

export const apiKey = {
  get: () => sessionStorage.getItem(KEY) || "",
  set: (value) => (value ? sessionStorage.setItem(KEY, value) : sessionStorage.removeItem(KEY)),
};

/** An error answer of the API: `detail` is what the user reads, `errors` names the fields. */
export class ApiError extends Error {
  constructor(status, problem) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
}

function headers(extra) {
  const h = { Accept: "application/json", ...extra };
  const key = apiKey.get();
  if (key) h.Authorization = `Bearer ${key}`;
  return h;
}

async function send(method, path, { json, form, raw } = {}) {
  const init = { method, headers: headers(json !== undefined ? { "Content-Type": "application/json" } : {}) };
  if (json !== undefined) init.body = JSON.stringify(json);
  if (form) init.body = form;
  let response;
  try {
    response = await fetch(path, init);
  } catch {
    throw new ApiError(0, { title: "Network error", detail: "the server could not be reached" });
  }
  if (!response.ok) {
    let problem;
    try {
      problem = await response.json();
    } catch {
      problem = { title: response.statusText, detail: `the server answered ${response.status}` };
    }
    const error = new ApiError(response.status, problem);
    if (response.status === 401) document.dispatchEvent(new CustomEvent("bcserve:unauthorized", { detail: error }));
    throw error;
  }
  if (raw) return response;
  return response.status === 204 ? null : response.json();
}

export const api = {
  get: (path) => send("GET", path),
  post: (path, json) => send("POST", path, { json }),
  put: (path, json) => send("PUT", path, { json }),
  patch: (path, json) => send("PATCH", path, { json }),
  del: (path) => send("DELETE", path),
  upload: (path, form) => send("POST", path, { form }),
  blob: (path) => send("GET", path, { raw: true }).then((r) => r.blob()),
};

/** A readable message for an error: the problem's detail, with each invalid field named. */
export function describe(error) {
  if (!(error instanceof ApiError)) return error?.message || "something went wrong in the page; reload it";
  const fields = (error.problem.errors || [])
    .map((e) => {
      const loc = (e.loc || []).filter((p) => p !== "body").join(".");
      return loc ? `${loc}: ${e.msg}` : e.msg;
    })
    .filter(Boolean);
  const head = error.problem.title ? `${error.problem.title}: ${error.message}` : error.message;
  const more = fields.filter((f) => !error.message.includes(f));
  return more.length ? `${head} (${more.join("; ")})` : head;
}
