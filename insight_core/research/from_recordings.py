"""A rollout dataset (`insight_core.research.records`) from a sidecar recording (`insight_core.recordings`).

The recording may be several folders of one fleet read as one (`read_recordings`): an episode's
steps may lie in segments of several workers and replicas, its end row and its labels in others;
the join below is over all of them. Per recorded episode (robot id, episode id):
- steps: one per step index; a repeat with the same payload digest is an idempotent retry (a step
  retried on another worker, or after a restart) and is dropped, a repeat with another payload (a
  conflict: a stateless sidecar only knows the state the robot sent, so it cannot always refuse
  one) keeps the first recorded (by server clock: across hosts, as good as their clocks) and is
  counted;
- complete only with an end row whose `scored_steps` equals the number of distinct step indices
  recorded across all folders; an episode without its end (still running, killed, expired, or its
  end in a folder not given), with lost steps (dropped under pressure, rotated out, in a folder
  not given) or with more steps than its end counts is left out, and the summary says why. A
  repeated end row (EndEpisode retried on another worker) keeps the first; one that disagrees
  (other outcome or step count) is counted;
- labels: strong step labels where the labels files cover a step (the later label wins), -1
  (unknown) elsewhere; the outcome (the weak label) from EndEpisode. A label must cover recorded
  steps of a recorded episode (`insight_core.recordings.label_misfit`; the sidecar could not check
  it): a label for an unknown episode or for steps outside the recorded ones is not used, and the
  summary counts and names it. The metadata key `label_source.<episode_id>` marks each episode
  `strong` (every step), `partial` or `weak`.
Dataset episode ids are `<robot_id>/<episode_id>` (robot ids cannot hold a '/'). The sidecar's
decisions on the kept steps (help, probability, logit, reason, threshold, model version) are written
beside the dataset as `decisions.parquet`, so before and after a model change compare from the
recording alone.
"""

from __future__ import annotations

import collections
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from insight_core.errors import InsightError
from insight_core.recordings import LabelRecord, Recording, label_misfit
from insight_core.research.records import EpisodeRecord, RolloutDataset, StepRecord

OUTCOME_CODES = {"success": 0, "failure": 1, "unknown": -1}
DECISIONS_FILE = "decisions.parquet"
NAMED_LABELS_MAX = 100  # unknown-episode and out-of-range labels named in the summary (all counted)
DECISION_COLUMNS = ("help", "probability", "logit", "reason", "threshold", "model_version")
DECISIONS_SCHEMA = pa.schema([("episode_id", pa.string()), ("index", pa.int32()), ("help", pa.bool_()),
                              ("probability", pa.float64()), ("logit", pa.float64()), ("reason", pa.string()),
                              ("threshold", pa.float64()), ("model_version", pa.string())])


