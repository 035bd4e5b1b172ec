"""bench/seed_spread.py: seed spread beside fold spread, computed from results.json documents."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

_SPEC = importlib.util.spec_from_file_location(
    "seed_spread", Path(__file__).resolve().parents[1] / "bench" / "seed_spread.py"
)
seed_spread = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(seed_spread)

METHODS = ("insight-strong", "cp-s-entropy")
METRICS = ("accuracy", "precision", "recall", "f1", "roc_auc", "pr_auc")


def _results(seed: int, f1_strong: list[float], f1_model_only: list[float], epochs: int = 100) -> dict:
    """A minimal results.json: per-fold values; every metric but F1 is 0.5 + the fold index / 100."""

    def rows(f1: list[float]) -> list[dict]:
        out = []
        for method in METHODS:
            for labels in ("strong", "weak"):
                per_fold = {m: [0.5 + k / 100 for k in range(len(f1))] for m in METRICS}
                per_fold["f1"] = list(f1) if method == "insight-strong" else [0.4] * len(f1)
                out.append({"method": method, "test_labels": labels, "per_fold": per_fold})
        return out

    n = len(f1_strong)
    return {
        "config": {
            "seed": 1337,  # the fold seed: the same for every run of a setting
            "splits": "release",
            "beta": 0.2,
            "decode_failed_asks": True,
            "train": {"seed": seed, "max_epochs": epochs, "patience": 10},
        },
        "data": {"sources": {"data": ["ds/in_distribution"], "test": []}},
        "rows": rows(f1_strong),
        "other_decode_rule": {
            "decode_failed_asks": False,
            "rows": rows(f1_model_only),
            "wilcoxon": [
                {
                    "method": "insight-strong",
                    "baseline": "cp-s-entropy",
                    "metric": "f1",
                    "test_labels": "strong",
                    "p_value": 0.125,
                }
            ],
        },
        "folds": [{"fold": k, "n_test_episodes": 16} for k in range(n)],
        "wilcoxon": [
            {
                "method": "insight-strong",
                "baseline": "cp-s-entropy",
                "metric": "f1",
                "test_labels": "strong",
                "p_value": 0.25 if seed == 1337 else 0.5,
            }
        ],
    }


def _write(root: Path, name: str, doc: dict) -> None:
    (root / name).mkdir(parents=True)
    (root / name / "results.json").write_text(json.dumps(doc))


def test_spread_figures_from_per_fold_values(tmp_path):
    a, b = [0.2, 0.6, 0.7], [0.4, 0.6, 0.9]
    _write(tmp_path, "in_distribution", _results(1337, a, [0.1, 0.1, 0.1]))
    _write(tmp_path, "in_distribution_seed1338", _results(1338, b, [0.3, 0.3, 0.3]))
    runs, unfinished = seed_spread.discover(tmp_path)
    assert sorted(runs["in_distribution"]) == [1337, 1338] and unfinished == []

    (e,) = [
        x
        for x in seed_spread.spread(runs["in_distribution"], True)
        if (x["method"], x["test_labels"], x["metric"]) == ("insight-strong", "strong", "f1")
    ]
    means = np.array([np.mean(a), np.mean(b)])
    assert e["seed_means"] == pytest.approx({1337: means[0], 1338: means[1]})
    assert e["seed_std"] == pytest.approx(np.std(means))
    assert e["seed_range"] == pytest.approx(means[1] - means[0])
    assert e["fold_std"] == pytest.approx((np.std(a) + np.std(b)) / 2)
    assert e["foldwise_seed_std"] == pytest.approx(np.mean(np.std([a, b], axis=0)))

    # the other decode rule is read from other_decode_rule; a method without a seed effect has 0 spread
    model_only = {(x["method"], x["metric"]): x for x in seed_spread.spread(runs["in_distribution"], False)}
    assert model_only[("insight-strong", "f1")]["seed_means"] == pytest.approx({1337: 0.1, 1338: 0.3})
    assert model_only[("cp-s-entropy", "f1")]["seed_std"] == 0.0

    assert seed_spread.main(["--root", str(tmp_path), "--out", str(tmp_path / "seeds.md")]) == 0
    text = (tmp_path / "seeds.md").read_text()
    assert f"| Strong Superv. | strong | {means[0]:.3f} | {means[1]:.3f} |" in text
    deployed, model_only = text.split("**Does the verdict depend on the seed?**")[1:]
    assert "| Strong Superv. | CP-S (entropy) | 0.250 / 0.500 |" in deployed
    assert "| Strong Superv. | CP-S (entropy) | 0.125 / 0.125 |" in model_only
    assert "Weak Superv." not in text  # these runs trained no weak model: no rows of n/a


def test_unfinished_run_is_listed_not_used(tmp_path):
    _write(tmp_path, "shift", _results(1337, [0.5, 0.6], [0.5, 0.6]))
    (tmp_path / "shift_seed1338" / "folds").mkdir(parents=True)
    (tmp_path / "shift_seed1338" / "folds" / "fold_0.json").write_text("{}")
    runs, unfinished = seed_spread.discover(tmp_path)
    assert list(runs["shift"]) == [1337]
    assert unfinished == ["`shift_seed1338` (1 fold files, no results.json)"]
    text = seed_spread.markdown(runs, unfinished, "cmd")
    assert "One seed only: no seed spread." in text and "shift_seed1338" in text


def test_runs_differing_beyond_the_seed_are_refused(tmp_path, capsys):
    _write(tmp_path, "in_distribution", _results(1337, [0.5, 0.6], [0.5, 0.6]))
    _write(tmp_path, "in_distribution_seed1338", _results(1338, [0.5, 0.6], [0.5, 0.6], epochs=40))
    assert seed_spread.main(["--root", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "in_distribution_seed1338.config: expected the config of seed 1337 but the seed" in err
    assert err.endswith("got train.max_epochs: 100 -> 40")  # names the field that differs
    assert not (tmp_path / "seeds.md").exists()


def test_fields_added_later_and_the_seeds_own_models_compare_equal(tmp_path):
    """An older run lacks `ensemble` and `train.model.context` (it ran without them); a shift run
    scores its own seed's fold models (`--models-from .../in_distribution_seed1338`)."""
    old = _results(1337, [0.5, 0.6], [0.5, 0.6])
    old["config"]["models_from"] = "docs/results/x/in_distribution"
    new = _results(1338, [0.5, 0.7], [0.5, 0.7])
    new["config"].update(ensemble=False, models_from="docs/results/x/in_distribution_seed1338")
    new["config"]["train"]["model"] = {"context": "none"}
    _write(tmp_path, "shift", old)
    _write(tmp_path, "shift_seed1338", new)
    runs, _ = seed_spread.discover(tmp_path)
    seed_spread.check_comparable("shift", runs["shift"])  # no error

    for field, value in (("models_from", "docs/results/x/combined_seed1338"), ("ensemble", True)):
        other = json.loads(json.dumps(new))
        other["config"][field] = value
        with pytest.raises(seed_spread.SpreadError, match="shift_seed1338.config"):
            seed_spread.check_comparable("shift", {1337: old, 1338: other})
    other = json.loads(json.dumps(new))
    other["config"]["train"]["model"]["context"] = "previous"
    with pytest.raises(seed_spread.SpreadError, match="shift_seed1338.config"):
        seed_spread.check_comparable("shift", {1337: old, 1338: other})


