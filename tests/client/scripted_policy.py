"""A scripted stand-in for a VLA policy (named as such: no model runs here), for the openpi tests.

`make(horizon="10", tokens="40", form="openpi")` returns an object with openpi's policy interface
whose `infer(obs)` answers deterministic actions `[horizon, 4]` computed from `obs["state"]`, plus
per-token arrays of one step: the release's openpi contract (`au`, `eu`, `entropy`, `perplexity`,
untrimmed) or, with `form="top_k"`, an exact top-K payload (`insight_top_k`, ...). A `state` whose
first value is negative reports `decode_failed`.
"""

from __future__ import annotations

import numpy as np


class ScriptedPolicy:
    def __init__(self, horizon: int, tokens: int, form: str):
        self.horizon, self.tokens, self.form = horizon, tokens, form
        self.metadata = {"policy": "scripted", "action_horizon": horizon, "action_dim": 4}
        self.calls = 0

    def infer(self, obs: dict) -> dict:
        state = np.asarray(obs["state"], np.float32)
        rng = np.random.default_rng(self.calls)
        self.calls += 1
        actions = np.tanh(state[None, :4] + np.linspace(0, 1, self.horizon, dtype=np.float32)[:, None])
        out: dict = {"actions": actions.astype(np.float32), "decode_failed": bool(state[0] < 0)}
        t = self.tokens
        if self.form == "top_k":
            top = -np.sort(-rng.normal(0, 3, (t, 30)), axis=1).astype(np.float32)
            out.update(insight_top_k=top, insight_log_normalizer=(top[:, 0] + 1.5).astype(np.float32),
                       insight_entropy=rng.gamma(2.0, 0.7, t).astype(np.float32))
        else:
            out.update(au=rng.gamma(2.0, 0.5, t).astype(np.float32),
                       eu=rng.uniform(0.05, 1.0, t).astype(np.float32),
                       entropy=rng.gamma(2.0, 0.7, t).astype(np.float32),
                       perplexity=(-rng.gamma(1.5, 0.8, t)).astype(np.float32))
        return out

    def reset(self) -> None:
        self.calls = 0


def make(horizon: str = "10", tokens: str = "40", form: str = "openpi") -> ScriptedPolicy:
    return ScriptedPolicy(int(horizon), int(tokens), form)
