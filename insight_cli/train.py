"""`insight train --supervision strong|weak --data DS --out CKPT`: train one help trigger."""

from __future__ import annotations

import argparse

from insight_core.context import CONTEXTS
from insight_core.model_config import ModelConfig
from insight_core.research.train_config import TrainConfig


def add_train_args(p: argparse.ArgumentParser) -> None:
    """Options mirroring TrainConfig and the model's size (defaults: the release's recipe)."""
    c, m = TrainConfig(), ModelConfig()
    p.add_argument("--lr", type=float, default=c.lr, help="Adam learning rate")
    p.add_argument("--batch-steps", type=int, default=c.batch_steps, help="steps per batch (strong)")
    p.add_argument("--batch-episodes", type=int, default=c.batch_episodes, help="bags per batch (weak)")
    p.add_argument("--epochs", type=int, default=c.max_epochs, help="most epochs")
    p.add_argument("--patience", type=int, default=c.patience, help="early-stopping patience (epochs)")
    p.add_argument("--clip", type=float, default=c.clip, help="gradient-norm clip")
    p.add_argument("--seed", type=int, default=c.seed, help="seed of everything random")
    p.add_argument(
        "--val-fraction",
        type=float,
        default=c.val_fraction,
        help="validation share of episodes, stratified by outcome (0: none)",
    )
    p.add_argument(
        "--threshold",
        choices=["fixed", "best_f1"],
        default=c.threshold,
        help="probability --threshold-value, or the best validation F1",
    )
    p.add_argument("--threshold-value", type=float, default=c.threshold_value, help="fixed probability")
    p.add_argument("--augment", type=int, default=c.augment, help="extra bags per episode and epoch (weak)")
    p.add_argument(
        "--class-weight",
        choices=["none", "balanced"],
        default=c.class_weight,
        help="none (the release's BCE), or balanced: help examples weigh n_negative / n_positive",
    )
    p.add_argument(
        "--precision",
        choices=["fp32", "bf16"],
        default=c.precision,
        help="training forward pass: fp32, or bf16 autocast (faster only with native bf16, AMX or "
        "AVX512-BF16; emulated and about 10x slower elsewhere)",
    )
    p.add_argument("--layers", type=int, default=m.n_layers, help="encoder layers")
    p.add_argument("--d-ff", type=int, default=m.d_ff, help="feed-forward width of the encoder")
    p.add_argument(
        "--pooling",
        choices=["lse", "max", "noisy_or"],
        default=m.pooling,
        help="weak model's episode pooling",
    )
    p.add_argument("--lse-lambda", type=float, default=m.lse_lambda, help="log-sum-exp temperature")
    p.add_argument(
        "--context",
        choices=list(CONTEXTS),
        default=m.context,
        help="none (the paper's), or previous: also read the earlier steps' mean features "
        "(beyond the paper)",
    )
    # One thread by default: on a busy 2-core machine two torch threads ran 20x slower.
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")


def train_config_from_args(args: argparse.Namespace, supervision: str) -> TrainConfig:
    model = ModelConfig(
        kind=supervision,
        n_layers=args.layers,
        d_ff=args.d_ff,
        pooling=args.pooling,
        lse_lambda=args.lse_lambda,
        context=args.context,
    )
    return TrainConfig(
        supervision=supervision,
        lr=args.lr,
        batch_steps=args.batch_steps,
        batch_episodes=args.batch_episodes,
        max_epochs=args.epochs,
        patience=args.patience,
        clip=args.clip,
        seed=args.seed,
        val_fraction=args.val_fraction,
        threshold=args.threshold,
        threshold_value=args.threshold_value,
        augment=args.augment,
        class_weight=args.class_weight,
        precision=args.precision,
        model=model,
    )


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a strong (step labels) or weak (episode outcomes) trigger")
    p.add_argument("--supervision", choices=["strong", "weak"], required=True)
    p.add_argument("--data", action="append", required=True, help="dataset folder (repeat to merge)")
    p.add_argument("--out", required=True, help="checkpoint folder to write")
    add_train_args(p)
    p.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    import json

    import torch

    from insight_core.checkpoint import CheckpointMeta, Provenance, save_checkpoint
    from insight_core.research.datasets import read_datasets
    from insight_core.research.train import train_model

    torch.set_num_threads(args.threads)
    config = train_config_from_args(args, args.supervision)
    ds = read_datasets(args.data)
    result = train_model(list(ds.episodes), config, desc=f"train {args.supervision}")
    meta = CheckpointMeta(
        config.model,
        ds.contract,
        result.threshold,
        Provenance(source="train", data=",".join(args.data), seed=config.seed,
                   token_range=result.token_range),
    )
    save_checkpoint(args.out, result.model, meta)
    last = result.history[result.best_epoch - 1] if result.history else {}
    print(
        json.dumps(
            {
                "checkpoint": args.out,
                "epochs": len(result.history),
                "best_epoch": result.best_epoch,
                "threshold": result.threshold.value,
                **{k: v for k, v in last.items() if k != "epoch"},
            }
        )
    )
    return 0
