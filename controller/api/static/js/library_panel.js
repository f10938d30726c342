// Choosing an assembly step: part A (picked) and part B (placed on) from the part library,
// shown by the thumbnails of their reference images, and the recognition method with the
// paper's rule of thumb (§4: FD-MSM for similar textures, SVM-MSM for similar contours).
import { el } from "./dom.js";

export const METHODS = Object.freeze([
  { id: "fd", name: "FD-MSM", hint: "Fourier descriptors of the contour: best when parts have similar textures or materials but different contours." },
  { id: "svm", name: "SVM-MSM", hint: "SVM on HOG + GLCM appearance: best when parts have similar contours but different textures." },
  { id: "fused", name: "fused", hint: "Both scores combined: for a library with both kinds of look-alikes (slower)." },
]);

/** The library's parts as [{name, height_mm, thumbnail}], from either documented shape. */
export function libraryParts(doc) {
  const list = Array.isArray(doc) ? doc : (doc && (doc.parts || doc.library)) || [];
  return list.map((p) => (typeof p === "string" ? { name: p } : p)).filter((p) => p && p.name);
}

export class LibraryPanel {
  constructor(root, api) {
    this.root = root;
    this.api = api;
    this.pick = null;
    this.place = null;
    this.method = "fd";
    this.onChange = () => {};
  }

  /**
   * Show the library; keep the current choice when its parts still exist. With no choice,
   * Start runs the configured assembly (`doc.tasks`, [cell].tasks) with the chosen method.
   */
  setLibrary(doc, unavailable = null) {
    const parts = libraryParts(doc);
    const names = new Set(parts.map((p) => p.name));
    if (!names.has(this.pick)) this.pick = null;
    if (!names.has(this.place)) this.place = null;
    this.tasks = (doc && Array.isArray(doc.tasks) ? doc.tasks : []).filter((t) => t && t.pick && t.place);
    if (doc && doc.default_method && !this.methodChosen) this.method = doc.default_method;
    const row = (role) => el("div", { class: "thumbs", dataset: { role } },
      parts.map((p) => el("button", {
        class: "thumb", type: "button", dataset: { part: p.name, role },
        "aria-pressed": String((role === "pick" ? this.pick : this.place) === p.name),
        onclick: () => this.choose(role, p.name),
      }, el("img", { src: this.api.thumbnailUrl(p), alt: p.name, loading: "lazy" }), el("span", {}, p.name))));
    const radios = el("div", { class: "methods" }, METHODS.map((m) => el("label", { class: "method", title: m.hint },
      el("input", { type: "radio", name: "method", value: m.id, checked: this.method === m.id,
        onchange: () => { this.method = m.id; this.methodChosen = true; this.renderHint(); this.onChange(); } }),
      ` ${m.name}`)));
    this.hint = el("p", { class: "hint", id: "method-hint" });
    this.plan = el("p", { class: "hint", id: "step-summary" });
    const clear = el("button", { type: "button", class: "small", id: "btn-clear-step", onclick: () => this.clear() }, "use the configured assembly");
    this.root.replaceChildren(
      el("div", { class: "row" }, this.plan, clear),
      el("h3", {}, "Pick part A"), row("pick"),
      el("h3", {}, "Place on part B"), row("place"),
      el("h3", {}, "Recognition method"), radios, this.hint,
      el("p", { class: "hint" }, "Rule of thumb (paper §4): FD for parts with similar textures, SVM for parts with similar contours."));
    if (!parts.length) this.root.prepend(el("p", { class: "muted", id: "library-note" }, unavailable || "the part library is empty"));
    this.renderHint();
    this.renderSummary();
  }

  clear() {
    this.pick = null;
    this.place = null;
    for (const b of this.root.querySelectorAll(".thumb")) b.setAttribute("aria-pressed", "false");
    this.renderSummary();
    this.onChange();
  }

  /** What Start will run, in words. */
  renderSummary() {
    if (!this.plan) return;
    const step = this.step();
    const configured = this.tasks && this.tasks.length
      ? this.tasks.map((t) => `${t.pick} → ${t.place}`).join(", ") : "the configured [cell].tasks";
    this.plan.textContent = !this.pick && !this.place ? `Start runs the configured assembly: ${configured}.`
      : step.error ? `Choose the other part (${step.error}).` : `Start runs one step: ${step.pick} → ${step.place}.`;
  }

  renderHint() {
    const m = METHODS.find((x) => x.id === this.method);
    if (this.hint) this.hint.textContent = m ? `${m.name}: ${m.hint}` : "";
  }

  choose(role, name) {
    if (role === "pick") this.pick = name; else this.place = name;
    for (const b of this.root.querySelectorAll(`.thumb[data-role="${role}"]`)) b.setAttribute("aria-pressed", String(b.dataset.part === name));
    this.renderSummary();
    this.onChange();
  }

  /** The step to start, or the reason there is none yet. */
  step() {
    if (!this.pick || !this.place) return { error: "choose part A and part B from the library" };
    if (this.pick === this.place) return { error: "part A and part B must be different parts" };
    return { pick: this.pick, place: this.place, method: this.method };
  }
}
