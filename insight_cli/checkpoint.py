"""`insight checkpoint import-official | info`."""

from __future__ import annotations

import argparse
import json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("checkpoint", help="import and inspect model checkpoints")
    cmds = p.add_subparsers(dest="checkpoint_command", required=True, metavar="ACTION")

    imp = cmds.add_parser("import-official", help="convert an official INSIGHT release .pt state dict")
    imp.add_argument("src", help="the official .pt file (read with torch.load(weights_only=True))")
    imp.add_argument("--kind", required=True, choices=["strong", "weak"], help="which model it holds")
    imp.add_argument("--out", required=True, help="checkpoint folder to write")
    imp.add_argument("--heads", type=int, default=4, help="attention heads (not visible in the weights)")
    imp.set_defaults(func=_import_official)

    info = cmds.add_parser("info", help="print a checkpoint's metadata as JSON")
    info.add_argument("path", help="checkpoint folder")
    info.set_defaults(func=_info)


def _import_official(args: argparse.Namespace) -> int:
    from insight_core.official import import_official

    out = import_official(args.src, args.kind, args.out, n_heads=args.heads)
    print(f"wrote {out}")
    return 0


def _info(args: argparse.Namespace) -> int:
    from insight_core.checkpoint import load_checkpoint, read_meta
    from insight_core.config_io import to_dict
    from insight_core.models import count_parameters

    model, meta = load_checkpoint(args.path)  # validates the weights too
    _, sha = read_meta(args.path)
    doc = {**to_dict(meta), "weights_sha256": sha, "parameters": count_parameters(model)}
    print(json.dumps(doc, indent=2))
    return 0
