"""Figures of an evaluation (matplotlib, Agg backend, PNG): box plots, ROC curves, an episode timeline.

`box_plots`: per test labels, one panel per metric; a box per method across folds with the mean
(dashed) and median (solid) lines and a +-1 std error bar, as in the paper's figure; brackets with
stars mark the paired Wilcoxon tests between an INSIGHT model and a baseline (* p < 0.05,
** p < 0.01). `timeline`: one episode step by step: its four features (token means), its help
labels (shaded), every method's score and flags. `roc_figure` (runs with `threshold_free`): every
method's ROC curve over the pooled test steps of all folds on one figure, its per-fold mean
ROC-AUC in the legend. Box-plot brackets mark INSIGHT against CP and asking always (`BRACKETED`).

Both are written as 256-colour palette PNGs (`_save`): about a third of matplotlib's RGBA file, so
the committed runs' figures stay small (issue 33); the plots' flat colours are kept exactly and
only anti-aliased edges round to the nearest palette colour.
"""

from __future__ import annotations

from io import BytesIO
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402  (matplotlib's own dependency)

from insight_core.research.report import NAMES  # noqa: E402

# Box-plot brackets: INSIGHT against CP and asking always only (the other baselines' tests are in
# the tables; a bracket for each would stack a dozen per panel).
BRACKETED = ("ask-always",)
METRICS = (("accuracy", "Accuracy"), ("precision", "Precision"), ("recall", "Recall"), ("f1", "F1"))


def box_plots(results: dict, out_dir: Path) -> list[Path]:
    paths = []
    for labels in ("strong", "weak"):
        rows = [r for r in results["rows"] if r["test_labels"] == labels]
        if not rows:
            continue
        methods = [r["method"] for r in rows]
        fig, axes = plt.subplots(1, len(METRICS), figsize=(4.2 * len(METRICS), 4.2), squeeze=False)
        for ax, (metric, title) in zip(axes[0], METRICS):
            data = [np.asarray([v for v in r["per_fold"][metric] if v is not None], float) for r in rows]
            pos = np.arange(1, len(rows) + 1)
            ax.boxplot(
                data,
                positions=pos,
                widths=0.6,
                showmeans=True,
                meanline=True,
                meanprops={"linestyle": "--", "color": "black"},
                medianprops={"color": "tab:orange"},
            )
            means = [d.mean() if d.size else np.nan for d in data]
            stds = [d.std() if d.size else np.nan for d in data]
            ax.errorbar(pos + 0.35, means, yerr=stds, fmt="none", ecolor="gray", capsize=3)
            _stars(ax, [t for t in results["wilcoxon"] if t["baseline"] in BRACKETED or
                        t["baseline"].startswith("cp-")], labels, metric, methods)
            ax.set_xticks(pos, [NAMES.get(m, m) for m in methods], rotation=45, ha="right", fontsize=8)
            ax.set_title(title)
            ax.set_ylim(-0.05, None)
            ax.set_yticks(np.linspace(0, 1, 6))  # metrics live in [0, 1]; above is star room
        fig.suptitle(f"Test={labels.upper()} labels: per-fold metrics (Wilcoxon: * p<0.05, ** p<0.01)")
        fig.tight_layout()
        path = out_dir / f"boxplot_test_{labels}.png"
        _save(fig, path)
        paths.append(path)
    return paths


def _stars(ax, tests: list[dict], labels: str, metric: str, methods: list[str]) -> None:
    top = ax.get_ylim()[1]
    level = 0
    for t in tests:
        if t["test_labels"] != labels or t["metric"] != metric or not t["stars"]:
            continue
        if t["method"] not in methods or t["baseline"] not in methods:
            continue
        a, b = methods.index(t["method"]) + 1, methods.index(t["baseline"]) + 1
        y = top + 0.06 * level
        ax.plot([a, a, b, b], [y - 0.015, y, y, y - 0.015], color="black", lw=0.8)
        ax.text((a + b) / 2, y, t["stars"], ha="center", va="bottom", fontsize=9)
        level += 1
    if level:
        ax.set_ylim(top=top + 0.06 * level + 0.05)


def roc_figure(results: dict, path: Path) -> Path | None:
    """One ROC figure of every method with a curve (None when no method has one)."""
    tf = results["threshold_free"]
    curves = {m: c for m, c in tf.get("roc", {}).items() if c}
    if not curves:
        return None
    auc = {r["method"]: r["mean"].get("step_roc_auc") for r in tf["rows"]}
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    styles = ["-", "--", "-.", ":"]
    for i, (m, c) in enumerate(curves.items()):
        a = auc.get(m)
        label = f"{NAMES.get(m, m)} ({'n/a' if a is None else f'{a:.3f}'})"
        width = 2.2 if m.startswith("insight-") else 1.1
        ax.plot(c["fpr"], c["tpr"], styles[i % len(styles)], lw=width, label=label)
    ax.plot([0, 1], [0, 1], color="gray", lw=0.6)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("false-ask rate (labelled no-help steps)")
    ax.set_ylabel("help-step recall")
    ax.legend(fontsize=7, loc="lower right", title="method (mean step ROC-AUC over folds)", title_fontsize=7)
    ax.set_title("ROC of every method, test steps of all folds pooled", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return path


def timeline(view: dict, path: Path) -> Path:
    """Per-step figure of one episode from `evalstats.timeline`'s view."""
    steps = np.arange(1, len(view["labels"]) + 1)
    feats = np.asarray(view["features_mean"])  # (S, 4)
    methods = list(view["methods"])
    fig, axes = plt.subplots(
        6,
        1,
        figsize=(10, 11),
        sharex=True,
        gridspec_kw={"height_ratios": [1, 1, 1, 1, 1.4, 0.35 * len(methods) + 0.7]},
    )
    help_steps = steps[np.asarray(view["labels"]) == 1]
    for ax in axes:
        for s in help_steps:
            ax.axvspan(s - 0.5, s + 0.5, color="tab:red", alpha=0.12, lw=0)
    for ax, (j, name) in zip(axes[:4], enumerate(("AU", "EU", "entropy", "logp"))):
        ax.plot(steps, feats[:, j], marker=".", color="tab:blue")
        ax.set_ylabel(f"{name}\n(token mean)", fontsize=8)
    for m in methods:
        if m.startswith("insight-"):
            axes[4].plot(steps, view["methods"][m]["score"], marker=".", label=NAMES.get(m, m))
    axes[4].axhline(0.5, color="gray", ls=":", lw=0.8)
    axes[4].set_ylabel("help probability", fontsize=8)
    axes[4].set_ylim(-0.02, 1.02)
    if any(m.startswith("insight-") for m in methods):
        axes[4].legend(fontsize=7, loc="upper left")
    rows = [
        ("decode failed", np.asarray(view["decode_failed"], bool)),
        *((NAMES.get(m, m), np.asarray(view["methods"][m]["flags"], bool)) for m in methods),
    ]
    for r, (_, flags) in enumerate(rows):
        axes[5].scatter(steps[flags], np.full(flags.sum(), r), marker="|", s=120, color="black")
    axes[5].set_yticks(range(len(rows)), [n for n, _ in rows], fontsize=7)
    axes[5].set_ylim(-0.6, len(rows) - 0.4)
    axes[5].set_xlabel("step (shaded: labelled help)")
    outcome = {1: "failure", 0: "success", -1: "unknown"}[view["outcome"]]
    fig.suptitle(f"Episode {view['episode_id']} (fold {view['fold']}, {outcome}): features, scores, flags")
    fig.tight_layout()
    _save(fig, path)
    return path


def _save(fig, path: Path) -> None:
    """`fig` at 110 dpi as a 256-colour palette PNG (median cut, no dithering), then closed."""
    buf = BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    buf.seek(0)
    with Image.open(buf) as rgba:
        palette = rgba.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    palette.save(path, optimize=True)
