"""`insight dataset import-npz | export-npz | from-recordings | export-lerobot | import-lerobot | info`:
rollout datasets, their npz interchange, sidecar recordings and LeRobotDataset v3."""

from __future__ import annotations

import argparse
import json

from insight_cli.features import add_contract_args, contract_from_args
from insight_core.errors import InsightError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="rollout datasets: import/export the npz interchange, info")
    cmds = p.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")

    imp = cmds.add_parser("import-npz", help="build a Parquet dataset from a folder of episode .npz files")
    imp.add_argument("dir", help="folder of *.npz episodes (read in file-name order)")
    imp.add_argument("--out", required=True, help="dataset folder to create")
    imp.add_argument("--split", default="in_distribution", help="setting tag where a file has no `split`")
    imp.add_argument("--robot-id", default="", help="robot id where a file has no `robot_id`")
    imp.add_argument("--policy-id", default="", help="policy id where a file has no `policy_id`")
    imp.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    add_contract_args(imp)
    imp.set_defaults(func=_import)

    exp = cmds.add_parser("export-npz", help="write one interchange .npz per episode")
    exp.add_argument("data", help="dataset folder")
    exp.add_argument("--out", required=True, help="folder to write the .npz files into")
    exp.set_defaults(func=_export)

    rec = cmds.add_parser("from-recordings", help="build a dataset from sidecar recordings (--record DIR)")
    rec.add_argument("dir", nargs="+", help="recording folder(s); several folders of one fleet (replicas, "
                                            "workers) are joined into one recording")
    rec.add_argument("--out", required=True, help="dataset folder to create")
    rec.add_argument("--split", default="recorded", help="setting tag of the episodes")
    rec.add_argument("--policy-id", default="", help="the robot policy that produced the rollouts")
    rec.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    rec.set_defaults(func=_from_recordings)

    lre = cmds.add_parser("export-lerobot", help="write a LeRobotDataset v3 (needs lerobot, in its own venv)")
    lre.add_argument("data", help="dataset folder")
    lre.add_argument("--out", required=True, help="new folder for the LeRobotDataset (its root)")
    lre.add_argument("--repo-id", required=True, help="LeRobot repo id to name it by (nothing is uploaded)")
    lre.add_argument("--fps", type=int, default=10, help="control steps per second of the rollouts")
    lre.set_defaults(func=_export_lerobot)

    lri = cmds.add_parser("import-lerobot", help="read a LeRobotDataset written by export-lerobot back")
    lri.add_argument("dir", help="the LeRobotDataset's root folder")
    lri.add_argument("--out", required=True, help="dataset folder to create")
    lri.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    lri.set_defaults(func=_import_lerobot)

    info = cmds.add_parser("info", help="episodes, steps, labels and outcomes by split")
    info.add_argument("data", nargs="+", help="dataset folder(s); several are merged")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    info.set_defaults(func=_info)


def _import(args: argparse.Namespace) -> int:
    from pathlib import Path

    from insight_core.research.datasets import DatasetWriter
    from insight_core.research.npz_io import episode_from_npz

    files = sorted(Path(args.dir).glob("*.npz"))
    if not files:
        raise InsightError("dir", "a folder holding *.npz episode files", args.dir)
    metadata = {"source": f"import-npz:{Path(args.dir).resolve()}"}
    n_steps = 0
    with DatasetWriter(args.out, contract_from_args(args), metadata, overwrite=args.overwrite) as w:
        for f in files:
            ep = episode_from_npz(f, args.split, args.robot_id, args.policy_id)
            w.write(ep)
            n_steps += len(ep.steps)
    print(f"wrote {args.out}: {len(files)} episodes, {n_steps} steps")
    return 0


