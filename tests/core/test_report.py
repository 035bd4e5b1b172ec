"""Tables and figures from a hand-made results document (no training needed)."""

from __future__ import annotations

import numpy as np

from insight_core.research import plots
from insight_core.research.evalstats import jsonable, wilcoxon_tests
from insight_core.research.pipeline import write_reports
from insight_core.research.report import tables


def _results() -> dict:
    rng = np.random.default_rng(0)
    rows, realtime = [], []
    for i, method in enumerate(("insight-strong", "insight-weak", "cp-s-entropy", "cp-w-perplexity")):
        for labels in ("strong", "weak"):
            per_fold = {
                m: (0.9 - 0.1 * i + 0.01 * rng.normal(size=10)).tolist()
                for m in ("accuracy", "precision", "recall", "f1", "roc_auc", "pr_auc")
            }
            mean = {k: float(np.mean(v)) for k, v in per_fold.items()}
            std = {k: float(np.std(v)) for k, v in per_fold.items()}
            rows.append(
                {
                    "method": method,
                    "train_labels": "strong",
                    "test_labels": labels,
                    "per_fold": per_fold,
                    "mean": mean,
                    "std": std,
                    "pooled": {},
                }
            )
        realtime.append(
            {
                "method": method,
                "mean": {"ttfh": 5.0 + i, "success_purity": float("nan")},
                "std": {"ttfh": 1.0, "success_purity": float("nan")},
            }
        )
    res = {"config": {"beta": 0.2}, "rows": rows, "realtime": realtime}
    res["wilcoxon"] = wilcoxon_tests(rows)
    return jsonable(res)


def test_tables_have_the_papers_shape():
    res = _results()
    md, tex = tables(res, latex=False), tables(res, latex=True)
    assert "**Help detection on Test=STRONG labels and CP (beta = 0.20)" in md
    assert "| Strong Superv. | **0.9" in md  # best accuracy in bold
    assert "| CP-S (entropy) |" in md and "n/a" in md  # a NaN metric shows as n/a
    assert tex.count(r"\begin{tabular}{lcccccc}") == 2 and r"\textbf{Test=WEAK}" in tex
    assert r"$\pm$" in tex and r"\toprule" in tex and "n/a" not in tex
    assert "| strong | f1 | Strong Superv. | CP-S (entropy) |" in md and "| ** |" in md


def test_figures_are_written(tmp_path):
    res = _results()
    res["timeline"] = {
        "episode_id": "e",
        "fold": 0,
        "outcome": 1,
        "step_index": [0, 1, 2],
        "features_mean": [[0.1, 0.2, 1.0, -0.1]] * 3,
        "labels": [0, 1, 1],
        "decode_failed": [False, False, True],
        "methods": {
            "insight-strong": {"score": [0.1, 0.7, 0.9], "flags": [False, True, True], "threshold": 0.5},
            "cp-s-entropy": {"score": [1.0, 2.0, 3.0], "flags": [True, True, True], "threshold": None},
        },
    }
    files = write_reports(res, tmp_path)
    assert {f.name for f in files} == {
        "tables.md",
        "tables.tex",
        "boxplot_test_strong.png",
        "boxplot_test_weak.png",
        "timeline.png",
    }
    for f in files:
        if f.suffix == ".png":
            assert f.read_bytes()[:4] == b"\x89PNG"


def test_significant_pairs_get_star_brackets():
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.set_ylim(0, 1)
    tests = [
        {
            "test_labels": "strong",
            "metric": "f1",
            "method": "insight-strong",
            "baseline": "cp-s-entropy",
            "stars": "**",
        },
        {
            "test_labels": "strong",
            "metric": "f1",
            "method": "insight-weak",
            "baseline": "cp-s-entropy",
            "stars": "",
        },
    ]
    plots._stars(ax, tests, "strong", "f1", ["insight-strong", "insight-weak", "cp-s-entropy"])
    assert [t.get_text() for t in ax.texts] == ["**"]
    plt.close(fig)
