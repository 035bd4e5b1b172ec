"""The paper's appendix numbers beside ours, cell by cell (issue 12).

Reads the paper's appendix tables from its LaTeX source (by `\\label`, so the citation is exact)
and our `insight evaluate` runs' `results.json`, and prints a Markdown table: for each setting,
test-label regime and method, the paper's mean ± std over folds beside ours under both
decode-failure rules (model only: comparable with the paper, whose policy has no decode failures;
decode failures ask: as deployed). With further seeds of a setting (`--seeds DIR ...`), the range
of our model-only fold-mean F1 over the seeds is added, to show how far a seed moves it.

    python bench/paper_compare.py [--paper ../shared/paper/insight-paper.tex]
        [--run in_distribution=docs/results/full/in_distribution ...]
        [--seeds in_distribution=docs/results/full/in_distribution_seed1338 ...]

Nothing is typed by hand: every number comes from the two sources.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from insight_core.research.report import NAMES  # the methods' display names, as in tables.md

# (setting, test labels) -> the paper's appendix table
PAPER_TABLES = {
    ("in_distribution", "strong"): "tab:help_detection_test_strong_foldwise",
    ("in_distribution", "weak"): "tab:help_detection_test_weak_foldwise",
    ("shift", "strong"): "tab:ood_help_detection_test_strong_foldwise",
    ("shift", "weak"): "tab:ood_help_detection_test_weak",
}
COLUMNS = ("accuracy", "precision", "recall", "f1")  # the paper's appendix columns, in order
CELL = re.compile(r"([0-9.]+)\s*(?:\$\\pm\$|±)\s*([0-9.]+)")


class CompareError(ValueError):
    def __init__(self, field: str, expected: str, got: object):
        super().__init__(f"{field}: expected {expected}, got {got}")


def paper_table(tex: str, label: str) -> dict[str, dict[str, tuple[float, float]]]:
    """{method row name: {column: (mean, std)}} of the table labelled `label`."""
    at = tex.find(rf"\label{{{label}}}")
    if at < 0:
        raise CompareError("--paper", f"a table labelled {label}", "none")
    start = tex.rfind(r"\begin{tabular}", 0, at)
    body = tex[tex.find(r"\midrule", start) : tex.find(r"\bottomrule", start)]
    rows = {}
    for line in body.split(r"\\"):
        parts = [p.strip() for p in line.replace(r"\midrule", "").split("&")]
        if len(parts) != 1 + len(COLUMNS):
            continue
        cells = [CELL.search(p) for p in parts[1:]]
        if not all(cells):
            raise CompareError(f"--paper {label}", "mean ± std cells", line.strip()[:60])
        rows[parts[0]] = {c: (float(m[1]), float(m[2])) for c, m in zip(COLUMNS, cells)}
    if not rows:
        raise CompareError(f"--paper {label}", "method rows", "none")
    return rows


def _views(results: dict) -> dict[bool, dict[tuple[str, str], dict]]:
    asks = results["config"].get("decode_failed_asks", True)
    views = {asks: results["rows"]}
    if results.get("other_decode_rule"):
        views[results["other_decode_rule"]["decode_failed_asks"]] = results["other_decode_rule"]["rows"]
    return {rule: {(r["method"], r["test_labels"]): r for r in rows} for rule, rows in views.items()}


def _ms(row: dict | None, metric: str) -> str:
    if row is None:
        return "n/a"
    v = np.asarray(row["per_fold"][metric], dtype=float)
    return f"{np.nanmean(v):.3f} ± {np.nanstd(v):.3f}"


def _paper(cell: tuple[float, float] | None) -> str:
    return "n/a" if cell is None else f"{cell[0]:.3f} ± {cell[1]:.3f}"


def compare(tex: str, runs: dict[str, dict], seeds: dict[str, list[dict]]) -> str:
    lines = [
        "| Setting | Test labels | Method | F1 paper | F1 ours, model only | F1 ours, decode failures ask "
        "| F1 seed range (ours, model only) | Acc. paper | Acc. ours, model only "
        "| Acc. ours, decode failures ask |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (setting, labels), label in PAPER_TABLES.items():
        if setting not in runs:
            continue
        paper = paper_table(tex, label)
        views = _views(runs[setting])
        extra = [_views(r) for r in seeds.get(setting, [])]
        for method, name in NAMES.items():
            key = (method, labels)
            own = views.get(False, {}).get(key), views.get(True, {}).get(key)
            if own == (None, None):
                continue
            p = paper.get(name, {})
            f1s = [
                float(np.nanmean(v[False][key]["per_fold"]["f1"]))
                for v in [views, *extra]
                if False in v and key in v[False]
            ]
            if len(f1s) < 2:
                spread = "one seed"
            elif f"{min(f1s):.3f}" == f"{max(f1s):.3f}":
                spread = f"{min(f1s):.3f} (all {len(f1s)} seeds)"
            else:
                spread = f"{min(f1s):.3f}-{max(f1s):.3f} ({len(f1s)} seeds)"
            lines.append(
                f"| {setting} | {labels} | {name} | {_paper(p.get('f1'))} | {_ms(own[0], 'f1')} "
                f"| {_ms(own[1], 'f1')} | {spread} | {_paper(p.get('accuracy'))} | {_ms(own[0], 'accuracy')} "
                f"| {_ms(own[1], 'accuracy')} |"
            )
    return "\n".join(lines) + "\n"


def _pairs(values: list[str], flag: str) -> list[tuple[str, Path]]:
    out = []
    for v in values:
        name, sep, path = v.partition("=")
        if not sep or not name or not path:
            raise CompareError(flag, "SETTING=FOLDER", v)
        out.append((name, Path(path)))
    return out


def _load(path: Path, flag: str) -> dict:
    f = path / "results.json"
    if not f.is_file():
        raise CompareError(flag, "a folder with results.json", str(path))
    return json.loads(f.read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--paper", type=Path, default=Path("../shared/paper/insight-paper.tex"))
    ap.add_argument(
        "--run",
        action="append",
        default=None,
        help="SETTING=FOLDER (default: in_distribution and shift under docs/results/full)",
    )
    ap.add_argument("--seeds", action="append", default=[], help="SETTING=FOLDER of a further seed")
    args = ap.parse_args(argv)
    run_args = args.run or [
        "in_distribution=docs/results/full/in_distribution",
        "shift=docs/results/full/shift",
    ]
    try:
        if not args.paper.is_file():
            raise CompareError("--paper", "the paper's LaTeX source", str(args.paper))
        runs = {name: _load(p, "--run") for name, p in _pairs(run_args, "--run")}
        unknown = sorted(set(runs) - {s for s, _ in PAPER_TABLES})
        if unknown:
            raise CompareError("--run", f"settings among {sorted({s for s, _ in PAPER_TABLES})}", unknown)
        seeds: dict[str, list[dict]] = {}
        for name, p in _pairs(args.seeds, "--seeds"):
            seeds.setdefault(name, []).append(_load(p, "--seeds"))
        print(compare(args.paper.read_text(), runs, seeds), end="")
    except CompareError as exc:
        print(f"paper_compare: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
