"""Behaviour cloning of the action-token policy on the demonstrations (CPU, minutes).

The policy folder holds `policy.json` (config and training record), `policy.safetensors` (weights,
no pickle) and the FAST tokenizer's two files.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from insight_core.config_io import from_dict, to_dict
from insight_core.errors import InsightError
from insight_sim.demos import Demonstrations
from insight_sim.fast import FastTokenizer
from insight_sim.policy_model import ActionTokenPolicy, PolicyConfig

log = logging.getLogger(__name__)
POLICY_JSON = "policy.json"
POLICY_WEIGHTS = "policy.safetensors"
BUCKET_POOL = 8  # batches drawn and sorted together by `BCConfig.bucketed`
RESUME_EVERY = 100  # behaviour-cloning steps between two saves of the training state


@dataclass(frozen=True)
class BCConfig:
    """Behaviour-cloning hyperparameters."""

    # Optimiser steps.
    steps: int = 3000
    # Sequences per batch.
    batch_size: int = 64
    # AdamW learning rate (cosine decay to 10%).
    lr: float = 1e-3
    # AdamW weight decay.
    weight_decay: float = 0.01
    # Seed for initialisation and batch order.
    seed: int = 0
    # Length-bucketed batches: draw `BUCKET_POOL` batches' worth of samples at a time, sort them by
    # length, cut them into batches (in random order) and trim each to its longest sequence, so
    # long-tailed token counts cost little padding. False: uniform batches padded to the longest
    # sequence of the whole set (the default build).
    bucketed: bool = False

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise InsightError(name, "an integer >= 1", getattr(self, name))
        if not self.lr > 0:
            raise InsightError("lr", "a number > 0", self.lr)


def _sequences(demos: Demonstrations, tok: FastTokenizer, config: PolicyConfig) -> torch.Tensor:
    """Targets `(N, L)` padded with -100: prefix, FAST ids, BAR, EOS."""
    rows = []
    for chunk in demos.chunks:
        fast = tok.encode(chunk)[: config.max_fast_tokens]
        rows.append(config.target(fast))
    length = max(len(r) for r in rows)
    out = torch.full((len(rows), length), -100, dtype=torch.long)
    for i, r in enumerate(rows):
        out[i, : len(r)] = torch.tensor(r)
    return out


def train_policy(demos: Demonstrations, tok: FastTokenizer, bc: BCConfig,
                 config: PolicyConfig | None = None, resume: Path | None = None,
                 save_every: int = RESUME_EVERY) -> tuple[ActionTokenPolicy, dict]:
    """Fit the policy by next-token cross-entropy; returns it (eval mode) and a training record.

    `config` defaults to `PolicyConfig` for the tokenizer's vocabulary and the observations' size.
    With `resume`, the training state (weights, optimiser, schedule, batch order and random
    generators, the step) is written there every `save_every` steps, and a training that finds
    one for the same run (config, data and demonstrations alike) goes on from it: a build killed
    mid-training loses at most `save_every` steps, and the policy is bit for bit the one an
    uninterrupted training gives. The file is removed once the training is done.
    """
    torch.manual_seed(bc.seed)
    config = config or PolicyConfig(fast_vocab=tok.vocab_size, obs_dim=demos.obs.shape[1])
    if config.fast_vocab != tok.vocab_size:
        raise InsightError("policy.fast_vocab", f"the tokenizer's {tok.vocab_size}", config.fast_vocab)
    model = ActionTokenPolicy(config)
    obs = torch.from_numpy(demos.obs)
    model.obs_mean.copy_(obs.mean(0))
    model.obs_std.copy_(obs.std(0).clamp_min(1e-3))
    task = torch.from_numpy(demos.task)
    targets = _sequences(demos, tok, config)  # (N, L)
    inputs = torch.cat([torch.full((len(targets), 1), config.bos_id), targets[:, :-1]], dim=1)
    inputs = inputs.masked_fill(inputs < 0, config.eos_id)  # padding reads as EOS (masked in loss)
    opt = torch.optim.AdamW(model.parameters(), lr=bc.lr, weight_decay=bc.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * min(s, bc.steps) / bc.steps)))
    gen = torch.Generator().manual_seed(bc.seed)
    lengths = (targets >= 0).sum(1)  # (N,)
    pending: list[torch.Tensor] = []
    model.train()
    t0, losses, padded, start, earlier_s = time.perf_counter(), [], 0, 0, 0.0
    run = _fingerprint(bc, config, obs, task, targets)
    state = _load_resume(resume, run)
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        gen.set_state(state["gen"])
        torch.set_rng_state(state["rng"])
        pending, losses, padded = list(state["pending"]), list(state["losses"]), int(state["padded"])
        start, earlier_s = int(state["step"]), float(state["seconds"])
        log.info("bc resumed at step %d/%d from %s", start, bc.steps, resume)
    for step in range(start, bc.steps):
        if resume is not None and step > start and step % save_every == 0:
            _save_resume(resume, {"run": run, "step": step, "model": model.state_dict(),
                                  "opt": opt.state_dict(), "sched": sched.state_dict(),
                                  "gen": gen.get_state(), "rng": torch.get_rng_state(), "pending": pending,
                                  "losses": losses, "padded": padded,
                                  "seconds": earlier_s + time.perf_counter() - t0})
        if not bc.bucketed:
            idx = torch.randint(len(targets), (bc.batch_size,), generator=gen)
            length = targets.shape[1]
        else:
            if not pending:
                pool = torch.randint(len(targets), (bc.batch_size * BUCKET_POOL,), generator=gen)
                batches = pool[torch.argsort(lengths[pool], stable=True)].split(bc.batch_size)
                pending = [batches[int(i)] for i in torch.randperm(len(batches), generator=gen)]
            idx = pending.pop()
            length = int(lengths[idx].max())
        padded += length
        logits = model(obs[idx], task[idx], inputs[idx, :length])  # (B, L, V)
        loss = torch.nn.functional.cross_entropy(logits.flatten(0, 1), targets[idx, :length].flatten(),
                                                 ignore_index=-100)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(loss.item())
        if (step + 1) % 500 == 0:
            log.info("bc step %d/%d loss %.4f", step + 1, bc.steps, np.mean(losses[-100:]))
    model.eval()
    record = {
        "bc": to_dict(bc),
        "samples": len(targets),
        "mean_fast_tokens": float((targets >= 0).sum(1).float().mean()) - 5,
        **({"mean_batch_length": padded / bc.steps} if bc.bucketed else {}),
        "final_loss": float(np.mean(losses[-100:])),
        "train_seconds": round(earlier_s + time.perf_counter() - t0, 1),
        "expert_success": demos.expert_success,
    }
    if resume is not None:
        resume.unlink(missing_ok=True)
    return model, record


def _fingerprint(bc: BCConfig, config: PolicyConfig, *data: torch.Tensor) -> str:
    """What a training state belongs to: the hyperparameters, the policy's shape and the data."""
    h = hashlib.sha256(json.dumps([to_dict(bc), to_dict(config)], sort_keys=True).encode())
    for t in data:
        h.update(t.contiguous().numpy().tobytes())
    return h.hexdigest()


