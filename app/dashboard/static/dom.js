// Small DOM and formatting helpers shared by the pages.
import { describe } from "./api.js";

/** h("a", {href: "/x", class: "y"}, "text", child, ...) */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (name.startsWith("on")) el.addEventListener(name.slice(2), value);
    else if (name === "dataset") Object.assign(el.dataset, value);
    else el.setAttribute(name, value === true ? "" : value);
  }
  for (const child of children.flat()) {
    if (child === undefined || child === null || child === false) continue;
    el.append(child instanceof Node ? child : String(child));
  }
  return el;
}

export function fill(tbody, rows, empty, columns) {
  tbody.replaceChildren(...(rows.length ? rows : [h("tr", {}, h("td", { colspan: columns, class: "muted" }, empty))]));
}

export const $ = (selector, root = document) => root.querySelector(selector);

export function showError(box, error) {
  box.textContent = typeof error === "string" ? error : describe(error);
  box.hidden = false;
}

export function clearError(box) {
  box.textContent = "";
  box.hidden = true;
}

export function when(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  return d.toLocaleString(undefined, { dateStyle: "medium", timeStyle: "short" });
}

export function duration(seconds) {
  if (seconds === null || seconds === undefined || !isFinite(seconds)) return "—";
  if (seconds < 60) return `${seconds.toFixed(1)} s`;
  if (seconds < 3600) return `${Math.floor(seconds / 60)} min ${Math.round(seconds % 60)} s`;
  return `${Math.floor(seconds / 3600)} h ${Math.round((seconds % 3600) / 60)} min`;
}

export function num(value, digits = 3) {
  if (value === null || value === undefined) return "—";
  if (Number.isInteger(value)) return value.toLocaleString();
  return Math.abs(value) >= 1000 ? value.toFixed(0) : value.toPrecision(digits);
}

export function badge(status) {
  return h("span", { class: `badge ${status}` }, status);
}

export function progressBar(fraction) {
  const bar = h("div");
  bar.style.width = `${Math.round(100 * (fraction || 0))}%`;
  return h("div", { class: "progress", title: `${Math.round(100 * (fraction || 0))}%` }, bar);
}

export const short = (id) => (id ? id.slice(0, 8) : "—");

export function link(href, text) {
  return h("a", { href }, text);
}

/** Calls `tick` now and every `ms` until it returns false; returns a stop function. */
export function every(ms, tick) {
  let timer = null;
  let stopped = false;
  const run = async () => {
    let again = true;
    try {
      again = (await tick()) !== false;
    } catch {
      again = true; // a failed poll is retried; the page shows the error itself
    }
    if (again && !stopped) timer = setTimeout(run, ms);
  };
  run();
  return () => {
    stopped = true;
    clearTimeout(timer);
  };
}

/** A form's fields as an object; empty strings left out, numbers converted where asked. */
export function formValues(form, numbers = []) {
  const out = {};
  for (const [key, value] of new FormData(form).entries()) {
    if (value instanceof File || value === "") continue;
    out[key] = numbers.includes(key) ? Number(value) : value;
  }
  return out;
}

/**
 * Makes `form` submit through `work` (see `submitting`) and enables its submit buttons.
 * The templates render those buttons disabled, so that a click before this binding cannot
 * fall through to the browser's own GET submission of the form to the page itself.
 */
export function onSubmit(form, work) {
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    submitting(form, work);
  });
  form.querySelectorAll("button[type=submit]").forEach((b) => (b.disabled = false));
}

/** Disables the form's buttons while `work` runs; shows its error in the form's error box. */
export async function submitting(form, work) {
  const box = form.querySelector(".form-error");
  const buttons = [...form.querySelectorAll("button")];
  if (box) clearError(box);
  buttons.forEach((b) => (b.disabled = true));
  try {
    return await work();
  } catch (error) {
    if (box) showError(box, error);
    return undefined;
  } finally {
    buttons.forEach((b) => (b.disabled = false));
  }
}
