"""Writes `examples/data/steps.npz`: four steps' trimmed features, the README tour's input.

    python examples/make_sample_steps.py --data runs/bench-pi0fast/datasets/in_distribution

The steps are real: four decoded steps of 15-60 FAST tokens from a held-out set of the benchmark
(`insight sim build --profile pi0fast-like`; the shipped model never trained on it). The first two
are steps its strong labels call fine and the shipped model lets proceed; the last two are help
steps it asks on. They are picked where the model is right when it reads them as the tour does,
as one episode in file order (a `--context previous` model reads each step's predecessors): the
first such steps in the dataset's order. They show the file format and the round trip, not the
model's accuracy (docs/results/default_model/).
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
    order = (0, 0, 1, 1)  # the strong labels of the four steps, in file order
    picked: list[np.ndarray] = []
    for s in (s for ep in read_dataset(args.data).episodes for s in ep.steps):
        if s.decode_failed or s.label != order[len(picked)] or not 15 <= len(s.features) <= 60:
            continue  # decode-failed, not the label wanted next or outside the tour's token range
        x = s.features.astype(np.float32)
        if bool(scorer.score([*picked, x]).help[-1]) == bool(s.label):
            picked.append(x)
            if len(picked) == len(order):
                break
    if len(picked) < len(order):
        raise SystemExit(f"{args.data}: found {len(picked)} of {len(order)} steps the model gets right")
    steps = {f"step_{i:03d}": x for i, x in enumerate(picked)}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    np.savez(OUT, **steps)
    print(f"wrote {OUT}: " + ", ".join(f"{k} {v.shape}" for k, v in steps.items()))


if __name__ == "__main__":
    main()
