"""Time one fold of the default 10-fold `insight evaluate` on a paper-sized synthetic FIXTURE.

The paper's in-distribution set has 160 episodes; ours: 160 synthetic episodes of 10-25 steps,
20-60 action tokens per step (a 30 x 8 chunk after trimming), separation 0.5. Runs fold 0 of the
10-fold split with the release's recipe (all six methods, up to 100 epochs, patience 10) on one
torch thread and extrapolates x10 for the full run. Writes bench/results/eval_timing.json.

    python bench/eval_timing.py [--folds-to-run 1]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from insight_core.research.eval_config import EvalConfig
from insight_core.research.evaluate import predict_fold
from insight_core.research.splits import episode_folds
from insight_core.research.synthetic import synthetic_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--folds-to-run", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ds = synthetic_dataset(160, seed=0, steps=(10, 25), tokens=(20, 60), separation=0.5)
    config = EvalConfig()
    folds = episode_folds(len(ds.episodes), config.folds, config.seed)
    runs = []
    for k in range(args.folds_to_run):
        keep = np.setdiff1d(np.arange(len(ds.episodes)), folds[k])
        start = time.perf_counter()
        pred = predict_fold(
            k,
            [ds.episodes[i] for i in keep],
            [ds.episodes[i] for i in folds[k]],
            config,
            ds.contract,
            progress=True,
        )
        runs.append(
            {
                "fold": k,
                "seconds": time.perf_counter() - start,
                "thresholds": pred.thresholds,
                "training": pred.training,
            }
        )
        print(runs[-1])
    per_fold = float(np.mean([r["seconds"] for r in runs]))
    out = {
        "what": "one fold of the default 10-fold insight evaluate (all 6 methods, release recipe)",
        "dataset": {"episodes": len(ds.episodes), "steps": ds.n_steps, "tokens_per_step": "20-60"},
        "threads": args.threads,
        "machine": platform.processor() or platform.machine(),
        "folds_run": runs,
        "seconds_per_fold": per_fold,
        "extrapolated_full_run_seconds": per_fold * config.folds,
    }
    Path("bench/results").mkdir(parents=True, exist_ok=True)
    Path("bench/results/eval_timing.json").write_text(json.dumps(out, indent=1, default=str) + "\n")
    print(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
