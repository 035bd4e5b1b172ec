"""Writes `examples/data/steps.npz`: four steps' trimmed features, the README tour's input.

    python examples/make_sample_steps.py --data runs/bench-pi0fast/datasets/in_distribution

The steps are real: four decoded steps of 15-60 FAST tokens from a held-out set of the benchmark
(`insight sim build --profile pi0fast-like`; the shipped model never trained on it). The first two
are steps its strong labels call fine and the shipped model lets proceed; the last two are help
steps it asks on. They are picked where the model is right (the first such steps in episode
order): they show the file format and the round trip, not the model's accuracy
(docs/results/default_model/).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from insight_core.default_model import DEFAULT_CHECKPOINT
from insight_core.research.datasets import read_dataset
from insight_core.scoring import Scorer

OUT = Path(__file__).resolve().parent / "data" / "steps.npz"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="held-out dataset folder")
    args = p.parse_args()
    scorer = Scorer.from_checkpoint(DEFAULT_CHECKPOINT)
    wanted = {0: [], 1: []}  # label -> features of steps the model gets right
    candidates = (s for ep in read_dataset(args.data).episodes for s in ep.steps)
    for s in candidates:
        if s.decode_failed or s.label not in wanted or not 15 <= len(s.features) <= 60:
            continue  # unlabelled, decode-failed or outside the tour's token range
        if len(wanted[s.label]) < 2 and bool(scorer.score([s.features]).help[0]) == bool(s.label):
            wanted[s.label].append(s.features.astype(np.float32))
        if all(len(w) == 2 for w in wanted.values()):
            break
    steps = dict(zip(("step_000", "step_001", "step_002", "step_003"), wanted[0] + wanted[1], strict=True))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    np.savez(OUT, **steps)
    print(f"wrote {OUT}: " + ", ".join(f"{k} {v.shape}" for k, v in steps.items()))


if __name__ == "__main__":
    main()
