"""`insight promote --candidate CKPT --baseline CKPT --data DS [--apply ADDRESS --install-to DIR]`.

Scores both checkpoints on the held-out recorded episodes of DS (`insight_core.research.promote`), prints
the comparison and exits 1 when the candidate is worse beyond `--tolerance` (2 on bad input).
With `--apply`, a promoted candidate is copied into the folder the sidecar serves (its `--model`,
given as `--install-to`; the previous files are kept in `<DIR>.previous/`) and the sidecar at
ADDRESS is asked to ReloadModel; the command checks that it now serves the candidate's version.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from insight_core.errors import InsightError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("promote", help="compare a candidate checkpoint with the baseline on recorded "
                                       "episodes; install it if no worse")
    p.add_argument("--candidate", required=True, help="checkpoint folder to promote")
    p.add_argument("--baseline", required=True, help="checkpoint folder serving now")
    p.add_argument("--data", required=True, help="held-out recorded dataset (not used in training)")
    p.add_argument("--tolerance", type=float, default=0.02,
                   help="refuse when F1 drops or the false-ask rate rises by more than this (default 0.02)")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.add_argument("--apply", metavar="ADDRESS", help="on success: install and ReloadModel on this sidecar")
    p.add_argument("--install-to", metavar="DIR", help="the sidecar's --model folder (with --apply)")
    p.add_argument("--admin-token", default=None,
                   help="credential for AdminService, sent as 'authorization: Bearer TOKEN'")
    p.add_argument("--deadline", type=float, default=30.0, help="ReloadModel deadline, seconds")
    p.set_defaults(func=_promote)


def _promote(args: argparse.Namespace) -> int:
    import numpy as np

    from insight_core.research.datasets import read_dataset
    from insight_core.research.promote import evaluate_checkpoint, gate
    from insight_core.scoring import Scorer

    if not 0 <= args.tolerance < 1:
        raise InsightError("--tolerance", "a number in [0, 1)", args.tolerance)
    if bool(args.apply) != bool(args.install_to):
        raise InsightError("--apply/--install-to", "both or neither", (args.apply, args.install_to))
    ds = read_dataset(args.data)
    candidate, baseline = Scorer.from_checkpoint(args.candidate), Scorer.from_checkpoint(args.baseline)
    c, b = evaluate_checkpoint(candidate, ds), evaluate_checkpoint(baseline, ds)

    verdict = gate(c, b, np.concatenate([ep.labels for ep in ds.episodes]), args.tolerance)
    report = {"candidate": {"version": candidate.version, **c},
              "baseline": {"version": baseline.version, **b},
              "episodes": len(ds.episodes), "steps": ds.n_steps, "level": verdict.level,
              "tolerance": args.tolerance, "promote": verdict.promote, "reasons": list(verdict.reasons)}
    if args.json:
        print(json.dumps(_nulls(report)))  # strict JSON: an undefined figure is null, not NaN
    else:
        _print_table(report)
    if not verdict.promote:
        return 1
    if args.apply:
        served = apply(Path(args.candidate), Path(args.install_to), args.apply, args.admin_token,
                       args.deadline)
        if served != candidate.version:
            print(f"sidecar at {args.apply} serves {served}, expected {candidate.version}")
            return 1
        print(f"installed {args.candidate} into {args.install_to}; {args.apply} now serves {served}")
    return 0


def _print_table(r: dict) -> None:
    print(f"{r['episodes']} held-out episodes, {r['steps']} steps; gate on {r['level']} level, "
          f"tolerance {r['tolerance']}")
    print(f"candidate {r['candidate']['version']}, baseline {r['baseline']['version']}")
    print(f"{'':28}{'candidate':>14}{'baseline':>14}")
    for level in ("step", "episode"):
        keys = ["n", "f1", "precision", "recall", "false_ask_rate"] + (["ttfh"] if level == "episode" else [])
        for k in keys:
            cv, bv = r["candidate"][level][k], r["baseline"][level][k]
            print(f"{level + ' ' + k:28}{cv:>14.4g}{bv:>14.4g}")
    print("PROMOTE" if r["promote"] else "REFUSE: " + "; ".join(r["reasons"]))


def apply(candidate: Path, target: Path, address: str, token: str | None, deadline_s: float) -> str:
    """Copy the candidate's files into `target` (old ones to `<target>.previous/`), ReloadModel;
    returns the version the sidecar serves afterwards."""
    import grpc

    from insight_client.proto.insight.v1 import help_pb2 as pb
    from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc

    if not target.is_dir():
        raise InsightError("--install-to", "the sidecar's existing --model folder", str(target))
    backup = target.with_name(target.name + ".previous")
    shutil.rmtree(backup, ignore_errors=True)
    shutil.copytree(target, backup)
    files = sorted(p for p in candidate.iterdir() if p.is_file())
    # Weights before the metadata that names their hash: a reload in between refuses the pair.
    for src in sorted(files, key=lambda p: p.suffix == ".json"):
        tmp = target / f".{src.name}.incoming"
        shutil.copyfile(src, tmp)
        tmp.replace(target / src.name)
    metadata = [("authorization", f"Bearer {token}")] if token else None
    with grpc.insecure_channel(address) as channel:
        reply = pb_grpc.AdminServiceStub(channel).ReloadModel(pb.ReloadModelRequest(), timeout=deadline_s,
                                                              metadata=metadata)
    if not reply.reloaded:
        raise InsightError("ReloadModel", "the candidate to load", f"refused: {reply.error}")
    return reply.model_version


def _nulls(value):
    """`value` with every NaN float replaced by None (e.g. a false-ask rate without successes)."""
    if isinstance(value, dict):
        return {k: _nulls(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_nulls(v) for v in value]
    return None if isinstance(value, float) and value != value else value