def test_folder_name_and_config_seed_must_agree(tmp_path, capsys):
    _write(tmp_path, "in_distribution_seed1339", _results(1338, [0.5], [0.5]))
    assert seed_spread.main(["--root", str(tmp_path)]) == 2
    assert "config.train.seed: expected 1339 (the folder's name), got 1338" in capsys.readouterr().err


_SPEC2 = importlib.util.spec_from_file_location(
    "paper_compare", Path(__file__).resolve().parents[1] / "bench" / "paper_compare.py"
)
paper_compare = importlib.util.module_from_spec(_SPEC2)
_SPEC2.loader.exec_module(paper_compare)

TEX = r"""
\begin{table*}[htbp!]
\begin{tabular}{lcccc}
\toprule
Method & Acc. & Prec. & Rec. & F1 \\
\midrule
Strong Superv. & \textbf{0.887 $\pm$ 0.044} & 0.800 $\pm$ 0.122 & 0.784 $\pm$ 0.102
  & \textbf{0.782 $\pm$ 0.075} \\
CP-S (entropy) & 0.484 $\pm$ 0.034 & 0.323 $\pm$ 0.100 & 0.818 $\pm$ 0.090 & 0.450 $\pm$ 0.096 \\
\bottomrule
\end{tabular}
\label{tab:help_detection_test_strong_foldwise}
\end{table*}
"""
TEX_BOTH = TEX + TEX.replace("test_strong_foldwise", "test_weak_foldwise").replace("0.782", "0.752")


def test_paper_table_is_read_by_label():
    rows = paper_compare.paper_table(TEX, "tab:help_detection_test_strong_foldwise")
    assert rows["Strong Superv."]["f1"] == (0.782, 0.075)
    assert rows["CP-S (entropy)"]["accuracy"] == (0.484, 0.034)
    with pytest.raises(ValueError, match="--paper: expected a table labelled tab:nope, got none"):
        paper_compare.paper_table(TEX, "tab:nope")


def test_compare_puts_paper_and_both_decode_rules_side_by_side():
    ours = _results(1337, [0.2, 0.6], [0.1, 0.3])
    other = _results(1338, [0.2, 0.6], [0.5, 0.7])
    text = paper_compare.compare(TEX_BOTH, {"in_distribution": ours}, {"in_distribution": [other]})
    row = next(line for line in text.splitlines() if "| strong | Strong Superv." in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[3:7] == ["0.782 ± 0.075", "0.200 ± 0.100", "0.400 ± 0.200", "0.200-0.600 (2 seeds)"]
    assert cells[7] == "0.887 ± 0.044"
    weak = next(line for line in text.splitlines() if "| weak | Strong Superv." in line)
    assert "| 0.752 ± 0.075 |" in weak
    # a method the paper's table lacks reads n/a, not a made-up number; one we did not run has no row
    cp = next(line for line in text.splitlines() if "| strong | CP-S (entropy)" in line)
    assert "0.450 ± 0.096" in cp and "| 0.400 (all 2 seeds) |" in cp
    assert "Weak Superv." not in text
    with pytest.raises(ValueError, match="tab:ood_help_detection_test_strong_foldwise"):
        paper_compare.compare(TEX_BOTH, {"shift": ours}, {})
