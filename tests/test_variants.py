"""bench/variants.py: variants against the release's recipe, paired fold by fold, from real
(tiny) `insight evaluate` runs."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from insight_cli.main import main as insight
from insight_core.research.datasets import write_dataset
from insight_core.research.synthetic import synthetic_dataset

_SPEC = importlib.util.spec_from_file_location(
    "variants", Path(__file__).resolve().parents[1] / "bench" / "variants.py"
)
variants = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(variants)

TINY = ["--folds", "3", "--splits", "release", "--epochs", "2", "--patience", "2", "--d-ff", "64"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    before = torch.get_num_threads()
    root = tmp_path_factory.mktemp("variants")
    write_dataset(root / "ds", synthetic_dataset(15, seed=3, steps=(4, 7), tokens=(5, 12), prefix="v"))
    base, var = root / "full", root / "variants"
    data = ["evaluate", "--data", str(root / "ds"), *TINY, "--jobs", "1"]
    insight([*data, "--out", str(base / "in_distribution")])
    insight([*data, "--out", str(var / "in_distribution_balanced"), "--class-weight", "balanced",
             "--methods", "insight-strong", "insight-weak"])
    torch.set_num_threads(before)
    return root, base, var


def test_variant_rows_are_paired_fold_differences_with_wilcoxon(runs):
    root, base, var = runs
    assert variants.main(["--baseline", str(base), "--variants", str(var), "--out", str(root / "v.md")]) == 0
    found = json.loads((root / "v.json").read_text())["runs"]["in_distribution_balanced"]
    assert found["setting"] == "in_distribution" and found["options"]["class_weight"] == "balanced"
    b = json.loads((base / "in_distribution" / "results.json").read_text())
    v = json.loads((var / "in_distribution_balanced" / "results.json").read_text())
    key = ("insight-strong", "strong", "f1", True)
    row = next(r for r in found["rows"]
               if (r["method"], r["test_labels"], r["metric"], r["decode_failed_asks"]) == key)

    def f1(results: dict) -> np.ndarray:
        return np.array(next(r for r in results["rows"] if (r["method"], r["test_labels"]) == key[:2])
                        ["per_fold"]["f1"])

    fb, fv = f1(b), f1(v)
    assert row["delta"] == pytest.approx(float(np.nanmean(fv - fb)))
    assert row["n_folds"] == 3 and 0 < row["p_value"] <= 1
    assert {r["decode_failed_asks"] for r in found["rows"]} == {True, False}
    assert "in_distribution: balanced" in (root / "v.md").read_text()


def test_a_variant_with_another_recipe_is_refused(runs, tmp_path, capsys):
    root, base, _ = runs
    other = tmp_path / "variants"
    insight(["evaluate", "--data", str(root / "ds"), "--out", str(other / "in_distribution_lr"), *TINY,
             "--jobs", "1", "--lr", "1e-3", "--methods", "insight-strong"])
    argv = ["--baseline", str(base), "--variants", str(other), "--out", str(tmp_path / "v.md")]
    assert variants.main(argv) == 2
    assert "config: expected the recipe of" in capsys.readouterr().err


def test_a_feed_forward_width_is_a_variant_and_another_model_change_is_not(runs, tmp_path, capsys):
    root, base, _ = runs
    wide, deep = tmp_path / "wide", tmp_path / "deep"
    common = ["evaluate", "--data", str(root / "ds"), *TINY, "--jobs", "1", "--methods", "insight-strong"]
    insight([*common, "--d-ff", "32", "--out", str(wide / "in_distribution_dff32")])
    insight([*common, "--layers", "2", "--out", str(deep / "in_distribution_layers2")])

    def run(folder: Path, out: str) -> int:
        argv = ["--baseline", str(base), "--variants", str(folder), "--out", str(tmp_path / out)]
        return variants.main(argv)

    assert run(wide, "w.md") == 0  # TINY's --d-ff 64 is the baseline's width; 32 is the variant's
    wide_run = json.loads((tmp_path / "w.json").read_text())["runs"]["in_distribution_dff32"]
    assert wide_run["options"]["d_ff"] == 32
    assert run(deep, "d.md") == 2
    assert "config: expected the recipe of" in capsys.readouterr().err


def test_a_release_rerun_beside_the_variants_is_their_baseline(runs, tmp_path):
    root, base, var = runs
    both = tmp_path / "variants"
    shutil.copytree(var / "in_distribution_balanced", both / "in_distribution_balanced")
    insight(["evaluate", "--data", str(root / "ds"), *TINY, "--jobs", "1", "--out",
             str(both / "in_distribution_release"), "--methods", "insight-strong", "insight-weak"])
    argv = ["--baseline", str(base), "--variants", str(both), "--out", str(tmp_path / "v.md")]
    assert variants.main(argv) == 0
    found = json.loads((tmp_path / "v.json").read_text())["runs"]
    assert found["in_distribution_balanced"]["baseline"] == str(both / "in_distribution_release")
    rerun = found["in_distribution_release"]
    assert rerun["baseline"] == str(base / "in_distribution")
    # the same recipe retrained on the same machine: every fold equal, so every delta is 0
    assert {r["delta"] for r in rerun["rows"]} == {0.0}


def test_the_fold_model_ensemble_is_a_variant_of_the_same_fold_models(runs, tmp_path):
    """`insight evaluate --ensemble` on a test set, against the same fold models one by one."""
    root, _, _ = runs
    write_dataset(tmp_path / "other", synthetic_dataset(6, seed=8, steps=(4, 7), tokens=(5, 12), prefix="o"))
    common = ["evaluate", "--data", str(root / "ds"), *TINY, "--jobs", "1", "--methods", "insight-strong"]
    saved, base, var = tmp_path / "saved", tmp_path / "full", tmp_path / "variants"
    assert insight([*common, "--save-models", "--out", str(saved)]) == 0
    test = ["--test", str(tmp_path / "other"), "--models-from", str(saved)]
    assert insight([*common, *test, "--out", str(base / "shift")]) == 0
    assert insight([*common, *test, "--ensemble", "--out", str(var / "shift_ensemble")]) == 0
    argv = ["--baseline", str(base), "--variants", str(var), "--out", str(tmp_path / "v.md")]
    assert variants.main(argv) == 0
    found = json.loads((tmp_path / "v.json").read_text())["runs"]["shift_ensemble"]
    assert found["options"]["ensemble"] is True and found["baseline"] == str(base / "shift")
    per_fold = json.loads((var / "shift_ensemble" / "results.json").read_text())["rows"][0]["per_fold"]["f1"]
    assert len(set(per_fold)) == 1  # one ensemble, the same in every fold


def test_a_variant_under_another_seed_is_paired_with_the_release_recipe_of_that_seed(runs, tmp_path, capsys):
    """`<setting>_<variant>_seed<N>` against `BASELINE/<setting>_seed<N>`; the seed table holds
    one row per seed, each with that seed's own paired delta."""
    root, base, var = runs
    common = ["evaluate", "--data", str(root / "ds"), *TINY, "--jobs", "1"]
    full, both = tmp_path / "full", tmp_path / "variants"
    shutil.copytree(base / "in_distribution", full / "in_distribution")
    shutil.copytree(var / "in_distribution_balanced", both / "in_distribution_balanced")
    assert insight([*common, "--seed", "7", "--out", str(full / "in_distribution_seed7")]) == 0
    assert insight([*common, "--seed", "7", "--class-weight", "balanced", "--methods", "insight-strong",
                    "insight-weak", "--out", str(both / "in_distribution_balanced_seed7")]) == 0
    argv = ["--baseline", str(full), "--variants", str(both), "--out", str(tmp_path / "v.md")]
    assert variants.main(argv) == 0
    doc = json.loads((tmp_path / "v.json").read_text())
    seeded = doc["runs"]["in_distribution_balanced_seed7"]
    assert seeded["variant"] == "balanced" and seeded["seed"] == 7
    assert seeded["baseline"] == str(full / "in_distribution_seed7")
    row = next(r for r in doc["seeds"] if (r["method"], r["decode_failed_asks"]) == ("insight-strong", True))
    assert [s["seed"] for s in row["seeds"]] == [7, 1337]
    deltas = {s["seed"]: s["delta"] for s in row["seeds"]}
    for name, seed in (("in_distribution_balanced", 1337), ("in_distribution_balanced_seed7", 7)):
        own = variants.find_row(doc["runs"][name]["rows"], "insight-strong", "strong", "f1", True)
        assert deltas[seed] == own["delta"]
    assert row["mean_delta"] == pytest.approx(np.mean(list(deltas.values())))
    # a seeded variant whose seed has no release run is refused
    shutil.copytree(both / "in_distribution_balanced_seed7", both / "in_distribution_balanced_seed8")
    assert variants.main(argv) == 2
    assert "in_distribution_seed8" in capsys.readouterr().err
