"""Writes `examples/data/steps.npz`: four steps' trimmed features, the README tour's input.

    python examples/make_sample_steps.py    # regenerates the committed file (seeded: same arrays)

Each step stands in for one control step of a pi0-FAST-style policy: 5 + 20..40 generated tokens'
full-vocabulary logits (V = 2048), reduced to INSIGHT's four features by the core
(`features_from_logits`, default contract: the first 3 and last 2 tokens trimmed). Two steps
decode confidently (one logit well above the rest), two hesitate (flat logits). These are made-up
logits, not robot data: they show the file format and the round trip, not the model's accuracy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from insight_core.contract import DEFAULT_CONTRACT
from insight_core.features import features_from_logits

OUT = Path(__file__).resolve().parent / "data" / "steps.npz"
VOCAB = 2048


def step_logits(rng: np.random.Generator, tokens: int, margin: float) -> np.ndarray:
    """(T, V) logits whose generated token leads the rest by about `margin`."""
    logits = rng.normal(0.0, 1.0, (tokens, VOCAB))
    logits[np.arange(tokens), rng.integers(0, VOCAB, tokens)] += margin
    return logits


def main() -> None:
    rng = np.random.default_rng(2026)
    plan = {"step_000": (25, 12.0), "step_001": (30, 12.0), "step_002": (45, 1.0), "step_003": (40, 0.5)}
    steps = {key: features_from_logits(step_logits(rng, t, m), DEFAULT_CONTRACT).values.astype(np.float32)
             for key, (t, m) in plan.items()}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    np.savez(OUT, **steps)
    print(f"wrote {OUT}: " + ", ".join(f"{k} {v.shape}" for k, v in steps.items()))


if __name__ == "__main__":
    main()
