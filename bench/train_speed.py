"""Training speed: the project's `train_model` beside a reimplementation of the official release's
loop (REFERENCE.md section 1), on the same folds, same thread count, same machine, one run.

The baseline is the release's loop as documented: a plain `torch.utils.data.DataLoader` over the
steps (strong, batch 16, shuffled, each batch padded to its longest step) or over the epoch's
augmented episode bags (weak, batch 4, padded to (B, S, T)), Adam lr 1e-4, `BCEWithLogitsLoss`,
gradient clip 1.0, seed 1337, the model's own forward; validation loss is the mean of the
validation batches' losses (batch 16 steps / 4 episodes). Both run exactly `--epochs` epochs (no
early stop) on the same training and validation episodes; runs are interleaved (baseline first
on even folds, project first on odd ones) because the machine is shared. Seconds per epoch are
each run's wall time, set-up included, divided by its epochs.

`--jobs` part: `run_folds` over the same folds with jobs 1 and then jobs N (whole evaluation:
both INSIGHT models and the four CP baselines per fold), wall time of each.

    python bench/train_speed.py --data runs/bench-mw/datasets/in_distribution [--folds-to-run 3]
        [--epochs 5] [--threads 1] [--jobs 2] [--bf16]

Writes bench/results/train_speed.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn.utils.rnn import pad_sequence
from torch.utils.data import DataLoader

from insight_core.models import build_model
from insight_core.research.batches import augmented_bags, pad_bags
from insight_core.research.datasets import read_datasets
from insight_core.research.eval_config import EvalConfig
from insight_core.research.evaluate import run_folds
from insight_core.research.metrics import confusion, from_confusion
from insight_core.research.splits import episode_folds, stratified_split
from insight_core.research.synthetic import synthetic_dataset
from insight_core.research.train import step_logits, train_model
from insight_core.research.train_config import TrainConfig
from insight_core.runtime import cpu_model, has_bf16


def _collate_steps(items):
    feats = [f for f, _ in items]
    lengths = torch.tensor([f.shape[0] for f in feats])
    x = pad_sequence(feats, batch_first=True)  # (B, T, 4)
    mask = torch.arange(x.shape[1])[None, :] < lengths[:, None]
    return x, mask, torch.tensor([y for _, y in items], dtype=torch.float32)


def release_loop(train_eps, val_eps, cfg: TrainConfig, epochs: int) -> dict:
    """The official loop (see the module docstring); returns seconds and per-epoch losses."""
    start, cpu = time.perf_counter(), time.process_time()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = build_model(cfg.model).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    bce = torch.nn.BCEWithLogitsLoss()
    gen = torch.Generator().manual_seed(cfg.seed)
    if cfg.supervision == "strong":

        def steps(eps):
            return [
                (torch.from_numpy(s.features), float(s.label))
                for ep in eps
                for s in ep.steps
                if s.label in (0, 1)
            ]

        train_items, val_items = steps(train_eps), steps(val_eps)
        val_loader = DataLoader(
            val_items, batch_size=cfg.batch_steps, shuffle=False, collate_fn=_collate_steps
        )
    else:
        train_known = [ep for ep in train_eps if ep.outcome in (0, 1)]
        val_bags = [(ep, np.arange(len(ep.steps))) for ep in val_eps if ep.outcome in (0, 1)]
        val_loader = DataLoader(val_bags, batch_size=cfg.batch_episodes, shuffle=False, collate_fn=pad_bags)
    history = []
    for _ in range(epochs):
        model.train()
        if cfg.supervision == "strong":
            loader = DataLoader(
                train_items,
                batch_size=cfg.batch_steps,
                shuffle=True,
                collate_fn=_collate_steps,
                generator=gen,
            )
        else:
            bags = augmented_bags(train_known, cfg.augment, rng)
            loader = DataLoader(
                bags, batch_size=cfg.batch_episodes, shuffle=True, collate_fn=pad_bags, generator=gen
            )
        total = 0.0
        for batch in loader:
            *inputs, y = batch
            out = model(*inputs)
            out = out[0] if isinstance(out, tuple) else out
            loss = bce(out, y)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
            opt.step()
            total += loss.item()
        model.eval()
        val = []
        with torch.no_grad():
            for *inputs, y in val_loader:
                out = model(*inputs)
                val.append(bce(out[0] if isinstance(out, tuple) else out, y).item())
        history.append({"loss": total / max(len(loader), 1), "val_loss": float(np.mean(val))})
    return {
        "seconds": time.perf_counter() - start,
        "cpu_seconds": time.process_time() - cpu,
        "history": history,
        "model": model.eval(),
    }


def project_loop(train_eps, val_eps, cfg: TrainConfig, epochs: int) -> dict:
    start, cpu = time.perf_counter(), time.process_time()
    cfg = dataclasses.replace(cfg, max_epochs=epochs, patience=epochs)
    result = train_model(train_eps, cfg, val_episodes=val_eps, progress=False)
    return {
        "seconds": time.perf_counter() - start,
        "cpu_seconds": time.process_time() - cpu,
        "history": [dict(h) for h in result.history],
        "model": result.model,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", action="append", help="dataset folder(s); default: a synthetic fixture")
    ap.add_argument("--folds", type=int, default=10)
    ap.add_argument("--folds-to-run", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--jobs-folds", type=int, default=2, help="folds for the --jobs comparison (0: skip)")
    ap.add_argument("--bf16", action="store_true", help="also time the project's bf16-autocast path")
    ap.add_argument("--out", default="bench/results/train_speed.json")
    args = ap.parse_args()
    load_at_start = os.getloadavg()
    torch.set_num_threads(args.threads)
    if args.data:
        ds, source = read_datasets(args.data), args.data
    else:
        ds = synthetic_dataset(160, seed=3, steps=(6, 14), tokens=(3, 12), separation=0.5)
        source = "synthetic fixture: 160 episodes, 6-14 steps, 3-12 tokens"
    lengths = np.array([s.n_tokens for ep in ds.episodes for s in ep.steps])
    folds = episode_folds(len(ds.episodes), args.folds, 1337)
    # (name, loop, precision, seed); the second seed measures seed noise for the bf16 comparison
    variants = [("release", release_loop, "fp32", 1337), ("project", project_loop, "fp32", 1337)]
    if args.bf16:
        variants += [
            ("project-bf16", project_loop, "bf16", 1337),
            ("project-seed1338", project_loop, "fp32", 1338),
        ]
    runs = []
    for k in range(args.folds_to_run):
        keep = np.setdiff1d(np.arange(len(ds.episodes)), folds[k])
        eps = [ds.episodes[i] for i in keep]
        tr, va = stratified_split(np.array([ep.outcome for ep in eps]), 0.12, 1337)
        train_eps, val_eps = [eps[i] for i in tr], [eps[i] for i in va]
        test_eps = [ds.episodes[i] for i in folds[k]]
        test_feats = [s.features for ep in test_eps for s in ep.steps if s.label in (0, 1)]
        test_y = np.array([s.label for ep in test_eps for s in ep.steps if s.label in (0, 1)])
        for supervision in ("strong", "weak"):
            order = variants if k % 2 == 0 else variants[::-1]
            row = {"fold": k, "supervision": supervision}
            for name, loop, precision, seed in order:
                cfg = TrainConfig(supervision=supervision, precision=precision, seed=seed)
                r = loop(train_eps, val_eps, cfg, args.epochs)
                pred = step_logits(r["model"], test_feats) >= 0.0
                row[name] = {
                    "seconds": r["seconds"],
                    "seconds_per_epoch": r["seconds"] / args.epochs,
                    "cpu_seconds_per_epoch": r["cpu_seconds"] / args.epochs,
                    "final_val_loss": r["history"][-1]["val_loss"],
                    "test_f1_strong_labels": from_confusion(confusion(test_y, pred))["f1"],
                }
            for name, *_ in variants[1:]:
                for unit in ("seconds_per_epoch", "cpu_seconds_per_epoch"):
                    row[f"speedup_{name}_{unit}"] = row["release"][unit] / row[name][unit]
            print(json.dumps(row))
            runs.append(row)
    summary = {}
    for supervision in ("strong", "weak"):
        rows = [r for r in runs if r["supervision"] == supervision]
        units = ("seconds_per_epoch", "cpu_seconds_per_epoch")
        summary[supervision] = {
            f"{name}_{unit}_median": float(np.median([r[name][unit] for r in rows]))
            for name, *_ in variants
            for unit in units
        } | {
            f"speedup_{name}_{unit}_median": float(np.median([r[f"speedup_{name}_{unit}"] for r in rows]))
            for name, *_ in variants[1:]
            for unit in units
        }
        for a, b in (("project", "release"), ("project-bf16", "project"), ("project-seed1338", "project")):
            if b in rows[0] and a in rows[0]:
                diffs = [abs(r[a]["test_f1_strong_labels"] - r[b]["test_f1_strong_labels"]) for r in rows]
                summary[supervision][f"mean_abs_delta_test_f1_{a}_vs_{b}"] = float(np.mean(diffs))
    jobs = None
    if args.jobs_folds:
        cfg = EvalConfig(folds=args.folds, train=TrainConfig(max_epochs=args.epochs, patience=args.epochs))
        jobs = {"folds": args.jobs_folds, "epochs": args.epochs}
        for n_jobs in (1, args.jobs):
            start = time.perf_counter()
            run_folds(ds, cfg, progress=False, jobs=n_jobs, only_folds=range(args.jobs_folds))
            jobs[f"seconds_jobs_{n_jobs}"] = time.perf_counter() - start
        jobs["speedup"] = jobs["seconds_jobs_1"] / jobs[f"seconds_jobs_{args.jobs}"]
        print(json.dumps(jobs))
    out = {
        "what": "seconds per epoch: the release's DataLoader loop vs "
        "insight_core.research.train.train_model, same folds / thread count / machine, "
        "interleaved in one run",
        "data": {
            "source": source,
            "episodes": len(ds.episodes),
            "steps": int(lengths.size),
            "tokens_per_step": {
                "median": float(np.median(lengths)),
                "p90": float(np.percentile(lengths, 90)),
                "max": int(lengths.max()),
            },
        },
        "epochs": args.epochs,
        "threads": args.threads,
        "summary": summary,
        "jobs": jobs,
        "runs": runs,
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "torch": torch.__version__,
            "cpu": cpu_model(),
            "native_bf16": has_bf16(),
            "load_average_at_start": load_at_start,
            "load_average_at_end": os.getloadavg(),
        },
        "note": "compare within this file only: runs are interleaved, and the load averages say how "
        "shared the machine was",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