def _load_resume(path: Path | None, run: str) -> dict | None:
    """The saved training state at `path` if it is this run's (else None: it trains from step 0)."""
    if path is None or not path.exists():
        return None
    state = torch.load(path, weights_only=True)  # tensors, numbers and lists only: no pickled code
    if state.get("run") != run:
        log.warning("bc: %s belongs to another training; starting from step 0", path)
        return None
    return state


def _plain(x):
    """`x` with numpy scalars (the schedule's learning rates) as Python numbers, so that the
    state loads with `weights_only=True`."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return type(x)(_plain(v) for v in x)
    return x.item() if isinstance(x, np.generic) else x


def _save_resume(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(_plain(state), tmp)
    os.replace(tmp, path)  # a kill mid-write leaves the previous state whole


def save_policy(folder: str | Path, model: ActionTokenPolicy, tok: FastTokenizer, record: dict) -> None:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tok.save(folder)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(folder / POLICY_WEIGHTS))
    meta = {"config": to_dict(model.config), "training": record}
    (folder / POLICY_JSON).write_text(json.dumps(meta, indent=2) + "\n")


def check_policy(folder: str | Path) -> None:
    """Refuse a folder that is not a saved policy (cheap: reads the config only)."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / POLICY_JSON).read_text())
    except (OSError, ValueError) as e:
        raise InsightError("policy", f"a policy folder with {POLICY_JSON} and {POLICY_WEIGHTS}",
                           f"{folder}: {e}") from None
    from_dict(PolicyConfig, meta.get("config"), "policy.config")
    if not (folder / POLICY_WEIGHTS).is_file():
        raise InsightError("policy", f"a policy folder with {POLICY_WEIGHTS}", f"{folder}: missing")


def load_policy(folder: str | Path) -> tuple[ActionTokenPolicy, FastTokenizer, dict]:
    folder = Path(folder)
    try:
        meta = json.loads((folder / POLICY_JSON).read_text())
        state = load_file(str(folder / POLICY_WEIGHTS))
    except (OSError, ValueError) as e:
        raise InsightError("policy", f"a policy folder with {POLICY_JSON} and {POLICY_WEIGHTS}",
                           f"{folder}: {e}") from None
    model = ActionTokenPolicy(from_dict(PolicyConfig, meta.get("config"), "policy.config"))
    model.load_state_dict(state)
    model.eval()
    return model, FastTokenizer.load(folder), meta.get("training", {})
