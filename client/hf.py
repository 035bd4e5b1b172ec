"""Hugging Face transformers: collect each generated token's payload during `generate()`.

    collector = InsightLogitsProcessor()
    out = model.generate(**inputs, logits_processor=LogitsProcessorList([collector]),
                         return_dict_in_generate=True)
    payloads = collector.payloads(out.sequences, eos_token_id=model.generation_config.eos_token_id)
    request = payloads[0].request("robot-7", "ep-42", step_index)

transformers calls each logits processor once per generated token with the next-token scores
`(B, V)`; this one summarises them on their own device (`insight_client.logits_torch.device_stats`,
`K + 2` floats per row) and returns the scores unchanged. Nothing is copied to the host until
`payloads()`, once per `generate()`. `generate()` places user processors after its own
non-sampling ones (repetition penalties, suppressions, if the generation config asks for them)
and before the sampling warpers (temperature, top-k, top-p), so with the default config these are
the model's own logits. For sampled decoding (`sampled=True`) the logit of each token actually
drawn is kept too (read at the next call, when its id is known, and at `payloads()` for the
last). Any callable `(input_ids, scores) -> scores` is a logits processor to `LogitsProcessorList`,
so transformers is never imported here. One collector per `generate()` call (or `reset()`).
"""

from __future__ import annotations

from typing import Any

from insight_client.logits_torch import check_logits, device_stats, require_torch
from insight_client.payload import TopKPayload
from insight_client.token_log import eos_set, rows_to_payloads
from insight_core.errors import InsightError


class InsightLogitsProcessor:
    """A transformers logits processor that records INSIGHT payloads; scores pass through unchanged."""

    def __init__(self, top_k: int = 30, sampled: bool = False):
        if top_k < 1:
            raise InsightError("top_k", "an integer >= 1", top_k)
        self.top_k = top_k  # logits kept per token (the feature contract's K)
        self.sampled = sampled  # also record the logit of each sampled token
        self.reset()

    def reset(self) -> None:
        self._stats: list[Any] = []  # per call: (B, K + 2) on the scores' device
        self._chosen: list[Any] = []  # per call (sampled only): (B,) chosen logits
        self._last: Any = None  # (B, V) float32 scores of the previous call (sampled only)
        self._prompt_len: int | None = None

    def __call__(self, input_ids: Any, scores: Any) -> Any:
        torch = require_torch()
        check_logits(scores, self.top_k)
        if self._prompt_len is None:
            self._prompt_len = int(input_ids.shape[1])
        elif self.sampled:  # the token drawn from the previous scores is input_ids[:, -1]
            self._chosen.append(self._last.gather(1, input_ids[:, -1:].to(torch.long))[:, 0])
        self._stats.append(device_stats(scores, self.top_k))
        if self.sampled:
            self._last = scores.detach().float().clone()
        return scores

    @property
    def n_tokens(self) -> int:
        return len(self._stats)

    def payloads(self, sequences: Any, eos_token_id: int | list[int] | None = None) -> list[TopKPayload]:
        """One `TopKPayload` per batch row, its tokens up to and including the first EOS."""
        torch = require_torch()
        if self._prompt_len is None:
            raise InsightError("generate", "at least one generated token before payloads()", "none")
        n = len(self._stats)
        if sequences.ndim != 2 or sequences.shape[1] != self._prompt_len + n:
            raise InsightError("sequences", f"shape (B, {self._prompt_len} + {n}) from the same generate()",
                               f"shape {tuple(sequences.shape)}")
        generated = sequences[:, self._prompt_len:]  # (B, N)
        stats = torch.stack(self._stats, dim=1)  # (B, N, K + 2)
        if self.sampled:
            last = self._last.gather(1, generated[:, -1:].to(torch.long))[:, 0]
            chosen = torch.stack([*self._chosen, last], dim=1)[..., None]  # (B, N, 1)
            stats = torch.cat([stats, chosen], dim=2)
        host = stats.cpu().numpy()  # (B, N, K + 2 [+ 1]): the one copy to the host
        return rows_to_payloads(host, generated.cpu().numpy(), eos_set(eos_token_id), self.top_k,
                                self.sampled)
