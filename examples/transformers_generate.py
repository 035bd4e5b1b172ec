"""Any transformers causal LM (or a VLA built on one) feeding the sidecar, via a logits processor.

    python examples/transformers_generate.py --sidecar 127.0.0.1:50051

Builds a tiny randomly initialised GPT-2 from a config (no download; swap in your own model),
generates 12 tokens per step with `InsightLogitsProcessor` collecting each token's payload on the
model's device, and asks the sidecar about each step.
"""

from __future__ import annotations

import argparse
import json
import uuid

import torch
from transformers import GPT2Config, GPT2LMHeadModel, LogitsProcessorList

from insight_client.grpc_client import HelpClient
from insight_client.hf import InsightLogitsProcessor


def main(sidecar: str, steps: int = 3, deadline_s: float = 0.05) -> list[dict]:
    torch.manual_seed(0)
    model = GPT2LMHeadModel(GPT2Config(n_layer=1, n_head=2, n_embd=32, vocab_size=300,
                                       eos_token_id=None, pad_token_id=0)).eval()
    episode, rows = uuid.uuid4().hex[:12], []
    with HelpClient(sidecar, deadline_s=deadline_s) as client:
        for step in range(steps):
            collector = InsightLogitsProcessor()  # one per generate() call
            prompt = torch.tensor([[1, 2, 3, 4 + step]])
            with torch.no_grad():
                out = model.generate(prompt, attention_mask=torch.ones_like(prompt), max_new_tokens=12,
                                     do_sample=False, logits_processor=LogitsProcessorList([collector]))
            payload = collector.payloads(out)[0]
            rows.append({"step": step, **client.decide(payload.request("hf-robot", episode, step)).as_dict()})
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sidecar", default="127.0.0.1:50051")
    for row in main(ap.parse_args().sidecar):
        print(json.dumps(row))
