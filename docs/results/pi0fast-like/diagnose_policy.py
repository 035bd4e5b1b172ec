"""How well a built policy fits its own demonstrations (why a profile's rollouts fail to decode).

Re-collects the first demonstrations of the build (the same seed draws the same episodes), then on
a sample of their observations: greedy decoding as the rollouts run it (well-formed or not, and
why not) and teacher-forced next-token accuracy on the demonstrated token sequence.

    python docs/results/pi0fast-like/diagnose_policy.py --policy runs/bench-pi0fast/policy --horizon 30
"""

from __future__ import annotations

import argparse
import collections
import json

import numpy as np
import torch

from insight_sim.agent import Agent
from insight_sim.bc import load_policy
from insight_sim.demos import collect_demonstrations


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="OUT/policy of a build")
    p.add_argument("--horizon", type=int, required=True, help="the build's chunk length (build.json config)")
    p.add_argument("--demos-per-task", type=int, default=5, help="demonstrations re-collected per task")
    p.add_argument("--samples", type=int, default=150, help="observations decoded")
    p.add_argument("--seed", type=int, default=0, help="the build's seed")
    args = p.parse_args()
    torch.set_num_threads(1)
    model, tok, _ = load_policy(args.policy)
    agent, c = Agent(model, tok), model.config
    demos = collect_demonstrations(args.demos_per_task, args.horizon, 2, 150, args.seed)
    picked = np.random.default_rng(0).choice(len(demos.obs), min(args.samples, len(demos.obs)), replace=False)
    n_coeff = tok.config.horizon * tok.config.action_dim
    modes: collections.Counter = collections.Counter()
    generated, demonstrated, accuracy = [], [], []
    for i in picked:
        obs, task = torch.from_numpy(demos.obs[i]), torch.tensor(demos.task[i])
        ids, _ = model.generate(obs, task)
        target = tok.encode(demos.chunks[i])
        generated.append(len(ids) - 5)
        demonstrated.append(len(target))
        if not agent.parse(ids).failed:
            modes["decoded"] += 1
        elif ids[-1] != c.eos_id:
            modes["no EOS within max_fast_tokens"] += 1
        elif all(x < c.fast_vocab for x in ids[3:-2]):
            n = len(tok.bpe.decode(ids[3:-2]))
            modes[f"{'too few' if n < n_coeff else 'too many' if n > n_coeff else 'bad'} coefficients"] += 1
        else:
            modes["special token inside the action tokens"] += 1
        seq = c.target(target)
        with torch.no_grad():
            pred = model(obs[None], task[None], torch.tensor([[c.bos_id, *seq[:-1]]]))[0].argmax(-1)
        accuracy.append(float((pred == torch.tensor(seq)).float().mean()))
    print(json.dumps({
        "samples": len(picked),
        "greedy": dict(modes),
        "decoded_share": modes["decoded"] / len(picked),
        "generated_fast_tokens_median": float(np.median(generated)),
        "demonstrated_fast_tokens_median": float(np.median(demonstrated)),
        "teacher_forced_token_accuracy": float(np.mean(accuracy)),
        "teacher_forced_sequences_exact": float(np.mean(np.asarray(accuracy) == 1.0)),
    }, indent=2))


if __name__ == "__main__":
    main()