def _export(args: argparse.Namespace) -> int:
    from pathlib import Path

    from insight_core.research.datasets import read_dataset
    from insight_core.research.npz_io import episode_to_npz, npz_filename

    ds = read_dataset(args.data)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for i, ep in enumerate(ds.episodes):
        episode_to_npz(ep, out / npz_filename(i, ep.episode_id))
    print(f"wrote {len(ds.episodes)} episode files to {out}")
    return 0


def _from_recordings(args: argparse.Namespace) -> int:
    from insight_core.recordings import read_recordings
    from insight_core.research.datasets import write_dataset
    from insight_core.research.from_recordings import dataset_from_recording, write_decisions

    rec = read_recordings(args.dir)
    ds, summary, decisions = dataset_from_recording(rec, args.split, args.policy_id)
    if not ds.episodes:
        raise InsightError("dir", "a recording with at least one complete episode",
                           f"none ({json.dumps(summary.as_dict())})")
    write_dataset(args.out, ds, overwrite=args.overwrite)
    write_decisions(args.out, decisions)
    s = summary
    where = f"{s.folders} recording folders" if s.folders > 1 else "the recording"
    print(f"wrote {args.out}: {s.episodes_kept} of {s.episodes_seen} recorded episodes in {where}, "
          f"{s.steps_kept} steps (labels: {s.episodes_strong} strong, {s.episodes_partial} partial, "
          f"{s.episodes_weak} weak)")
    print(f"left out: {s.dropped_no_end} without EndEpisode, {s.dropped_steps_missing} with lost steps, "
          f"{s.dropped_steps_extra} with more steps than their end counts; {s.retries_deduplicated} "
          f"retried steps deduplicated, {s.conflicting_duplicates} conflicting (first kept); "
          f"{s.torn_segments} torn segment tails skipped; {s.labels_unmatched} labels not used "
          f"({s.labels_unknown_episode} unknown episode, {s.labels_out_of_range} outside the recorded steps, "
          f"{s.labels_episode_left_out} of episodes left out)")
    for line in s.labels_not_used:
        print(f"label not used: {line}")
    unnamed = s.labels_unknown_episode + s.labels_out_of_range - len(s.labels_not_used)
    if unnamed:
        print(f"label not used: ... and {unnamed} more (counted in the summary)")
    print(json.dumps(summary.as_dict()))
    return 0


def _export_lerobot(args: argparse.Namespace) -> int:
    from insight_core.research.lerobot_io import export_lerobot

    n = export_lerobot(args.data, args.out, args.repo_id, args.fps)
    print(f"wrote LeRobotDataset {args.repo_id} at {args.out}: {n['episodes']} episodes, "
          f"{n['frames']} frames (token features padded to {n['max_tokens']})")
    return 0


def _import_lerobot(args: argparse.Namespace) -> int:
    from insight_core.research.lerobot_io import import_lerobot

    n = import_lerobot(args.dir, args.out, overwrite=args.overwrite)
    print(f"wrote {args.out}: {n['episodes']} episodes, {n['frames']} steps")
    return 0


def _info(args: argparse.Namespace) -> int:
    from insight_core.research.datasets import read_datasets, summarize

    ds = read_datasets(args.data)
    table = summarize(ds)
    if args.json:
        print(
            json.dumps(
                {"contract": ds.contract.__dict__, "metadata": ds.metadata, "splits": table},
                indent=2,
                default=list,
            )
        )
        return 0
    cols = [
        "episodes",
        "steps",
        "steps_help",
        "steps_no_help",
        "steps_unknown",
        "decode_failed",
        "failure",
        "success",
        "outcome_unknown",
    ]
    print(
        f"{len(ds.episodes)} episodes, {ds.n_steps} steps; contract: trim "
        f"{ds.contract.head_trim}/{ds.contract.tail_trim}, top_k {ds.contract.top_k}"
    )
    print(" ".join(f"{c:>15}" for c in ["split", *cols]))
    for split, row in sorted(table.items()):
        print(" ".join(f"{v:>15}" for v in [split, *(row[c] for c in cols)]))
    return 0
