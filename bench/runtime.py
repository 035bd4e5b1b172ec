"""Model runtimes side by side (insight_core.runtime): eager, compiled (AOTInductor fp32), bf16.

    python bench/runtime.py [--quick] [--data BENCH_DIR] [--width-model CKPT]
                            [--out bench/results/runtime.json]

All in one run, so that the ratios hold on a shared machine (absolute figures do not):
- startup: `Scorer.from_checkpoint` in a fresh process, with an empty package cache (export +
  compile) and with the cached package, import of torch included;
- latency of `Scorer.step_logits` (pad, forward, to numpy) at 64 tokens, batch 1: back to back,
  and at a robot's cadence (one step every 100 ms on a fixed schedule), p50 / p99 / p99.9; the
  runtimes take turns in blocks, so the machine's load falls on all of them alike; eager with 2
  intra-op threads and int8 dynamic quantization (fbgemm, not offered) are measured as candidates,
  and so is `--width-model` (compiled): a checkpoint of another feed-forward width, such as a
  saved fold model of a `--d-ff` variant (its accuracy is the protocol's, `bench/variants.py`);
- throughput at batch 1, 8 and 16 (64 tokens), steps/s, one thread;
- the cold cost: a step after a 100 ms sleep or 100 ms of busy-waiting, the same step again
  right after it, and the input padding alone;
- accuracy against eager on the benchmark's steps (`BENCH_DIR/datasets/<setting>` as written by
  `insight sim build`; without it, synthetic fixture steps): max |delta logit|, and F1 of the
  help decisions against the step labels per setting (decode-failed steps ask for help, as
  `insight evaluate` counts them), with the delta to eager.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from insight_core.default_model import DEFAULT_CHECKPOINT
from insight_core.models import pad_steps
from insight_core.research.datasets import read_dataset
from insight_core.research.synthetic import synthetic_features
from insight_core.runtime import cpu_flags, default_cache_dir, has_bf16
from insight_core.scoring import Scorer

TOKENS = 64
CADENCE_S = 0.1
BLOCK = 25  # cadence steps per turn of one runtime
SETTINGS = ("in_distribution", "shift", "ood")


def stats_ms(seconds: list[float]) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {"n": len(ms), "p50_ms": round(float(np.percentile(ms, 50)), 4),
            "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "p99_9_ms": round(float(np.percentile(ms, 99.9)), 4), "mean_ms": round(float(ms.mean()), 4)}


def startup(runtime: str, cache: Path) -> dict:
    """Seconds from a fresh interpreter to a loaded scorer (and its runtime's own share)."""
    code = ("import time; t0 = time.perf_counter(); import torch; torch.set_num_threads(1)\n"
            "from insight_core.scoring import Scorer\n"
            f"s = Scorer.from_checkpoint({str(DEFAULT_CHECKPOINT)!r}, runtime={runtime!r},"
            f" cache_dir={str(cache)!r})\n"
            "import json; print(json.dumps({'runtime': s.runtime.name, 'note': s.runtime.note,"
            " 'cached': s.runtime.cached, 'runtime_s': round(s.runtime.startup_s, 3),"
            " 'total_s': round(time.perf_counter() - t0, 3)}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def int8_candidate(scorer: Scorer) -> Callable[[list[np.ndarray]], np.ndarray]:
    """Dynamic int8 quantization of every Linear (fbgemm, VNNI): measured, not offered."""
    model = copy.deepcopy(scorer.model)
    model = torch.ao.quantization.quantize_dynamic(model, {torch.nn.Linear}, torch.qint8)
    for layer in model.enc.layers:
        layer.activation_relu_or_gelu = 0  # the fused fast path reads float weights: take the module path

    def step_logits(steps: list[np.ndarray]) -> np.ndarray:
        x, mask = pad_steps(steps)
        with torch.inference_mode():
            return model.step_logits(x, mask).double().numpy()
    return step_logits


def latency(fns: dict[str, Callable], threads: dict[str, int], steps: list[np.ndarray],
            n: int, gap_s: float) -> dict:
    """Per-call seconds of every fn, taking turns in blocks of BLOCK; gap_s > 0: a fixed schedule."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for name, fn in fns.items():  # first calls out of the way
        torch.set_num_threads(threads[name])
        for s in steps[:10]:
            fn([s])
    next_at = time.perf_counter()
    for block in range(-(-n // BLOCK)):
        for name, fn in fns.items():
            torch.set_num_threads(threads[name])
            for i in range(BLOCK):
                if gap_s:
                    next_at += gap_s
                    time.sleep(max(0.0, next_at - time.perf_counter()))
                step = steps[(block * BLOCK + i) % len(steps)]
                t0 = time.perf_counter()
                fn([step])
                times[name].append(time.perf_counter() - t0)
    torch.set_num_threads(1)
    return {name: stats_ms(t[:n]) for name, t in times.items()}


def throughput(fn: Callable, steps: list[np.ndarray], batch: int, seconds: float) -> float:
    done, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn([steps[(done + j) % len(steps)] for j in range(batch)])
        done += batch
    return round(done / (time.perf_counter() - t0), 1)


def f1(pred: np.ndarray, label: np.ndarray) -> float:
    tp = int((pred & label).sum())
    return 2 * tp / max(1, int(pred.sum()) + int(label.sum()))


def accuracy(fns: dict[str, Callable], data: Path | None, threshold: Callable) -> dict:
    """max |delta logit| and F1 per setting for each fn, against the eager fn."""
    if data is None:
        rng = np.random.default_rng(3)
        sets = {"synthetic": ([synthetic_features(rng, int(rng.integers(1, 120)), rng.uniform(0, 1.5))
                               for _ in range(2000)], None, None)}
    else:
        sets = {}
        for setting in SETTINGS:
            folder = data / "datasets" / setting
            if not folder.is_dir():
                continue
            rows = [s for ep in read_dataset(folder).episodes for s in ep.steps if s.label >= 0]
            labels = np.array([s.label == 1 for s in rows])
            sets[setting] = ([s.features for s in rows], labels, np.array([s.decode_failed for s in rows]))
    out = {}
    for setting, (feats, labels, failed) in sets.items():
        scored = [i for i, x in enumerate(feats) if x.shape[0] > 0]
        logits = {}
        for name, fn in fns.items():
            logits[name] = np.concatenate([fn([feats[i] for i in scored[j:j + 16]])
                                           for j in range(0, len(scored), 16)])
        row: dict = {"steps": len(feats), "scored_steps": len(scored)}
        for name, lg in logits.items():
            entry = {"max_abs_delta_logit": float(np.abs(lg - logits["eager"]).max()),
                     "decisions_changed": int((threshold(lg) != threshold(logits["eager"])).sum())}
            if labels is not None:
                pred = failed.copy()
                pred[scored] |= threshold(lg)
                entry["f1"] = round(f1(pred, labels), 4)
            row[name] = entry
        if labels is not None:
            for name in logits:
                row[name]["delta_f1"] = round(row[name]["f1"] - row["eager"]["f1"], 4)
        out[setting] = row
    return out


def cold_cost(fns: dict[str, Callable], steps: list[np.ndarray], n: int) -> dict:
    """Where the cost at a cadence goes: one step after a 100 ms sleep, after 100 ms of
    busy-waiting, and the same step again right after the first (the warm floor); the input
    padding alone after a sleep."""
    def spin(seconds: float) -> None:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            pass
    cases = {f"{rt}_{wait.__name__}": (fn, wait) for rt, fn in fns.items() for wait in (time.sleep, spin)}
    times: dict[str, list[float]] = {name: [] for name in cases}
    times |= {f"{rt}_second_call": [] for rt in fns} | {"pad_steps_after_sleep": []}
    for i in range(n):
        step = steps[i % len(steps)]
        for name, (fn, wait) in cases.items():
            wait(CADENCE_S)
            t0 = time.perf_counter()
            fn([step])
            t1 = time.perf_counter()
            fn([step])
            times[name].append(t1 - t0)
            if wait is time.sleep:
                times[f"{name.rsplit('_', 1)[0]}_second_call"].append(time.perf_counter() - t1)
        time.sleep(CADENCE_S)
        t0 = time.perf_counter()
        pad_steps([step])
        times["pad_steps_after_sleep"].append(time.perf_counter() - t0)
    return {name: stats_ms(t) for name, t in times.items()}


def timings(result: dict, candidates: dict[str, Callable], threads: dict[str, int], steps: list[np.ndarray],
            n_b2b: int, n_cad: int, tp_s: float) -> None:
    lat = result["latency_64_tokens_batch_1"] = {}
    lat["back_to_back"] = latency(candidates, threads, steps, n_b2b, 0.0)
    print("back to back", json.dumps(lat["back_to_back"]), flush=True)
    lat["cadence_10hz"] = latency(candidates, threads, steps, n_cad, CADENCE_S)
    print("10 Hz", json.dumps(lat["cadence_10hz"]), flush=True)
    result["throughput_steps_per_s_64_tokens"] = {
        rt: {f"batch_{b}": throughput(fn, steps, b, tp_s) for b in (1, 8, 16)}
        for rt, fn in candidates.items() if threads[rt] == 1}
    print("throughput", json.dumps(result["throughput_steps_per_s_64_tokens"]), flush=True)
    result["cold_cost_64_tokens"] = cold_cost({rt: candidates[rt] for rt in ("eager", "compiled")}, steps,
                                              n_cad // 3)
    print("cold cost", json.dumps(result["cold_cost_64_tokens"]), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps (a smoke run, about 2 minutes)")
    ap.add_argument("--data", type=Path, default=None, help="an `insight sim build` folder")
    ap.add_argument("--out", type=Path, default=Path("bench/results/runtime.json"))
    ap.add_argument("--accuracy-only", action="store_true", help="only the accuracy section (with --data)")
    ap.add_argument("--width-model", type=Path, default=None,
                    help="a checkpoint of another feed-forward width, timed compiled beside the rest")
    args = ap.parse_args()
    n_b2b, n_cad, tp_s = (300, 100, 0.5) if args.quick else (2000, 600, 2.0)
    runtimes = ["eager", "compiled"] + (["bf16"] if has_bf16() else [])
    torch.set_num_threads(1)

    result: dict = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                                "load_avg_start": os.getloadavg(), "torch": torch.__version__,
                                "amx_bf16": "amx_bf16" in cpu_flags().split(),
                                "amx_int8": "amx_int8" in cpu_flags().split()},
                    "note": "shared machine: compare runtimes within this run, not across runs"}
    with tempfile.TemporaryDirectory() as tmp:
        cache = default_cache_dir() if args.accuracy_only else Path(tmp)  # timings: from an empty cache
        if not args.accuracy_only:
            result["startup_s"] = {rt: {"empty_cache": startup(rt, cache), "cached": startup(rt, cache)}
                                   for rt in runtimes}
            print("startup", json.dumps(result["startup_s"]), flush=True)
        scorers = {rt: Scorer.from_checkpoint(DEFAULT_CHECKPOINT, runtime=rt, cache_dir=cache)
                   for rt in runtimes}
        width = (Scorer.from_checkpoint(args.width_model, runtime="compiled", cache_dir=cache)
                 if args.width_model else None)
    for rt, s in scorers.items():
        assert s.runtime.name == rt, f"{rt}: {s.runtime.note}"
    fns = {rt: s.step_logits for rt, s in scorers.items()}
    threads = dict.fromkeys(fns, 1)
    candidates = {**fns, "eager_2_threads": fns["eager"], "int8_dynamic": int8_candidate(scorers["eager"])}
    cand_threads = {**threads, "eager_2_threads": 2, "int8_dynamic": 1}
    if width is not None:
        assert width.runtime.name == "compiled", width.runtime.note
        name = f"compiled_d_ff_{width.meta.model.d_ff}"
        candidates[name], cand_threads[name] = width.step_logits, 1
        result["width_model"] = {"path": str(args.width_model), "d_ff": width.meta.model.d_ff,
                                 "shipped_d_ff": scorers["eager"].meta.model.d_ff}

    rng = np.random.default_rng(0)
    steps = [synthetic_features(rng, TOKENS, float(rng.uniform(0, 1.5))) for _ in range(100)]
    if not args.accuracy_only:
        timings(result, candidates, cand_threads, steps, n_b2b, n_cad, tp_s)
    one_thread = {rt: fn for rt, fn in candidates.items()  # another model's logits: not comparable
                  if rt != "eager_2_threads" and not rt.startswith("compiled_d_ff_")}
    decide = scorers["eager"].meta.threshold.decide
    result["accuracy"] = {"data": str(args.data) if args.data else "synthetic fixture steps (no --data)",
                          "settings": accuracy(one_thread, args.data, decide)}
    print("accuracy", json.dumps(result["accuracy"]), flush=True)
    result["machine"]["load_avg_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
