"""Cost per token of building the exact top-K payload from full-vocabulary logits on CPU.

    python bench/payload_cost.py [--vocab 257152] [--tokens 69] [--repeats 20]
                                 [--out bench/results/payload_cost.json]

One step of pi0-FAST-sized logits (69 generated tokens = 64 action tokens + 3 + 2 trimmed, a
257,152-token PaliGemma vocabulary, float32 and bfloat16) goes through the robot-side builders
`insight_client.logits.top_k_payload` (numpy) and `insight_client.logits_torch.top_k_payload_torch`
(torch, with 1 thread and with all threads), and for comparison the core's reference
`insight_core.features.token_stats` (numpy, float64). Reports the median over `--repeats` runs
(after one warm-up) divided by the number of tokens, and the bytes per token that leave the device.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from insight_client.logits import top_k_payload
from insight_client.logits_torch import top_k_payload_torch
from insight_core.features import token_stats


def _median_s(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vocab", type=int, default=257_152)
    ap.add_argument("--tokens", type=int, default=69)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default="bench/results/payload_cost.json")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    z = (rng.standard_normal((args.tokens, args.vocab)) * 3).astype(np.float32)  # (T, V)
    zt = torch.from_numpy(z)
    zb = zt.to(torch.bfloat16)
    threads = torch.get_num_threads()
    rows = {}

    def run(name: str, fn, torch_threads: int | None = None) -> None:
        if torch_threads is not None:
            torch.set_num_threads(torch_threads)
        per_step = _median_s(fn, args.repeats)
        rows[name] = {"ms_per_step": per_step * 1e3, "us_per_token": per_step / args.tokens * 1e6}
        print(f"{name:40s} {per_step * 1e3:8.2f} ms/step {per_step / args.tokens * 1e6:8.1f} us/token")

    run("client numpy float32", lambda: top_k_payload(z))
    run("client torch float32, 1 thread", lambda: top_k_payload_torch(zt), 1)
    run(f"client torch float32, {threads} threads", lambda: top_k_payload_torch(zt), threads)
    run(f"client torch bfloat16, {threads} threads", lambda: top_k_payload_torch(zb), threads)
    run("core token_stats (numpy float64 reference)", lambda: token_stats(z))
    out = {
        "vocab": args.vocab, "tokens_per_step": args.tokens, "top_k": 30, "repeats": args.repeats,
        "bytes_per_token_leaving_device": 4 * (30 + 2), "bytes_per_token_full_logits": 4 * args.vocab,
        "results": rows, "torch": torch.__version__, "numpy": np.__version__,
        "cpu_count": os.cpu_count(), "load_average": os.getloadavg(), "machine": platform.machine(),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
