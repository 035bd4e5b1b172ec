"""`insight score --model CKPT --features FILE.npz`: offline scoring, one JSON line per step."""

from __future__ import annotations

import argparse
import json

from insight_core.errors import InsightError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("score", help="score steps' features offline with a checkpoint")
    p.add_argument("--model", default=None, help="checkpoint folder (default: the shipped model)")
    p.add_argument(
        "--features",
        required=True,
        help=".npz with one [T, 4] float array per step (trimmed features), in file order (for a "
        "model with --context previous: one episode's steps, in order)",
    )
    p.set_defaults(func=_score)


def _score(args: argparse.Namespace) -> int:
    from insight_cli.npz_input import read_feature_steps
    from insight_core.default_model import default_model_path
    from insight_core.scoring import Scorer

    model = args.model or default_model_path()
    if model is None:
        raise InsightError("--model", "a checkpoint folder (this install ships no default model)", "nothing")
    scorer = Scorer.from_checkpoint(model)
    steps = read_feature_steps(args.features)
    scores = scorer.score([arr for _, arr in steps])
    for i, (key, _) in enumerate(steps):
        print(
            json.dumps(
                {
                    "step": i,
                    "key": key,
                    "logit": float(scores.logits[i]),
                    "probability": float(scores.probabilities[i]),
                    "help": bool(scores.help[i]),
                    "threshold": scorer.meta.threshold.value,
                    "threshold_applies_to": scorer.meta.threshold.applies_to,
                    "model_version": scorer.version,
                }
            )
        )
    return 0
