"""`insight evaluate --data DS [--test DS2] [--folds N] --out DIR` and `insight report DIR`.

`insight evaluate` resumes: rerun the same command and finished folds (OUT/folds) are reused.
"""

from __future__ import annotations

import argparse

from insight_cli.train import add_train_args, train_config_from_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    from insight_core.research.eval_config import BASELINES, METHODS, SPLITS, EvalConfig, default_jobs

    c = EvalConfig()
    p = sub.add_parser("evaluate", help="the paper's protocol: k folds, INSIGHT vs CP, tables and figures")
    p.add_argument(
        "--data",
        action="append",
        required=True,
        help="dataset folder; repeat to merge (the large in-distribution setting)",
    )
    p.add_argument(
        "--test",
        action="append",
        help="test dataset(s): train on folds of --data, test on all of these (shift/transfer)",
    )
    p.add_argument("--out", required=True, help="folder for results.json, tables and figures")
    p.add_argument("--folds", type=int, default=c.folds, help="folds over episodes")
    p.add_argument("--fold-seed", type=int, default=c.seed, help="seed of the fold shuffle (project splits)")
    p.add_argument(
        "--splits",
        choices=list(SPLITS),
        default=c.splits,
        help="project folds, or the official release's exactly (scikit-learn KFold seed 42, "
        "StratifiedShuffleSplit seed 42 + fold)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=default_jobs(),
        help="folds trained in parallel worker processes (default: this machine's cores)",
    )
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS), help="methods to run")
    p.add_argument(
        "--baselines",
        nargs="+",
        choices=[*BASELINES, "none"],
        default=list(BASELINES),
        help="trivial baselines fitted on each fold's training episodes beside the methods (default: all; "
        "none: no baseline)",
    )
    p.add_argument("--beta", type=float, default=c.beta, help="CP missed-help level")
    p.add_argument(
        "--cp-rule",
        choices=["valid", "release"],
        default=c.cp_rule,
        help="CP missed-help rule: finite-sample valid (floor) or the release's (ceil)",
    )
    p.add_argument(
        "--cp-control", choices=["missed_help", "false_ask"], default=c.cp_control, help="what CP controls"
    )
    p.add_argument("--alpha", type=float, default=c.alpha, help="CP false-ask level")
    p.add_argument(
        "--ignore-decode-failures", action="store_true", help="do not count decode failures as help requests"
    )
    p.add_argument("--save-models", action="store_true", help="write each fold's checkpoints")
    p.add_argument(
        "--models-from",
        help="a --save-models run folder: score its fold models instead of training (same data, "
        "splits and recipe; the threshold is chosen anew)",
    )
    p.add_argument(
        "--ensemble",
        action="store_true",
        help="with --models-from and --test: score with the mean logit of all the run's fold models "
        "(the release's deployment), at the fixed threshold",
    )
    p.add_argument(
        "--timeline-episode", help="episode id for timeline.png (default: first failure of fold 0)"
    )
    add_train_args(p)
    p.set_defaults(func=_evaluate)

    r = sub.add_parser("report", help="regenerate tables and figures from DIR/results.json")
    r.add_argument("dir", help="an `insight evaluate` output folder")
    r.set_defaults(func=_report)


def _evaluate(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    import torch

    from insight_core.research.datasets import read_datasets
    from insight_core.research.eval_config import EvalConfig
    from insight_core.research.pipeline import evaluate

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    config = EvalConfig(
        folds=args.folds,
        seed=args.fold_seed,
        splits=args.splits,
        methods=tuple(args.methods),
        baselines=() if args.baselines == ["none"] else tuple(args.baselines),
        train=train_config_from_args(args, "strong"),
        beta=args.beta,
        cp_rule=args.cp_rule,
        cp_control=args.cp_control,
        alpha=args.alpha,
        decode_failed_asks=not args.ignore_decode_failures,
        save_models=args.save_models,
        models_from=args.models_from,
        ensemble=args.ensemble,
    )
    data = read_datasets(args.data)
    test = read_datasets(args.test) if args.test else None
    results = evaluate(
        data,
        config,
        args.out,
        test=test,
        timeline_episode=args.timeline_episode,
        sources={"data": args.data, "test": args.test or []},
        jobs=args.jobs,
    )
    print((Path(args.out) / "tables.md").read_text())
    print(f"wrote {args.out}/results.json, tables.md, tables.tex and figures in {results['seconds']:.1f} s")
    return 0


def _report(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from insight_core.errors import InsightError
    from insight_core.research.pipeline import write_reports

    path = Path(args.dir) / "results.json"
    if not path.is_file():
        raise InsightError("dir", "a folder holding results.json", args.dir)
    for f in write_reports(json.loads(path.read_text()), Path(args.dir)):
        print(f"wrote {f}")
    return 0
