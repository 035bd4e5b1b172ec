"""`insight features --logits FILE.npz --out OUT.npz`: features from dumped full-vocabulary logits."""

from __future__ import annotations

import argparse

from insight_core.contract import DEFAULT_CONTRACT
from insight_core.errors import InsightError


def add_contract_args(p: argparse.ArgumentParser) -> None:
    """Options for the feature contract's fields (defaults: the official release's)."""
    c = DEFAULT_CONTRACT
    p.add_argument("--head-trim", type=int, default=c.head_trim, help="tokens dropped at the start of a step")
    p.add_argument("--tail-trim", type=int, default=c.tail_trim, help="tokens dropped at the end of a step")
    p.add_argument("--top-k", type=int, default=c.top_k, help="logits forming the Dirichlet evidence")
    p.add_argument("--evidence-floor", type=float, default=c.evidence_floor, help="alpha = relu(z) + floor")
    p.add_argument("--max-tokens", type=int, default=c.max_tokens, help="most tokens per step after trimming")
    p.add_argument(
        "--entropy-vocab",
        choices=["full", "top_k"],
        default=c.entropy_vocab,
        help="entropy over the full vocabulary or the renormalised top-K",
    )


def contract_from_args(args: argparse.Namespace):
    return DEFAULT_CONTRACT.replace(
        head_trim=args.head_trim,
        tail_trim=args.tail_trim,
        top_k=args.top_k,
        evidence_floor=args.evidence_floor,
        max_tokens=args.max_tokens,
        entropy_vocab=args.entropy_vocab,
    )


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("features", help="turn dumped full-vocabulary logits into INSIGHT features")
    p.add_argument("--logits", required=True, help=".npz with `logits` [T, V] and optionally `chosen` [T]")
    p.add_argument("--out", required=True, help=".npz to write with `features` [T', 4] (after trimming)")
    add_contract_args(p)
    p.set_defaults(func=_features)


def _features(args: argparse.Namespace) -> int:
    import numpy as np

    from insight_cli.npz_input import check_out_path, read_npz
    from insight_core.features import features_from_logits

    contract = contract_from_args(args)
    check_out_path(args.out)
    arrays = read_npz(args.logits, "--logits")
    if "logits" not in arrays:
        raise InsightError("--logits", "an .npz holding `logits` [T, V]", f"keys {list(arrays)}")
    logits, chosen = arrays["logits"], arrays.get("chosen")
    feats = features_from_logits(logits, contract, chosen)
    np.savez(args.out, features=feats.values)
    print(
        f"wrote {args.out}: features {feats.values.shape} "
        f"[{', '.join(contract.feature_names)}] (trim {contract.head_trim}/{contract.tail_trim})"
    )
    return 0
