// Tiny DOM helpers (no framework): build elements, set text, show a reason on a control.

/** Create an element: el("button", {class: "x", onclick: f}, "text", child, ...). */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (key.startsWith("on") && typeof value === "function") node.addEventListener(key.slice(2), value);
    else if (key === "dataset") Object.assign(node.dataset, value);
    else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

/** Enable a control, or disable it and show why (title + data-reason + its .reason line). */
export function setUsable(node, reason) {
  if (!node) return;
  node.disabled = reason !== null;
  if (reason === null) {
    node.removeAttribute("title");
    delete node.dataset.reason;
  } else {
    node.title = reason;
    node.dataset.reason = reason;
  }
}

/** A number for display with fixed decimals, or "–" when missing. */
export function fmt(value, digits = 1) {
  return typeof value === "number" && Number.isFinite(value) ? value.toFixed(digits) : "–";
}
