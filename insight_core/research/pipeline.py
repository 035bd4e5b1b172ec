"""`evaluate`: run the protocol and write every artifact into one folder.

OUT/results.json  config, datasets, `rows` (method x test labels: per_fold, mean, std, pooled),
                  `wilcoxon`, `realtime` under the config's decode-failure rule, the same three
                  under the other rule in `other_decode_rule`, per fold the thresholds,
                  seconds and a digest of the test episode ids, the timeline episode, wall time
                  and jobs; `baselines` (the trivial baselines run beside the methods, and those
                  skipped) and `threshold_free` (ROC/PR-AUC overall and within task, the matched
                  operating point, detection lead, their Wilcoxon tests and ROC curves:
                  `insight_core.research.baseline_runs`); older runs lack the last two
OUT/folds/        each fold's predictions as it finishes (a rerun resumes from them;
                  `insight_core.research.fold_store`)
OUT/tables.md     Markdown tables (help detection per test labels, real-time, Wilcoxon)
OUT/tables.tex    the same as LaTeX (booktabs)
OUT/boxplot_test_strong.png, OUT/boxplot_test_weak.png, OUT/timeline.png, OUT/roc.png (with
                  `threshold_free`)
OUT/models/fold_<k>/<method>/  checkpoints, with EvalConfig.save_models
`write_reports` regenerates the tables and figures from results.json alone.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from insight_core.config_io import to_dict
from insight_core.research import baseline_runs, evalstats, plots, report
from insight_core.research.eval_config import EvalConfig
from insight_core.research.evaluate import fold_plan, run_folds
from insight_core.research.fold_store import episode_ids_digest
from insight_core.research.records import RolloutDataset, summarize


def evaluate(
    data: RolloutDataset,
    config: EvalConfig,
    out: str | Path,
    *,
    test: RolloutDataset | None = None,
    timeline_episode: str | None = None,
    sources: dict[str, list[str]] | None = None,
    progress: bool = True,
    jobs: int = 1,
) -> dict:
    """Run all folds (resuming finished ones), then write results.json, the tables and the
    figures to `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    folds = run_folds(data, config, test, out, progress, jobs=jobs)
    return write_results(folds, data, config, out, test=test, timeline_episode=timeline_episode,
                         sources=sources, jobs=jobs, start=start)


def write_results(
    folds: list,
    data: RolloutDataset,
    config: EvalConfig,
    out: Path,
    *,
    test: RolloutDataset | None = None,
    timeline_episode: str | None = None,
    sources: dict[str, list[str]] | None = None,
    jobs: int = 1,
    start: float | None = None,
) -> dict:
    """results.json, the tables and the figures of a run's fold predictions (every fold of
    `fold_plan`, in order): the trivial baselines are fitted on each fold's training episodes and
    added beside the methods first."""
    start = time.perf_counter() if start is None else start
    rule = config.decode_failed_asks
    train_sets = [[data.episodes[i] for i in p["train"]] for p in fold_plan(data, config, test)]
    folds, added, skipped = baseline_runs.add_baselines(folds, train_sets, config.baselines)
    methods = (*config.methods, *added)

    def view(asks: bool) -> dict:
        rows = evalstats.metric_rows(folds, methods, asks)
        return {
            "rows": rows,
            "realtime": evalstats.realtime_rows(folds, methods, asks),
            "wilcoxon": evalstats.wilcoxon_tests(rows),
        }

    results = {
        "config": to_dict(config),
        "data": {
            "sources": sources or {},
            "train": summarize(data),
            "test": summarize(test) if test is not None else None,
            "mode": "transfer" if test is not None else "cross-validation",
        },
        **view(rule),
        "other_decode_rule": {"decode_failed_asks": not rule, **view(not rule)},
        "folds": [
            {
                "fold": f.fold,
                "n_test_episodes": len(f.test),
                "test_episodes_sha256": episode_ids_digest([ep.episode_id for ep in f.test]),
                "seconds": f.seconds,
                "thresholds": f.thresholds,
                "training": f.training,
            }
            for f in folds
        ],
        "baselines": {
            "methods": added,
            "skipped": skipped,
            "threshold": "best_f1 on the fold's training episodes (baselines.BaselineConfig)",
        },
        "threshold_free": _threshold_free(folds, methods, rule),
        "timeline": evalstats.timeline(folds, timeline_episode, rule),
        # this invocation's wall time (folds loaded from OUT/folds cost nothing here)
        "seconds": time.perf_counter() - start,
        "jobs": jobs,
    }
    results = evalstats.jsonable(results)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    write_reports(results, out)
    return results


def _threshold_free(folds, methods, rule: bool) -> dict:
    rows = baseline_runs.threshold_free(folds, methods, rule)
    return {
        "max_success_ask": baseline_runs.MAX_SUCCESS_ASK,
        "rows": rows,
        "wilcoxon": baseline_runs.ranking_wilcoxon(rows),
        "roc": {m: baseline_runs.roc_curve_points(folds, m) for m in methods},
    }


def write_reports(results: dict, out: Path) -> list[Path]:
    """Tables and figures of a results document; returns the files written."""
    written = [out / "tables.md", out / "tables.tex"]
    written[0].write_text(report.tables(results, latex=False))
    written[1].write_text(report.tables(results, latex=True))
    written += plots.box_plots(results, out)
    if results.get("threshold_free"):
        path = plots.roc_figure(results, out / "roc.png")
        if path is not None:
            written.append(path)
    if results.get("timeline"):
        written.append(plots.timeline(results["timeline"], out / "timeline.png"))
    return written
