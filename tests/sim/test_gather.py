"""`insight sim gather`: evaluate runs merged, every row tagged with its setting."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from insight_cli.main import main


def fake_run(folder: Path, f1: float) -> Path:
    """The part of an `insight evaluate` results.json that gather reads."""
    folder.mkdir(parents=True)
    metrics = {"f1": f1, "accuracy": 0.9}
    row = {"method": "insight-strong", "train_labels": "strong", "test_labels": "strong",
           "mean": metrics, "std": {"f1": 0.01, "accuracy": 0.0}, "pooled": metrics}
    (folder / "results.json").write_text(json.dumps({"rows": [row], "realtime": [{"method": "m"}]}))
    return folder


def test_rows_are_tagged_and_runs_kept(tmp_path: Path) -> None:
    a, b = fake_run(tmp_path / "a", 0.7), fake_run(tmp_path / "b", 0.4)
    out = tmp_path / "docs" / "results.json"
    runs = ["--run", f"in_distribution={a}", "--run", f"shift={b}"]
    assert main(["sim", "gather", *runs, "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    tagged = [(r["setting"], r["mean"]["f1"]) for r in results["rows"]]
    assert tagged == [("in_distribution", 0.7), ("shift", 0.4)]
    assert [r["setting"] for r in results["realtime"]] == ["in_distribution", "shift"]
    assert set(results["runs"]) == {"in_distribution", "shift"}
    table = (out.parent / "f1_by_setting.md").read_text()
    assert "| shift | insight-strong | strong | strong | 0.400 ± 0.010 | 0.400 | 0.900 |" in table


@pytest.mark.parametrize("spec", ["no-equals-sign", "=folder", "setting="])
def test_bad_run_spec_is_refused(tmp_path: Path, spec: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "gather", "--run", spec, "--out", str(tmp_path / "r.json")]) == 2
    assert "SETTING=DIR" in capsys.readouterr().err


def test_a_folder_without_results_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "gather", "--run", f"ood={tmp_path}", "--out", str(tmp_path / "r.json")]) == 2
    assert "run ood" in capsys.readouterr().err
