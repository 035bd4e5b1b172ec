"""The trivial baselines and the threshold-free metrics beside an earlier run's fold predictions.

`insight evaluate` adds the baselines to every run it makes, and a rerun of a committed command
loads its fold files. Fold files written before they recorded their config (the default build's
`full/` runs) carry a fingerprint today's config cannot match, so a rerun would train again. This
script reads such a run instead: its `results.json` config and its fold files (restored from the
history into RUN/folds), checks that each fold's test episodes are the data's, fits only the
baselines on each fold's training episodes, writes OUT as `insight evaluate` would
(`insight_core.research.pipeline.write_results`), and then checks that every INSIGHT and CP row
(both decode rules) equals RUN/results.json's: exit 1 if any differs, so numbers from other data
or other folds are never written as the run's.

    python bench/baselines_on_folds.py --run /tmp/full/shift --data runs/bench-mw/datasets/in_distribution \
        --test runs/bench-mw/datasets/shift --out docs/results/baselines/shift
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from insight_core.config_io import from_dict
from insight_core.model_config import ModelConfig
from insight_core.research.datasets import read_datasets
from insight_core.research.eval_config import EvalConfig
from insight_core.research.evaluate import fold_plan
from insight_core.research.fold_store import FOLDS_DIR, read_fold
from insight_core.research.pipeline import write_results
from insight_core.research.train_config import TrainConfig


def run_config(doc: dict) -> EvalConfig:
    """The EvalConfig a results document records (nested recipe and model included)."""
    train = dict(doc["train"])
    model = from_dict(ModelConfig, train.pop("model"), "config.train.model")
    recipe = dataclasses.replace(from_dict(TrainConfig, train, "config.train"), model=model)
    top = from_dict(EvalConfig, {k: v for k, v in doc.items() if k != "train"}, "config")
    return dataclasses.replace(top, train=recipe)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="a committed run folder with its fold files restored")
    p.add_argument("--data", action="append", required=True, help="the run's --data (repeat to merge)")
    p.add_argument("--test", action="append", help="the run's --test")
    p.add_argument("--out", required=True, help="output folder (results.json, tables, figures)")
    args = p.parse_args()
    run = Path(args.run)
    old = json.loads((run / "results.json").read_text())
    config = run_config(old["config"])
    data = read_datasets(args.data)
    test = read_datasets(args.test) if args.test else None
    plan = fold_plan(data, config, test)
    folds = []
    for k, fold in enumerate(plan):
        eps = list(test.episodes) if test is not None else [data.episodes[i] for i in fold["test"]]
        meta = json.loads((run / FOLDS_DIR / f"fold_{k}.json").read_text())
        # the fold's own fingerprint: read_fold then checks its test episode ids and step counts
        folds.append(read_fold(run / FOLDS_DIR, k, eps, meta["fingerprint"], {}))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sources = {"data": args.data, "test": args.test or []}
    new = write_results(folds, data, config, out, test=test, sources=sources, jobs=1)
    bad = []
    for view in ("rows", "realtime"):
        for before, after in ((old[view], new[view]), (old["other_decode_rule"][view],
                                                       new["other_decode_rule"][view])):
            by = {(r["method"], r.get("test_labels")): r for r in after}
            bad += [f"{view} {r['method']} {r.get('test_labels')}" for r in before
                    if by.get((r["method"], r.get("test_labels"))) != r]
    if bad:
        print("differs from the committed run:", "; ".join(bad), file=sys.stderr)
        return 1
    print(f"wrote {out}: the committed run's rows reproduced, baselines {new['baselines']['methods']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
