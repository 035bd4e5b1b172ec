"""FAST tokens per demonstration chunk for a chunk length and a scale, by the tokenizer alone.

Collects `--demos-per-task` expert demonstrations per training task (as `insight sim build` does,
seed 0), trains the BPE on 4 of every 5 chunks and reports token counts over all chunks and over
the held-out fifth.

    python docs/results/pi0fast-like/token_lengths.py --horizon 50 --scale 10
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from insight_sim.demos import collect_demonstrations
from insight_sim.fast import FastConfig, FastTokenizer


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--horizon", type=int, required=True, help="chunk length (environment steps)")
    p.add_argument("--scale", type=float, required=True, help="DCT scale")
    p.add_argument("--vocab", type=int, default=1024, help="BPE vocabulary")
    p.add_argument("--demos-per-task", type=int, default=10)
    args = p.parse_args()
    demos = collect_demonstrations(args.demos_per_task, args.horizon, 2, 150, 0)
    span = int(np.ceil(np.sqrt(args.horizon) * args.scale)) + 1  # |coefficient| <= sqrt(H) * scale
    cfg = FastConfig(horizon=args.horizon, scale=args.scale, min_token=-span, max_token=span,
                     vocab_size=args.vocab, alphabet="unicode")
    train = np.arange(len(demos.chunks)) % 5 != 0
    tok = FastTokenizer.train(demos.chunks[train], cfg)
    lengths = np.array([len(tok.encode(c)) for c in demos.chunks])
    print(json.dumps({
        "chunks": len(lengths), "horizon": args.horizon, "scale": args.scale, "vocab": tok.vocab_size,
        "median": float(np.median(lengths)), "p10": float(np.percentile(lengths, 10)),
        "p90": float(np.percentile(lengths, 90)), "held_out_median": float(np.median(lengths[~train])),
    }))


if __name__ == "__main__":
    main()
