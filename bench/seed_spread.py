"""Seed spread beside fold spread, from the committed full-protocol runs (issue 12).

Reads every `results.json` under ROOT named `<setting>/` (the first seed) or `<setting>_seed<N>/`
(further seeds), groups them by setting, checks that the runs of one setting differ only in the
seed (config, data and folds), and writes Markdown: for each method and both test-label regimes,
each seed's fold-mean, the spread across seeds and the spread across folds within a seed, under
both decode-failure rules (as deployed: a decode failure asks; model only: the paper's setting).
Folders with fold files but no `results.json` (unfinished runs) are listed, never used.

Every figure is computed here from `rows[*].per_fold` (and `other_decode_rule.rows`); none is
typed by hand. Definitions (std is the population std, as in `insight evaluate`'s tables):

- seed mean: the mean over a run's folds; seed std / range: std / max - min of the seed means;
- fold std: std over one seed's folds, averaged over the seeds;
- fold-wise seed std: std across seeds of one fold's value (the same test episodes, only the
  seed differs), averaged over the folds.

    python bench/seed_spread.py [--root docs/results/full] [--out docs/results/full/seeds.md]

Not a timing benchmark: it reads JSON and needs neither torch nor the data.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

from insight_core.config_io import config_changes, to_dict
from insight_core.research.eval_config import EvalConfig
from insight_core.research.report import NAMES, rows_under_rule  # display names as in tables.md

METRICS = (
    ("f1", "F1"),
    ("accuracy", "Acc."),
    ("precision", "Prec."),
    ("recall", "Rec."),
    ("roc_auc", "ROC-AUC"),
    ("pr_auc", "PR-AUC"),
)
RULES = ((True, "decode failures ask (as deployed)"), (False, "model only (the paper's setting)"))
FOLDER = re.compile(r"^(?P<setting>[A-Za-z0-9_-]+?)(?:_seed(?P<seed>\d+))?$")


class SpreadError(ValueError):
    """Bad input: names the field, what was expected and what arrived (the project's rule)."""

    def __init__(self, field: str, expected: str, got: object):
        super().__init__(f"{field}: expected {expected}, got {got}")


SEED_SUFFIX = re.compile(r"_seed\d+$")


def _with_defaults(doc: dict, defaults: dict) -> dict:
    """`doc` with every field it lacks taken from `defaults`: a run made before a config field
    existed ran with what is now that field's default (e.g. `ensemble`, `train.model.context`)."""
    out = dict(doc)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(value, dict) and isinstance(out[key], dict):
            out[key] = _with_defaults(out[key], value)
    return out


def _without_seed(config: dict) -> dict:
    """The config, completed with today's defaults, with what may differ between the seeds of one
    setting taken out: the seed, whether the models were saved, and the `_seed<N>` of a
    `--models-from` run (each seed is scored from its own seed's fold models)."""
    defaults = json.loads(json.dumps(to_dict(EvalConfig()), default=str))
    doc = _with_defaults(json.loads(json.dumps(config)), defaults)
    doc.pop("save_models", None)
    doc["train"].pop("seed", None)
    if doc.get("models_from"):
        doc["models_from"] = SEED_SUFFIX.sub("", doc["models_from"].rstrip("/"))
    return doc


def discover(root: Path) -> tuple[dict[str, dict[int, dict]], list[str]]:
    """{setting: {seed: results}} of the finished runs under `root`, and the unfinished folders."""
    runs: dict[str, dict[int, dict]] = {}
    unfinished = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        m = FOLDER.match(folder.name)
        if m is None:
            continue
        path = folder / "results.json"
        if not path.is_file():
            if (folder / "folds").is_dir():
                n = len(list((folder / "folds").glob("fold_*.json")))
                unfinished.append(f"`{folder.name}` ({n} fold files, no results.json)")
            continue
        try:
            results = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise SpreadError(
                str(path), "a JSON document", f"invalid JSON ({exc.msg}, line {exc.lineno})"
            ) from None
        missing = [k for k in ("config", "data", "rows", "folds", "wilcoxon") if k not in results]
        if missing:
            raise SpreadError(str(path), "an insight evaluate results.json", f"one without {missing}")
        seed = results["config"].get("train", {}).get("seed")  # --seed; config.seed is the fold seed
        if not isinstance(seed, int):
            raise SpreadError(f"{path}.config.train.seed", "an integer", seed)
        if m.group("seed") is not None and int(m.group("seed")) != seed:
            raise SpreadError(f"{path}.config.train.seed", f"{m.group('seed')} (the folder's name)", seed)
        setting = m.group("setting")
        if seed in runs.setdefault(setting, {}):
            raise SpreadError(
                f"{path}.config.train.seed", f"one run per seed of {setting}", f"seed {seed} twice"
            )
        runs[setting][seed] = results
    return runs, unfinished


def check_comparable(setting: str, by_seed: dict[int, dict]) -> None:
    """The runs of one setting must differ in the seed only."""
    seeds = sorted(by_seed)
    ref = by_seed[seeds[0]]
    for seed in seeds[1:]:
        run = by_seed[seed]
        changes = config_changes(_without_seed(ref["config"]), _without_seed(run["config"]))
        if changes:
            expected = f"the config of seed {seeds[0]} but the seed"
            raise SpreadError(f"{setting}_seed{seed}.config", expected, "; ".join(changes))
        if run.get("data") != ref.get("data"):
            raise SpreadError(f"{setting}_seed{seed}.data", f"the data of seed {seeds[0]}", "other data")
        for a, b in zip(run["folds"], ref["folds"]):
            if a.get("n_test_episodes") != b.get("n_test_episodes"):
                raise SpreadError(f"{setting}_seed{seed}.folds[{a['fold']}]", "the same test folds", "others")
        if len(run["folds"]) != len(ref["folds"]):
            raise SpreadError(f"{setting}_seed{seed}.folds", f"{len(ref['folds'])} folds", len(run["folds"]))


def _per_fold(row: dict, metric: str) -> np.ndarray:
    values = [math.nan if v is None else float(v) for v in row["per_fold"][metric]]
    return np.asarray(values, dtype=np.float64)


def spread(by_seed: dict[int, dict], decode_failed_asks: bool) -> list[dict]:
    """One entry per (method, test labels, metric): per-seed means and the three spreads."""
    seeds = sorted(by_seed)
    views = [rows_under_rule(by_seed[s], decode_failed_asks) for s in seeds]
    if not all(views):
        return []
    out = []
    for key in views[0]:
        for metric, _ in METRICS:
            folds = np.stack([_per_fold(v[key], metric) for v in views])  # (seeds, folds)
            with np.errstate(all="ignore"):
                means = np.nanmean(folds, axis=1)
                out.append(
                    {
                        "method": key[0],
                        "test_labels": key[1],
                        "metric": metric,
                        "seed_means": dict(zip(seeds, means.tolist())),
                        "mean": float(np.mean(means)),
                        "seed_std": float(np.std(means)),
                        "seed_range": float(np.max(means) - np.min(means)),
                        "fold_std": float(np.mean(np.nanstd(folds, axis=1))),
                        "foldwise_seed_std": float(np.nanmean(np.std(folds, axis=0))),
                    }
                )
    return out


def _f(x: float) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{x:.3f}"


def _wilcoxon(results: dict, decode_failed_asks: bool) -> list[dict]:
    if results["config"].get("decode_failed_asks", True) == decode_failed_asks:
        return results["wilcoxon"]
    other = results.get("other_decode_rule") or {}
    return other.get("wilcoxon", []) if other.get("decode_failed_asks") == decode_failed_asks else []


def _seed_p(by_seed: dict[int, dict], method: str, baseline: str, metric: str, asks: bool) -> str:
    ps = []
    for s in sorted(by_seed):
        hit = [
            t
            for t in _wilcoxon(by_seed[s], asks)
            if (t["method"], t["baseline"], t["metric"], t["test_labels"])
            == (method, baseline, metric, "strong")
        ]
        ps.append("n/a" if not hit or hit[0]["p_value"] is None else f"{hit[0]['p_value']:.3f}")
    return " / ".join(ps)


def setting_markdown(setting: str, by_seed: dict[int, dict]) -> str:
    seeds = sorted(by_seed)
    n_folds = len(by_seed[seeds[0]]["folds"])
    cfg = by_seed[seeds[0]]["config"]
    lines = [
        f"## {setting}: seeds {', '.join(map(str, seeds))}",
        "",
        f"{n_folds} folds each (`--splits {cfg.get('splits')}`), up to {cfg['train']['max_epochs']} epochs, "
        f"patience {cfg['train']['patience']}, CP beta {cfg.get('beta')}; data: "
        + ", ".join(f"`{d}`" for d in by_seed[seeds[0]]["data"].get("sources", {}).get("data", []))
        + (
            " tested on " + ", ".join(f"`{d}`" for d in by_seed[seeds[0]]["data"]["sources"]["test"])
            if by_seed[seeds[0]]["data"].get("sources", {}).get("test")
            else ""
        )
        + ".",
        "",
    ]
    if len(seeds) < 2:
        return "\n".join(lines + ["One seed only: no seed spread.", ""])
    seed_cols = " | ".join(f"seed {s}" for s in seeds)
    for asks, rule in RULES:
        entries = [e for e in spread(by_seed, asks) if e["metric"] == "f1"]
        if not entries:
            continue
        lines += [
            f"**F1 per seed, {rule}** (mean over folds)",
            "",
            f"| Method | Test labels | {seed_cols} | mean of seeds | seed std | seed range | fold std "
            "| fold-wise seed std |",
            "|---|---|" + "---|" * (len(seeds) + 5),
        ]
        for e in entries:
            per_seed = " | ".join(_f(e["seed_means"][s]) for s in seeds)
            lines.append(
                f"| {NAMES.get(e['method'], e['method'])} | {e['test_labels']} | {per_seed} "
                f"| {_f(e['mean'])} | {_f(e['seed_std'])} | {_f(e['seed_range'])} | {_f(e['fold_std'])} "
                f"| {_f(e['foldwise_seed_std'])} |"
            )
        lines.append("")
    for asks, rule in RULES:
        entries = spread(by_seed, asks)
        if not entries:
            continue
        cells = {(e["method"], e["test_labels"], e["metric"]): e for e in entries}
        keys = list(dict.fromkeys((e["method"], e["test_labels"]) for e in entries))
        lines += [
            f"**All headline metrics, {rule}**: mean of the seed means, then (seed std / fold std)",
            "",
            "| Method | Test labels | " + " | ".join(t for _, t in METRICS) + " |",
            "|---|---|" + "---|" * len(METRICS),
        ]
        for method, labels in keys:
            row = []
            for metric, _ in METRICS:
                e = cells[(method, labels, metric)]
                row.append(f"{_f(e['mean'])} ({_f(e['seed_std'])} / {_f(e['fold_std'])})")
            lines.append(f"| {NAMES.get(method, method)} | {labels} | " + " | ".join(row) + " |")
        lines.append("")
    for asks, rule in RULES:
        lines += [
            "**Does the verdict depend on the seed?** Paired two-sided Wilcoxon p across folds, strong test "
            f"labels, {rule}, per seed ({' / '.join(map(str, seeds))}); two-sided, so the direction "
            "is in the tables above",
            "",
            "| Model | Baseline | p (F1) | p (accuracy) | p (ROC-AUC) |",
            "|---|---|---|---|---|",
        ]
        ran = {row["method"] for run in by_seed.values() for row in run["rows"]}  # others: no rows
        for method in (m for m in ("insight-strong", "insight-weak") if m in ran):
            for baseline in ("cp-s-entropy", "cp-s-perplexity", "cp-w-entropy", "cp-w-perplexity"):
                ps = [_seed_p(by_seed, method, baseline, m, asks) for m in ("f1", "accuracy", "roc_auc")]
                lines.append(f"| {NAMES[method]} | {NAMES[baseline]} | " + " | ".join(ps) + " |")
        lines.append("")
    return "\n".join(lines)


def markdown(runs: dict[str, dict[int, dict]], unfinished: list[str], command: str) -> str:
    parts = [
        "# Seed spread beside fold spread (full protocol)",
        "",
        f"Generated by `{command}` from the committed `results.json` files; do not edit by hand.",
        "Each run is one `insight evaluate` (folder `<setting>/` for the first seed, `<setting>_seed<N>/`",
        "for the others); the runs of a setting differ in `--seed` (`config.train.seed`) only (checked:",
        "config, data, folds). That seed drives the INSIGHT models' initialisation, batch order and",
        "dropout; the folds do not depend on it, and CP calibration has no random part.",
        "",
        "- **seed mean**: mean over the run's folds; **seed std** / **seed range**: population std /",
        "  max - min of the seed means;",
        "- **fold std**: population std over one seed's folds, averaged over the seeds;",
        "- **fold-wise seed std**: std across seeds of one fold's value (same test episodes), averaged",
        "  over the folds.",
        "",
    ]
    if unfinished:
        parts += ["Not used (unfinished): " + ", ".join(unfinished) + ".", ""]
    for setting in sorted(runs):
        check_comparable(setting, runs[setting])
        parts.append(setting_markdown(setting, runs[setting]))
    return "\n".join(parts).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=Path("docs/results/full"), help="folder of the runs")
    ap.add_argument("--out", type=Path, default=None, help="Markdown file (default: ROOT/seeds.md)")
    args = ap.parse_args(argv)
    try:
        if not args.root.is_dir():
            raise SpreadError("--root", "a folder of insight evaluate runs", str(args.root))
        runs, unfinished = discover(args.root)
        if not runs:
            raise SpreadError("--root", "at least one <setting>/results.json", "none")
        out = args.out or args.root / "seeds.md"
        text = markdown(runs, unfinished, f"python bench/seed_spread.py --root {args.root} --out {out}")
    except SpreadError as exc:
        print(f"seed_spread: {exc}", file=sys.stderr)
        return 2
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
