"""Rollout datasets: Parquet round trips, streaming writes, validation, the npz interchange, CLI."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from insight_cli.main import main
from insight_core.contract import DEFAULT_CONTRACT
from insight_core.errors import ContractMismatch, InsightError
from insight_core.features import features_from_topk
from insight_core.research.datasets import (
    DatasetWriter,
    EpisodeRecord,
    RolloutDataset,
    StepRecord,
    merge_datasets,
    read_dataset,
    summarize,
    write_dataset,
)
from insight_core.research.npz_io import episode_from_npz, episode_to_npz
from insight_core.research.synthetic import synthetic_dataset


def _raw_step(rng: np.random.Generator, index: int, t_raw: int = 12) -> StepRecord:
    """A step carrying its raw top-K payload, features computed from it per the contract."""
    top_k = -np.sort(-rng.normal(3.0, 2.0, size=(t_raw, 30)), axis=1).astype(np.float32)
    lse = (top_k[:, 0] + 2.0).astype(np.float32)
    ent = rng.uniform(0.1, 3.0, size=t_raw).astype(np.float32)
    feats = features_from_topk(top_k, DEFAULT_CONTRACT, lse, ent).values
    return StepRecord(index, feats, 1, False, top_k, lse, ent, top_k[:, 0].copy())


def _same(a: RolloutDataset, b: RolloutDataset) -> None:
    assert a.contract == b.contract and a.metadata == b.metadata
    assert len(a.episodes) == len(b.episodes)
    for ea, eb in zip(a.episodes, b.episodes):
        assert (ea.episode_id, ea.robot_id, ea.task, ea.split, ea.outcome, ea.policy_id) == (
            eb.episode_id,
            eb.robot_id,
            eb.task,
            eb.split,
            eb.outcome,
            eb.policy_id,
        )
        for sa, sb in zip(ea.steps, eb.steps, strict=True):
            assert (sa.index, sa.label, sa.decode_failed) == (sb.index, sb.label, sb.decode_failed)
            np.testing.assert_array_equal(sa.features, sb.features)
            for name in ("top_k_logits", "log_normalizer", "entropy", "chosen_logit"):
                x, y = getattr(sa, name), getattr(sb, name)
                assert (x is None) == (y is None)
                if x is not None:
                    np.testing.assert_array_equal(x, y)


def test_round_trip_with_raw_payloads(tmp_path):
    rng = np.random.default_rng(1)
    base = synthetic_dataset(6, seed=3)
    raw_ep = EpisodeRecord(
        "raw",
        "r1",
        "push",
        "shift",
        -1,
        "p",
        (_raw_step(rng, 0), base.episodes[0].steps[1], _raw_step(rng, 5, 9)),
    )
    ds = RolloutDataset(DEFAULT_CONTRACT, (*base.episodes, raw_ep), {"seed": "3"})
    write_dataset(tmp_path / "ds", ds)
    back = read_dataset(tmp_path / "ds")
    _same(ds, back)
    assert back.episodes[-1].steps[0].top_k_logits.shape == (12, 30)
    assert back.episodes[-1].steps[1].top_k_logits is None


def test_streaming_writer_writes_row_groups(tmp_path):
    ds = synthetic_dataset(12, seed=0)
    with DatasetWriter(tmp_path / "ds", ds.contract, ds.metadata, row_group_steps=50) as w:
        for ep in ds.episodes:
            w.write(ep)
    assert pq.ParquetFile(tmp_path / "ds" / "steps.parquet").num_row_groups > 2
    _same(ds, read_dataset(tmp_path / "ds"))


def test_failed_write_leaves_no_dataset(tmp_path):
    ds = synthetic_dataset(3, seed=0)
    with pytest.raises(RuntimeError), DatasetWriter(tmp_path / "ds", ds.contract) as w:
        w.write(ds.episodes[0])
        raise RuntimeError("rollout crashed")
    with pytest.raises(InsightError, match="dataset.json"):
        read_dataset(tmp_path / "ds")


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"label": 2}, "label"),  # labels are -1/0/1
        ({"index": -1}, "index"),
        ({"features": np.zeros((3, 5), np.float32)}, "features"),  # 4 features per token
        ({"features": np.full((3, 4), np.nan, np.float32)}, "features"),
        ({"log_normalizer": np.zeros(3, np.float32)}, "log_normalizer"),  # raw fields need top-K
    ],
)
def test_step_record_rejects(kwargs, field):
    args = {"index": 0, "features": np.full((3, 4), 0.5, np.float32), "label": 0} | kwargs
    with pytest.raises(InsightError) as e:
        StepRecord(**args)
    assert e.value.field == field


def test_dataset_checks_contract_and_ids():
    step = StepRecord(0, np.array([[0.1, 0.5, 1.0, 0.2]], np.float32), 0)  # logp > 0
    with pytest.raises(InsightError, match="logp"):
        RolloutDataset(DEFAULT_CONTRACT, (EpisodeRecord("a", "", "t", "s", 0, "", (step,)),))
    ds = synthetic_dataset(2, seed=0)
    with pytest.raises(InsightError, match="duplicate"):
        RolloutDataset(ds.contract, (ds.episodes[0], ds.episodes[0]))
    with pytest.raises(ContractMismatch, match="head_trim"):
        merge_datasets([ds, RolloutDataset(ds.contract.replace(head_trim=0), ())])
    rng = np.random.default_rng(0)
    raw = _raw_step(rng, 0)
    with pytest.raises(InsightError, match="trim"):  # features must be T_raw - head - tail tokens
        RolloutDataset(ds.contract.replace(head_trim=1), (EpisodeRecord("a", "", "t", "s", 0, "", (raw,)),))


def test_loading_validates_the_files(tmp_path):
    ds = synthetic_dataset(3, seed=0)
    write_dataset(tmp_path / "ds", ds)
    steps = pq.read_table(tmp_path / "ds" / "steps.parquet")
    bad = steps.set_column(2, "label", pa.array(np.full(steps.num_rows, 7, np.int8)))
    pq.write_table(bad, tmp_path / "ds" / "steps.parquet")
    with pytest.raises(InsightError, match="label"):
        read_dataset(tmp_path / "ds")
    pq.write_table(steps.drop_columns(["entropy"]), tmp_path / "ds" / "steps.parquet")
    with pytest.raises(InsightError, match="columns"):
        read_dataset(tmp_path / "ds")
    header = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    header["format_version"] = 99
    (tmp_path / "ds" / "dataset.json").write_text(json.dumps(header))
    with pytest.raises(InsightError, match="format_version"):
        read_dataset(tmp_path / "ds")
    with pytest.raises(InsightError, match="new or empty"):
        write_dataset(tmp_path / "ds", ds)


def test_npz_round_trip_and_pickle_refused(tmp_path):
    ep = synthetic_dataset(2, seed=5).episodes[1]
    back = episode_from_npz(episode_to_npz(ep, tmp_path / "e.npz"))
    _same(RolloutDataset(DEFAULT_CONTRACT, (ep,)), RolloutDataset(DEFAULT_CONTRACT, (back,)))
    np.savez(
        tmp_path / "obj.npz",
        tokens=np.zeros((1, 4)),
        step_lengths=np.array([1]),
        step_labels=np.array([0]),
        outcome=np.array(0),
        task=np.array(["x", 1], dtype=object),
        episode_id=np.array("e"),
    )
    with pytest.raises(InsightError, match="obj.npz"):
        episode_from_npz(tmp_path / "obj.npz")
    np.savez(
        tmp_path / "typo.npz",
        tokens=np.zeros((1, 4)),
        step_lengths=np.array([1]),
        step_labels=np.array([0]),
        outcome=np.array(0),
        task=np.array("x"),
        episode_id=np.array("e"),
        step_label=np.array([0]),
    )
    with pytest.raises(InsightError, match="unknown"):
        episode_from_npz(tmp_path / "typo.npz")


def test_cli_import_info_export(tmp_path, capsys):
    src = tmp_path / "npz"
    src.mkdir()
    eps = synthetic_dataset(4, seed=2).episodes
    for i, ep in enumerate(eps):  # hand-written files: only the required keys
        lengths = [s.n_tokens for s in ep.steps]
        np.savez(
            src / f"{i}.npz",
            tokens=np.concatenate([s.features for s in ep.steps]),
            step_lengths=np.array(lengths),
            step_labels=ep.labels,
            outcome=np.array(ep.outcome),
            task=np.array(ep.task),
            episode_id=np.array(ep.episode_id),
        )
    assert main(["dataset", "import-npz", str(src), "--out", str(tmp_path / "ds"), "--split", "shift"]) == 0
    ds = read_dataset(tmp_path / "ds")
    counts = summarize(ds)["shift"]
    assert counts["episodes"] == 4 and counts["steps"] == sum(len(e.steps) for e in eps)
    assert counts["steps_help"] == sum(int(e.labels.sum()) for e in eps)
    assert counts["failure"] == sum(e.outcome == 1 for e in eps)
    capsys.readouterr()
    assert main(["dataset", "info", str(tmp_path / "ds"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["splits"]["shift"] == counts
    assert main(["dataset", "export-npz", str(tmp_path / "ds"), "--out", str(tmp_path / "out")]) == 0
    assert len(list((tmp_path / "out").glob("*.npz"))) == 4
    assert main(["dataset", "import-npz", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2
