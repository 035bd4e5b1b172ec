"""A rollout dataset (`insight_core.research.records`) from a sidecar recording (`insight_core.recordings`).

Per recorded episode (robot id, episode id):
- steps: one per step index; a repeat with the same payload digest is an idempotent retry and is
  dropped, a repeat with another payload (a conflict the sidecar refused, seen across workers or
  restarts) keeps the first;
- complete only with an end row whose `scored_steps` equals the steps recorded; an episode
  without its end (still running, killed, expired) or with lost steps (dropped under pressure,
  rotated out) is left out, and the summary says why;
- labels: strong step labels where the labels files cover a step (the later label wins), -1
  (unknown) elsewhere; the outcome (the weak label) from EndEpisode. The metadata key
  `label_source.<episode_id>` marks each episode `strong` (every step), `partial` or `weak`.
Dataset episode ids are `<robot_id>/<episode_id>` (robot ids cannot hold a '/'). The sidecar's
decisions on the kept steps (help, probability, logit, reason, threshold, model version) are written
beside the dataset as `decisions.parquet`, so before and after a model change compare from the
recording alone.
"""

from __future__ import annotations

import collections
from dataclasses import asdict, dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from insight_core.errors import InsightError
from insight_core.recordings import Recording
from insight_core.research.records import EpisodeRecord, RolloutDataset, StepRecord

OUTCOME_CODES = {"success": 0, "failure": 1, "unknown": -1}
DECISIONS_FILE = "decisions.parquet"
DECISION_COLUMNS = ("help", "probability", "logit", "reason", "threshold", "model_version")
DECISIONS_SCHEMA = pa.schema([("episode_id", pa.string()), ("index", pa.int32()), ("help", pa.bool_()),
                              ("probability", pa.float64()), ("logit", pa.float64()), ("reason", pa.string()),
                              ("threshold", pa.float64()), ("model_version", pa.string())])


@dataclass
class BuildSummary:
    """What `dataset_from_recording` kept and why it left the rest out."""

    segments: int = 0
    torn_segments: int = 0  # segments whose cut-short tail was skipped
    episodes_seen: int = 0
    episodes_kept: int = 0
    dropped_no_end: int = 0  # no EndEpisode recorded (running, killed, expired)
    dropped_steps_missing: int = 0  # fewer steps recorded than the session scored
    steps_kept: int = 0
    retries_deduplicated: int = 0  # repeated step index, same payload
    conflicting_duplicates: int = 0  # repeated step index, other payload (first kept)
    labels_applied: int = 0
    labels_unmatched: int = 0  # labels for episodes or steps not in the kept episodes
    bad_label_lines: int = 0
    episodes_strong: int = 0
    episodes_partial: int = 0
    episodes_weak: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def _by_episode(table: pa.Table) -> dict[tuple[str, str], list[int]]:
    groups: dict[tuple[str, str], list[int]] = collections.defaultdict(list)
    for i, key in enumerate(zip(table["robot_id"].to_pylist(), table["episode_id"].to_pylist(), strict=True)):
        groups[key].append(i)
    return groups


