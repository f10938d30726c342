"""The paper's recognition study (§4, Figs. 8 and 10) for fd, svm and fused.

    python bench/recognition.py [--workspaces 65] [--seed 0] [--library DIR] [--model PATH]
                                [--flip 0.5] [--out bench/out]

The library's 14 parts are placed at random (each once, non-overlapping,
a random half of them upside down) in 65 rendered 500x500 workspaces: 910
recognitions per method. Printed: successful recognitions per part, the
confusion matrix, time per part (recogniser call) and per workspace
(segmentation + recognition + fft pose of every region), the fft pose error
of the correctly recognised parts (flipped ones included). Times are wall
and thread-CPU milliseconds (the machine is shared; CPU time shows the cost). Written to --out:
recognition_counts.png (successes per part, like Figs. 8 and 10) and
confusion_<method>.png.

The SVM is trained in-process from the library (seed --seed) unless --model is given.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from controller import CONFIG_DIR  # noqa: E402
from controller.vision import svm  # noqa: E402
from controller.vision.library import load_library  # noqa: E402
from controller.vision.pipeline import Acquirer  # noqa: E402
from controller.vision.pose import angle_error  # noqa: E402
from controller.vision.preprocess import segment  # noqa: E402
from controller.vision.recognition import get_recogniser  # noqa: E402
from sim_backend.scene_render import random_placements, render_scene  # noqa: E402

METHODS = ("fd", "svm", "fused")
NONE = "(none)"  # rejected, or the part was not segmented as one region


def figures(values_ms: list[float]) -> str:
    v = np.asarray(values_ms)
    return f"median {np.median(v):.3f}  p95 {np.percentile(v, 95):.3f}  max {v.max():.3f} ms"


def match_truth(centroids, truth) -> list[int | None]:
    """For each true part, the index of the found centroid within half its radius (None: not found)."""
    out: list[int | None] = []
    for t in truth:
        d = [np.hypot(c[0] - t.centroid_px[0], c[1] - t.centroid_px[1]) for c in centroids]
        i = int(np.argmin(d)) if d else -1
        out.append(i if i >= 0 and d[i] < 0.5 * t.radius_px else None)
    return out


class Clock:
    """Wall and thread-CPU milliseconds of a block (CPU time is what the shared machine's load hides)."""

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.thread_time()
        return self

    def __exit__(self, *exc):
        self.wall_ms = (time.perf_counter() - self.wall) * 1e3
        self.cpu_ms = (time.thread_time() - self.cpu) * 1e3


def run_study(library, model, n_workspaces: int, seed: int, flip: float):
    """Per method: (truth, predicted) pairs, timings (wall, cpu) per part and per workspace; fused pose errors."""
    from tqdm import tqdm

    options = {"fd": {}, "svm": {"model": model}, "fused": {"model": model}}
    recognisers = {m: get_recogniser(m, library, **options[m]) for m in METHODS}
    acquirers = {m: Acquirer(library, m, "fft", **options[m]) for m in METHODS}
    names = library.names
    rng = np.random.default_rng(seed)
    pairs = {m: [] for m in METHODS}
    part_ms = {m: ([], []) for m in METHODS}
    workspace_ms = {m: ([], []) for m in METHODS}
    pose = {"angle": [], "flip_ok": [], "flipped_angle": []}
    for w in tqdm(range(n_workspaces), desc="workspaces", unit="ws"):
        placements = random_placements(rng, len(names), (500, 500), labels=names, flip_probability=flip,
                                       gap_px=6.0)
        scene = render_scene(placements, (500, 500), seed=seed * 1000 + w)
        regions = segment(scene.image)
        for method in METHODS:
            for region in regions:  # the recogniser alone, per part
                with Clock() as c:
                    recognisers[method](region, scene.image)
                part_ms[method][0].append(c.wall_ms)
                part_ms[method][1].append(c.cpu_ms)
            with Clock() as c:  # the whole acquisition: segment, recognise, fft pose
                acq = acquirers[method](scene.image)
            workspace_ms[method][0].append(c.wall_ms)
            workspace_ms[method][1].append(c.cpu_ms)
            found = match_truth([p.centroid_px for p in acq.parts], scene.truth)
            for truth, idx in zip(scene.truth, found):
                part = acq.parts[idx] if idx is not None else None
                label = part.label if part is not None else None
                pairs[method].append((truth.label, label or NONE))
                if method == "fused" and label == truth.label:
                    err = angle_error(part.angle_deg, truth.angle_deg, truth.symmetry)
                    pose["angle"].append(err)
                    pose["flip_ok"].append(part.flipped == truth.flipped)
                    if truth.flipped:
                        pose["flipped_angle"].append(err)
    return pairs, part_ms, workspace_ms, pose


def confusion(pairs, names) -> np.ndarray:
    cols = list(names) + [NONE]
    m = np.zeros((len(names), len(cols)), int)
    for t, p in pairs:
        m[names.index(t), cols.index(p)] += 1
    return m


def print_report(library, model, pairs, part_ms, workspace_ms, pose, n_ws):
    names = list(library.names)
    print(f"\nSVM: {model.info.source} samples, C={model.info.C:g} gamma={model.info.gamma:.3g}, "
          f"held-out accuracy {model.info.heldout_accuracy:.3f} ({model.info.n_test} of "
          f"{model.info.n_train + model.info.n_test})")
    print(f"\nsuccessful recognitions per part (of {n_ws}):")
    print(f"{'part':14s}" + "".join(f"{m:>8s}" for m in METHODS))
    for name in names:
        print(f"{name:14s}" + "".join(f"{sum(1 for t, p in pairs[m] if t == name and p == name):8d}"
                                      for m in METHODS))
    for m in METHODS:
        ok = sum(1 for t, p in pairs[m] if t == p)
        per = [sum(1 for t, p in pairs[m] if t == n and p == n) / n_ws for n in names]
        print(f"{m:6s} total {ok}/{len(pairs[m])} = {100 * ok / len(pairs[m]):.2f} %, "
              f"worst part {names[int(np.argmin(per))]} {100 * min(per):.1f} %")
    for m in METHODS:
        mat = confusion(pairs[m], names)
        print(f"\nconfusions of {m} (true -> predicted: count):")
        off = [(names[i], (names + [NONE])[j], mat[i, j]) for i in range(len(names))
               for j in range(len(names) + 1) if i != j and mat[i, j]]
        print("  " + ("; ".join(f"{a} -> {b}: {c}" for a, b, c in sorted(off, key=lambda x: -x[2])) or "none"))
    for title, data in (("time per part (recogniser call)", part_ms),
                        ("time per 500x500 workspace (acquire: segment + recognise + fft pose, 14 parts)",
                         workspace_ms)):
        print(f"\n{title}:")
        for m in METHODS:
            print(f"  {m:6s} wall {figures(data[m][0])} | thread CPU {figures(data[m][1])}")
    a = np.asarray(pose["angle"])
    fa = np.asarray(pose["flipped_angle"])
    print(f"\nfft pose of fused hits: angle error median {np.median(a):.3f} p95 {np.percentile(a, 95):.3f} "
          f"max {a.max():.3f} deg (n={len(a)}); flipped parts: median {np.median(fa):.3f} "
          f"max {fa.max():.3f} deg (n={len(fa)}); flip reported correctly {np.mean(pose['flip_ok']) * 100:.2f} %")


def plot(library, pairs, n_ws, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(library.names)
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(len(METHODS), 1, figsize=(10, 9), sharex=True)
    for ax, m in zip(axes, METHODS):
        counts = [sum(1 for t, p in pairs[m] if t == n and p == n) for n in names]
        ax.bar(range(1, len(names) + 1), counts, color="tab:blue")
        ax.axhline(n_ws, color="gray", lw=0.8, ls="--")
        ax.set_ylim(0, n_ws * 1.1)
        ax.set_ylabel("successes")
        ok = sum(counts)
        ax.set_title(f"{m}: {ok}/{len(pairs[m])} ({100 * ok / len(pairs[m]):.1f} %)")
    axes[-1].set_xticks(range(1, len(names) + 1), [f"{i}\n{n}" for i, n in enumerate(names, 1)], fontsize=7)
    fig.suptitle(f"successful recognitions per part in {n_ws} workspaces (paper Figs. 8, 10)")
    fig.tight_layout()
    fig.savefig(out / "recognition_counts.png", dpi=110)
    plt.close(fig)
    for m in METHODS:
        mat = confusion(pairs[m], names)
        fig, ax = plt.subplots(figsize=(8, 7))
        ax.imshow(mat, cmap="Blues")
        cols = names + [NONE]
        ax.set_xticks(range(len(cols)), cols, rotation=90, fontsize=7)
        ax.set_yticks(range(len(names)), names, fontsize=7)
        for i in range(mat.shape[0]):
            for j in range(mat.shape[1]):
                if mat[i, j]:
                    ax.text(j, i, str(mat[i, j]), ha="center", va="center", fontsize=6,
                            color="white" if mat[i, j] > n_ws / 2 else "black")
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        ax.set_title(f"confusion matrix, {m}")
        fig.tight_layout()
        fig.savefig(out / f"confusion_{m}.png", dpi=110)
        plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workspaces", type=int, default=65)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--library", type=Path, default=CONFIG_DIR / "parts")
    ap.add_argument("--model", type=Path, default=None, help="an SVM model file (default: train one now)")
    ap.add_argument("--flip", type=float, default=0.5, help="probability that a part lies upside down")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    args = ap.parse_args(argv)
    library = load_library(args.library)
    if args.model is not None:
        model = svm.load_model(args.model, library_hash=library.content_hash)
    else:
        t = time.perf_counter()
        model = svm.train_library_model(library, svm.synthesised_set(library, seed=args.seed), seed=args.seed)
        print(f"trained the SVM in {time.perf_counter() - t:.1f} s")
    pairs, part_ms, workspace_ms, pose = run_study(library, model, args.workspaces, args.seed + 1, args.flip)
    print_report(library, model, pairs, part_ms, workspace_ms, pose, args.workspaces)
    plot(library, pairs, args.workspaces, args.out)
    print(f"\nwrote {args.out / 'recognition_counts.png'} and confusion_<method>.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
