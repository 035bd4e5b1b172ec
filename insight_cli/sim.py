"""`insight sim build|collect`: the Meta-World reference benchmark (needs the `sim` extra)."""

from __future__ import annotations

import argparse
import json
import logging

from insight_core.errors import InsightError

_HINT = "the Meta-World benchmark needs the sim extra: pip install 'insight-sidecar[sim]'"


def _require_sim() -> None:
    try:
        import metaworld  # noqa: F401
        import tokenizers  # noqa: F401
    except ImportError as e:
        raise InsightError("sim", _HINT, f"missing module {e.name}") from None


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="Meta-World reference rollouts (FAST-tokenized policy)")
    sim = p.add_subparsers(dest="sim_command", required=True, metavar="SIM_COMMAND")

    b = sim.add_parser("build", help="demonstrations, tokenizer, policy and all three settings")
    b.add_argument("--out", required=True, help="benchmark folder (re-running resumes it)")
    b.add_argument("--profile", choices=["default", "pi0fast-like", "mixed"], default="default",
                   help="default: (10, 4) chunks, scale 10, about 7 FAST tokens per step; pi0fast-like: "
                        "(30, 4) chunks of which 10 actions execute, scale 40, tens of tokens per step; "
                        "mixed: (10, 4) chunks, scale 40, a 258-token BPE, every task both succeeds and "
                        "fails, ood by a second policy on other tasks")
    b.add_argument("--small", action="store_true",
                   help="a tiny build of the profile for tests (about a minute)")
    b.add_argument("--seed", type=int, default=0, help="master seed")
    b.add_argument("--workers", type=int, default=2, help="rollout processes")
    for name in ("in_distribution", "shift", "ood"):
        b.add_argument(f"--{name.replace('_', '-')}", type=int, default=None,
                       help=f"episodes in the {name} setting (overrides the preset)")
    b.add_argument("--quiet", action="store_true", help="no progress bars")
    b.set_defaults(func=_build)

    c = sim.add_parser("collect", help="roll a trained policy out in one setting")
    c.add_argument("--policy", required=True, help="policy folder (OUT/policy of a build)")
    c.add_argument("--setting", required=True, choices=["in_distribution", "shift", "ood"])
    c.add_argument("--episodes", type=int, required=True, help="number of episodes")
    c.add_argument("--out", required=True, help="dataset folder to write")
    c.add_argument("--work", default=None, help="folder for resumable shards (default: OUT.parts)")
    c.add_argument("--seed", type=int, default=0, help="seed of the start states")
    c.add_argument("--workers", type=int, default=2, help="processes")
    c.add_argument("--budget", type=int, default=150, help="environment steps per episode")
    c.add_argument("--quiet", action="store_true", help="no progress bars")
    c.set_defaults(func=_collect)

    s = sim.add_parser("summarize", help="a build's success rates, label balance and feature signal")
    s.add_argument("--bench", required=True, help="benchmark folder from `insight sim build`")
    s.add_argument("--out", required=True, help="JSON file to write")
    s.set_defaults(func=_summarize)

    g = sim.add_parser("gather", help="merge `insight evaluate` runs into one results.json (rows tagged)")
    g.add_argument("--run", action="append", required=True, metavar="SETTING=DIR",
                   help="an evaluate output folder and the setting it evaluated (repeat)")
    g.add_argument("--summary", default=None, help="JSON from `insight sim summarize` to include")
    g.add_argument("--out", required=True, help="results.json to write (an F1 table goes beside it)")
    g.set_defaults(func=_gather)


def _build(args: argparse.Namespace) -> int:
    _require_sim()
    import dataclasses

    from insight_sim.build import PROFILES, SMALL_PROFILES, build

    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO)
    cfg = (SMALL_PROFILES if args.small else PROFILES)[args.profile]
    sizes = {k: getattr(args, k) for k in ("in_distribution", "shift", "ood") if getattr(args, k)}
    cfg = dataclasses.replace(cfg, seed=args.seed, workers=args.workers, **sizes)
    result = build(cfg, args.out, progress=not args.quiet)
    _print_settings(result["settings"])
    print(f"wrote {args.out} in {result['wall_times']['total_seconds']} s")
    return 0


def _collect(args: argparse.Namespace) -> int:
    _require_sim()
    from insight_sim.collect import CollectConfig, collect

    cfg = CollectConfig(policy=args.policy, setting=args.setting, episodes=args.episodes, seed=args.seed,
                        workers=args.workers, budget=args.budget)
    summary = collect(cfg, args.work or f"{args.out}.parts", args.out, progress=not args.quiet)
    _print_settings({args.setting: summary})
    print(f"wrote {args.out}")
    return 0


def _summarize(args: argparse.Namespace) -> int:
    from pathlib import Path

    from insight_core.research.datasets import read_dataset
    from insight_sim.build import BUILD_JSON
    from insight_sim.signal import signal_table
    from insight_sim.tasks import SETTINGS

    bench = Path(args.bench)
    try:
        record = json.loads((bench / BUILD_JSON).read_text())
    except (OSError, ValueError) as e:
        raise InsightError("--bench", f"a benchmark folder with {BUILD_JSON}", str(e)) from None
    signal = {name: signal_table(read_dataset(bench / "datasets" / name)) for name in SETTINGS}
    out = {"build": record, "signal": signal}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    _print_settings(record["settings"])
    for name, table in signal.items():
        aurocs = {f: r["auroc"] and round(r["auroc"], 3) for f, r in table["features"].items()}
        print(f"{name} single-feature AUROC (help vs other, decode failures left out): {aurocs}")
    print(f"wrote {args.out}")
    return 0


def _gather(args: argparse.Namespace) -> int:
    from pathlib import Path

    from insight_sim.gather import f1_table, gather

    runs = {}
    for item in args.run:
        name, sep, folder = item.partition("=")
        if not sep or not name or not folder:
            raise InsightError("--run", "SETTING=DIR", item)
        runs[name] = Path(folder)
    extra = {}
    if args.summary:
        try:
            extra["benchmark"] = json.loads(Path(args.summary).read_text())
        except (OSError, ValueError) as e:
            raise InsightError("--summary", "a JSON file from `insight sim summarize`", str(e)) from None
    results = gather(runs, extra)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1) + "\n")  # every row of every run: indent 1 keeps it small
    (out.parent / "f1_by_setting.md").write_text(f1_table(results))
    print(f"wrote {out} and {out.parent / 'f1_by_setting.md'} ({len(results['rows'])} rows)")
    return 0


def _print_settings(settings: dict) -> None:
    for name, s in settings.items():
        print(f"{name}: {json.dumps(s)}")
