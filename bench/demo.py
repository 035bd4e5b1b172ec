"""`insight demo` in both modes, summarised: help decisions against the privileged-state labels.

    python bench/demo.py [--episodes 12] [--setting in_distribution] [--out bench/results/demo.json]

Runs `insight demo --mode observe` (every chunk executed: each step's decision can be compared with
its label) and `--mode gate` (chunks that ask for help withheld; Meta-World's scripted expert stands
in for the person who answers) with the same episodes (same seed), and writes every episode row
plus: success rate per mode, and over the observed steps the decisions' precision and recall
against the labels (label 1 = the executed chunk made no progress).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path


def run(mode: str, episodes: int, setting: str) -> list[dict]:
    done = subprocess.run([sys.executable, "-m", "insight_cli.main", "demo", "--episodes", str(episodes),
                           "--setting", setting, "--mode", mode], capture_output=True, text=True, check=True)
    return [json.loads(line) for line in done.stdout.splitlines()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--setting", default="in_distribution")
    ap.add_argument("--out", default="bench/results/demo.json")
    args = ap.parse_args()
    rows = {mode: run(mode, args.episodes, args.setting) for mode in ("observe", "gate")}
    obs = rows["observe"]
    asked = sum(r["help_steps"] for r in obs)
    labelled = sum(r["label_help_steps"] for r in obs)
    both = sum(r["label_help_and_asked"] for r in obs)
    summary = {
        "episodes": args.episodes, "setting": args.setting,
        "success_rate": {m: sum(r["outcome"] == "success" for r in rs) / len(rs) for m, rs in rows.items()},
        "observe_steps": sum(r["steps"] for r in obs), "observe_help_steps": asked,
        "observe_label_help_steps": labelled,
        "precision": both / asked if asked else None, "recall": both / labelled if labelled else None,
        "gate_operator_chunks": sum(r["operator_chunks"] for r in rows["gate"]),
        "gate_policy_steps": sum(r["steps"] for r in rows["gate"]),
        "fail_safe_steps": sum(r["fail_safe_steps"] for rs in rows.values() for r in rs),
    }
    print(json.dumps(summary, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"summary": summary, "episodes": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
