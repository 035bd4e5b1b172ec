"""The official INSIGHT release's openpi output contract -> the features payload (form 1).

Its pi0-FAST fork returns, per generated token of a step, four arrays `au`, `eu`, `entropy` and
`perplexity`, where `perplexity` really holds the log-softmax value of the generated token (logp;
REFERENCE.md section 1). The features form is `[T', 4] = [AU, EU, entropy, logp]` AFTER the
contract's trim (the first 3 tokens `"Action: "`, the last 2 `"|"` and `<eos>`), so the trim is
applied here. Arrays may be `(T,)` or a batch of one `(1, T)`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from insight_client.payload import features_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.contract import DEFAULT_CONTRACT, FeatureContract
from insight_core.errors import InsightError

OPENPI_KEYS = ("au", "eu", "entropy", "perplexity")  # output keys, in feature order
_LOGP_SLACK = 1e-4  # float32 round-off above 0


def _token_array(output: Mapping[str, object], key: str) -> np.ndarray:
    if key not in output:
        raise InsightError(key, f"the openpi output keys {list(OPENPI_KEYS)}", f"keys {sorted(output)}")
    a = np.asarray(output[key])
    if a.ndim == 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 1 or a.dtype.kind not in "fiu":
        raise InsightError(key, "a real-valued per-token array (T,) or (1, T)",
                           f"dtype {a.dtype}, shape {a.shape}")
    return a.astype(np.float32)


def features_from_openpi(output: Mapping[str, object],
                         contract: FeatureContract = DEFAULT_CONTRACT) -> np.ndarray:
    """`[T - head_trim - tail_trim, 4]` float32 features of one step's openpi output."""
    cols = [_token_array(output, k) for k in OPENPI_KEYS]
    t = cols[0].shape[0]
    for key, c in zip(OPENPI_KEYS, cols):
        if c.shape != (t,):
            raise InsightError(key, f"{t} tokens (as many as 'au')", f"{c.shape[0]} tokens")
    if (cols[3] > _LOGP_SLACK).any():
        raise InsightError("perplexity", "log-probabilities <= 0 (the release stores logp under this "
                           "key, not a perplexity)", f"{float(cols[3].max())}")
    keep = t - contract.head_trim - contract.tail_trim
    if keep < 1:
        raise InsightError("tokens", f"more than head_trim + tail_trim = "
                           f"{contract.head_trim + contract.tail_trim} generated tokens", f"{t} tokens")
    x = np.stack(cols, axis=1)[contract.head_trim: contract.head_trim + keep]  # (T', 4)
    return np.minimum(x, np.array([np.inf, np.inf, np.inf, 0.0], np.float32))


def openpi_request(output: Mapping[str, object], robot_id: str, episode_id: str, step_index: int,
                   task: str = "", decode_failed: bool = False,
                   contract: FeatureContract = DEFAULT_CONTRACT) -> pb.StepRequest:
    """A features StepRequest for one step of the release's openpi output."""
    return features_request(features_from_openpi(output, contract), robot_id, episode_id, step_index,
                            task=task, decode_failed=decode_failed)