def dataset_from_recording(rec: Recording, split: str = "recorded",
                           policy_id: str = "") -> tuple[RolloutDataset, BuildSummary, pa.Table]:
    """The complete episodes of `rec` as a dataset, the summary of what was kept, and the
    sidecar's decisions on the kept steps (`DECISIONS_SCHEMA`)."""
    if len(rec.contracts) > 1:
        raise InsightError("recording", "one feature contract across all segments",
                           f"{len(rec.contracts)} different contracts")
    summary = BuildSummary(segments=len(rec.segments), torn_segments=rec.torn_segments,
                           bad_label_lines=rec.bad_label_lines)
    t = rec.table
    steps_t = t.filter(pc.equal(t["kind"], "step"))
    ends_t = t.filter(pc.equal(t["kind"], "end"))
    ends = {}
    for r, e, outcome, n, when in zip(*(ends_t[c].to_pylist() for c in
                                        ("robot_id", "episode_id", "outcome", "scored_steps", "time_ns")),
                                      strict=True):
        ends.setdefault((r, e), (outcome, n, when))  # a repeated end (another worker's) keeps the first
    cols = {c: steps_t[c].to_pylist()
            for c in ("step_index", "task", "decode_failed", "digest", *DECISION_COLUMNS)}
    feats = steps_t["features"].combine_chunks()
    offsets, values = feats.offsets.to_numpy(), feats.values.to_numpy(zero_copy_only=False)
    labels_by_ep: dict[tuple[str, str], list] = collections.defaultdict(list)
    for lab in rec.labels:
        labels_by_ep[(lab.robot_id, lab.episode_id)].append(lab)
    groups = _by_episode(steps_t)
    summary.episodes_seen = len(groups)
    kept: list[tuple[int, EpisodeRecord, str]] = []
    decisions: list[dict] = []
    versions: set[str] = set()
    for key, rows in groups.items():
        seen: dict[int, bytes] = {}
        chosen = []
        for i in rows:
            idx, digest = cols["step_index"][i], cols["digest"][i]
            if idx in seen:
                if seen[idx] == digest:
                    summary.retries_deduplicated += 1
                else:
                    summary.conflicting_duplicates += 1
                continue
            seen[idx] = digest
            chosen.append(i)
        end = ends.get(key)
        if end is None:
            summary.dropped_no_end += 1
            continue
        if end[1] is not None and len(chosen) < end[1]:
            summary.dropped_steps_missing += 1
            continue
        chosen.sort(key=lambda i: cols["step_index"][i])
        label = {cols["step_index"][i]: -1 for i in chosen}
        for lab in labels_by_ep.pop(key, []):
            covered = [s for s in label if lab.first_step <= s <= lab.last_step]
            if not covered:
                summary.labels_unmatched += 1
                continue
            for s in covered:
                label[s] = int(lab.help)
            summary.labels_applied += 1
        steps = []
        for i in chosen:
            decisions.append({"episode_id": f"{key[0]}/{key[1]}", "index": cols["step_index"][i],
                              **{c: cols[c][i] for c in DECISION_COLUMNS}})
            idx = cols["step_index"][i]
            x = values[offsets[i]:offsets[i + 1]].reshape(-1, 4)  # (T, 4)
            steps.append(StepRecord(idx, x, label[idx], bool(cols["decode_failed"][i])))
            versions.add(cols["model_version"][i])
        n_strong = sum(v != -1 for v in label.values())
        source = "strong" if n_strong == len(label) else "partial" if n_strong else "weak"
        setattr(summary, f"episodes_{source}", getattr(summary, f"episodes_{source}") + 1)
        episode = EpisodeRecord(f"{key[0]}/{key[1]}", key[0], cols["task"][chosen[0]] or "", split,
                                OUTCOME_CODES[end[0]], policy_id, tuple(steps))
        kept.append((end[2], episode, source))
        summary.steps_kept += len(steps)
    summary.labels_unmatched += sum(len(v) for v in labels_by_ep.values())
    kept.sort(key=lambda k: k[0])  # in the order the episodes ended
    summary.episodes_kept = len(kept)
    if not rec.contracts:
        raise InsightError("recording", "at least one recorded step", "an empty recording")
    metadata = {"source": "from-recordings", "model_versions": ",".join(sorted(versions))}
    metadata.update({f"label_source.{ep.episode_id}": source for _, ep, source in kept})
    order = {ep.episode_id: n for n, (_, ep, _) in enumerate(kept)}
    decisions.sort(key=lambda d: (order.get(d["episode_id"], -1), d["index"]))
    table = pa.Table.from_pylist([d for d in decisions if d["episode_id"] in order], DECISIONS_SCHEMA)
    return RolloutDataset(rec.contracts[0], tuple(ep for _, ep, _ in kept), metadata), summary, table


def write_decisions(folder: str | Path, table: pa.Table) -> None:
    """The sidecar's decisions beside a dataset (`DS/decisions.parquet`; readers of DS ignore it)."""
    pq.write_table(table, Path(folder) / DECISIONS_FILE)


def read_decisions(folder: str | Path) -> pa.Table | None:
    """`DS/decisions.parquet`, or None where the dataset has none (it was not built from recordings)."""
    path = Path(folder) / DECISIONS_FILE
    if not path.exists():
        return None
    table = pq.read_table(path)
    if table.schema != DECISIONS_SCHEMA:
        raise InsightError(str(path), f"the columns {DECISIONS_SCHEMA.names}", table.schema.names)
    return table