@dataclass
class BuildSummary:
    """What `dataset_from_recording` kept and why it left the rest out."""

    folders: int = 0  # recording folders read
    segments: int = 0
    torn_segments: int = 0  # segments whose cut-short tail was skipped
    duplicate_segments: int = 0  # a segment found again in another folder (a copy), read once
    episodes_seen: int = 0
    episodes_kept: int = 0
    dropped_no_end: int = 0  # no EndEpisode recorded (running, killed, expired)
    dropped_steps_missing: int = 0  # fewer distinct steps recorded than the episode scored
    dropped_steps_extra: int = 0  # more distinct steps recorded than the episode's end counts
    ends_without_steps: int = 0  # an end row whose episode has no recorded step (rotated out, elsewhere)
    ends_deduplicated: int = 0  # repeated end row, same outcome and step count
    conflicting_ends: int = 0  # repeated end row, other outcome or step count (first kept)
    steps_kept: int = 0
    retries_deduplicated: int = 0  # repeated step index, same payload
    conflicting_duplicates: int = 0  # repeated step index, other payload (first kept)
    labels_applied: int = 0
    labels_unmatched: int = 0  # labels not applied: the three counts below together
    labels_unknown_episode: int = 0  # no recorded step of that episode in any folder
    labels_out_of_range: int = 0  # first_step/last_step outside the episode's recorded steps
    labels_episode_left_out: int = 0  # for a recorded episode that is not complete
    duplicate_labels: int = 0  # the same label found again (in a copied folder), used once
    bad_label_lines: int = 0
    episodes_strong: int = 0
    episodes_partial: int = 0
    episodes_weak: int = 0
    # the first NAMED_LABELS_MAX unknown-episode and out-of-range labels, each named by
    # robot/episode, steps, labeller and what is wrong
    labels_not_used: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, int | list[str]]:
        return asdict(self)

    def _not_used(self, lab: LabelRecord, why: str) -> None:
        if len(self.labels_not_used) < NAMED_LABELS_MAX:
            self.labels_not_used.append(
                f"{lab.robot_id}/{lab.episode_id} steps {lab.first_step}..{lab.last_step} "
                f"(help={int(lab.help)}, by {lab.labeller}, time_ns {lab.time_ns}): {why}")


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
    summary = BuildSummary(folders=len(rec.folders), segments=len(rec.segments),
                           torn_segments=rec.torn_segments, duplicate_segments=rec.duplicate_segments,
                           duplicate_labels=rec.duplicate_labels, bad_label_lines=rec.bad_label_lines)
    t = rec.table
    steps_t = t.filter(pc.equal(t["kind"], "step"))
    ends_t = t.filter(pc.equal(t["kind"], "end"))
    ends = {}
    for r, e, outcome, n, when in zip(*(ends_t[c].to_pylist() for c in
                                        ("robot_id", "episode_id", "outcome", "scored_steps", "time_ns")),
                                      strict=True):
        first = ends.get((r, e))
        if first is None:
            ends[(r, e)] = (outcome, n, when)
        elif first[:2] == (outcome, n):  # a repeated end (EndEpisode retried on another worker)
            summary.ends_deduplicated += 1
        else:  # the first kept
            summary.conflicting_ends += 1
    cols = {c: steps_t[c].to_pylist()
            for c in ("step_index", "task", "decode_failed", "digest", *DECISION_COLUMNS)}
    feats = steps_t["features"].combine_chunks()
    offsets, values = feats.offsets.to_numpy(), feats.values.to_numpy(zero_copy_only=False)
    groups = _by_episode(steps_t)
    summary.episodes_seen = len(groups)
    summary.ends_without_steps = sum(key not in groups for key in ends)
    recorded = rec.episode_steps()
    labels_by_ep: dict[tuple[str, str], list] = collections.defaultdict(list)
    for lab in rec.labels:  # only labels that cover recorded steps of a recorded episode
        misfit = label_misfit(lab, recorded)
        if misfit is None:
            labels_by_ep[(lab.robot_id, lab.episode_id)].append(lab)
        elif misfit[0] == "episode_id":
            summary.labels_unknown_episode += 1
            summary._not_used(lab, "no recorded step of this episode in the recording")
        else:
            summary.labels_out_of_range += 1
            summary._not_used(lab, f"{misfit[0]}: expected {misfit[1]}, got {misfit[2]}")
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
        if end[1] is not None and len(chosen) != end[1]:
            if len(chosen) < end[1]:
                summary.dropped_steps_missing += 1
            else:
                summary.dropped_steps_extra += 1
            continue
        chosen.sort(key=lambda i: cols["step_index"][i])
        label = {cols["step_index"][i]: -1 for i in chosen}
        for lab in labels_by_ep.pop(key, []):  # in time order: the later label wins
            for s in label:
                if lab.first_step <= s <= lab.last_step:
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
    summary.labels_episode_left_out = sum(len(v) for v in labels_by_ep.values())
    summary.labels_unmatched = (summary.labels_unknown_episode + summary.labels_out_of_range
                                + summary.labels_episode_left_out)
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

