"""Gather several `insight evaluate` runs (one per setting) into one results file.

Each run's `results.json` is kept whole under `runs[setting]`; its `rows` (offline metrics) and
`realtime` rows are also copied into the top-level `rows` / `realtime` lists with a `setting`
field added, so one table of every setting can be read without knowing the runs' layout.
"""

from __future__ import annotations

import json
from pathlib import Path

from insight_core.errors import InsightError


def gather(runs: dict[str, Path], extra: dict | None = None) -> dict:
    """`runs` maps a setting name to an evaluate output folder (or its results.json)."""
    out: dict = {"settings": list(runs), "rows": [], "realtime": [], "runs": {}, **(extra or {})}
    for setting, path in runs.items():
        path = Path(path)
        file = path / "results.json" if path.is_dir() else path
        try:
            run = json.loads(file.read_text())
        except (OSError, ValueError) as e:
            raise InsightError(f"run {setting}", "an `insight evaluate` results.json", str(e)) from None
        for key in ("rows", "realtime"):
            if not isinstance(run.get(key), list):
                raise InsightError(f"run {setting}.{key}", "a list of rows", type(run.get(key)).__name__)
            out[key].extend({"setting": setting, **row} for row in run[key])
        out["runs"][setting] = run
    return out


def f1_table(results: dict) -> str:
    """A Markdown table: F1 (mean ± std over folds, and pooled) per setting, method and labels."""
    lines = ["| Setting | Method | Train labels | Test labels | F1 (mean ± std) | F1 (pooled) | Acc. |",
             "|---|---|---|---|---|---|---|"]
    for row in results["rows"]:
        mean, std, pooled = row["mean"], row["std"], row.get("pooled", {})

        def fmt(v: float | None) -> str:
            return "n/a" if v is None else f"{v:.3f}"

        lines.append(f"| {row['setting']} | {row['method']} | {row.get('train_labels', '')} | "
                     f"{row['test_labels']} | {fmt(mean['f1'])} ± {fmt(std['f1'])} | "
                     f"{fmt(pooled.get('f1'))} | {fmt(mean['accuracy'])} |")
    return "\n".join(lines) + "\n"
