"""The hand-writable interchange format: one `.npz` per episode (loaded with allow_pickle=False).

Required keys: `tokens` `[sum T, 4]` float (the steps' trimmed features, concatenated in step
order), `step_lengths` `[S]` int (T of each step, each >= 1), `step_labels` `[S]` int (1 help,
0 no help, -1 unknown), `outcome` scalar int (1 failure, 0 success, -1 unknown), `task` string,
`episode_id` string. Optional: `robot_id`, `split`, `policy_id` strings, `step_indices` `[S]` int
(default 0..S-1), `decode_failed` `[S]` bool. Any other key is refused (typos do not pass
silently). Strings are numpy unicode arrays (`np.array("pick")`), never object arrays.
Raw top-K payloads are not part of the interchange: export drops them.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from insight_core.errors import InsightError
from insight_core.research.records import EpisodeRecord, StepRecord

REQUIRED = ("tokens", "step_lengths", "step_labels", "outcome", "task", "episode_id")
OPTIONAL = ("robot_id", "split", "policy_id", "step_indices", "decode_failed")


def _string(npz: dict[str, np.ndarray], key: str, where: str, default: str | None = None) -> str:
    if key not in npz:
        return default
    a = npz[key]
    if a.dtype.kind not in "US" or a.ndim != 0:
        raise InsightError(f"{where}.{key}", "a scalar string", f"dtype {a.dtype}, shape {a.shape}")
    return str(a.item().decode() if a.dtype.kind == "S" else a.item())


def _ints(npz: dict[str, np.ndarray], key: str, where: str, n: int | None) -> np.ndarray:
    a = npz[key]
    if a.dtype.kind not in "iub" or a.ndim != 1 or (n is not None and a.shape[0] != n):
        shape = "(S,)" if n is None else f"({n},) (one per step)"
        raise InsightError(
            f"{where}.{key}", f"an integer array of shape {shape}", f"dtype {a.dtype}, shape {a.shape}"
        )
    return a.astype(np.int64)


def episode_from_npz(
    path: str | Path, split: str = "in_distribution", robot_id: str = "", policy_id: str = ""
) -> EpisodeRecord:
    """Read one episode `.npz`; `split`/`robot_id`/`policy_id` apply where the file has none."""
    where = Path(path).name
    try:
        with np.load(path, allow_pickle=False) as f:
            npz = {k: f[k] for k in f.files}
    except (OSError, ValueError) as e:
        raise InsightError(where, "an .npz file of numeric and string arrays", str(e)) from None
    missing = [k for k in REQUIRED if k not in npz]
    unknown = sorted(set(npz) - set(REQUIRED) - set(OPTIONAL))
    if missing or unknown:
        raise InsightError(
            where,
            f"the keys {list(REQUIRED)} (+ optional {list(OPTIONAL)})",
            f"missing {missing}, unknown {unknown}",
        )
    lengths = _ints(npz, "step_lengths", where, None)
    n = lengths.shape[0]
    labels = _ints(npz, "step_labels", where, n)
    if (lengths < 1).any():
        raise InsightError(f"{where}.step_lengths", "lengths >= 1", int(lengths.min()))
    tokens = np.asarray(npz["tokens"])
    if tokens.ndim != 2 or tokens.shape[0] != int(lengths.sum()):
        raise InsightError(
            f"{where}.tokens",
            f"shape ({int(lengths.sum())}, 4) (sum of step_lengths)",
            f"shape {tokens.shape}",
        )
    indices = _ints(npz, "step_indices", where, n) if "step_indices" in npz else np.arange(n)
    failed = _ints(npz, "decode_failed", where, n) if "decode_failed" in npz else np.zeros(n, int)
    outcome = npz["outcome"]
    if outcome.ndim != 0 or outcome.dtype.kind not in "iu":
        raise InsightError(
            f"{where}.outcome", "a scalar integer", f"dtype {outcome.dtype}, shape {outcome.shape}"
        )
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    steps = []
    for i in range(n):
        try:
            steps.append(
                StepRecord(
                    index=int(indices[i]),
                    features=tokens[bounds[i] : bounds[i + 1]],
                    label=int(labels[i]),
                    decode_failed=bool(failed[i]),
                )
            )
        except InsightError as e:
            raise InsightError(f"{where}.step[{i}].{e.field}", e.expected, e.got) from None
    try:
        return EpisodeRecord(
            episode_id=_string(npz, "episode_id", where),
            robot_id=_string(npz, "robot_id", where, robot_id),
            task=_string(npz, "task", where),
            split=_string(npz, "split", where, split),
            outcome=int(outcome),
            policy_id=_string(npz, "policy_id", where, policy_id),
            steps=tuple(steps),
        )
    except InsightError as e:
        raise InsightError(f"{where}.{e.field}", e.expected, e.got) from None


def episode_to_npz(episode: EpisodeRecord, path: str | Path) -> Path:
    """Write one episode in the interchange format (raw top-K payloads are dropped)."""
    steps = episode.steps
    np.savez(
        path,
        tokens=np.concatenate([s.features for s in steps]),
        step_lengths=np.array([s.n_tokens for s in steps], dtype=np.int64),
        step_labels=np.array([s.label for s in steps], dtype=np.int64),
        step_indices=np.array([s.index for s in steps], dtype=np.int64),
        decode_failed=np.array([s.decode_failed for s in steps], dtype=bool),
        outcome=np.array(episode.outcome, dtype=np.int64),
        **{
            k: np.array(getattr(episode, k)) for k in ("task", "episode_id", "robot_id", "split", "policy_id")
        },
    )
    return Path(path)


def npz_filename(position: int, episode_id: str) -> str:
    """A safe, ordered file name for an episode: `00003_<id with odd characters as _>.npz`."""
    return f"{position:05d}_{re.sub(r'[^A-Za-z0-9._-]', '_', episode_id)[:80]}.npz"
