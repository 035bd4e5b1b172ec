"""`insight label import FILE.csv --recording DIR [--recording DIR ...]`: strong labels, offline.

One CSV row per interval, header `robot_id,episode_id,first_step,last_step,help[,labeller]`
(`help`: 1/0, true/false, yes/no; steps inclusive). Every row is checked against the recording
first (unknown episodes, steps outside the recorded range, an interval holding no recorded step);
nothing is written unless all rows pass. With several `--recording` folders (the replicas and
workers of one fleet), the check is against all of them joined: an episode's steps may lie in
any. Accepted rows are appended as a new file `labels/import-<ns>-<random>.jsonl` of the first
folder (the recording is never rewritten); `insight dataset from-recordings` over the same
folders finds them there.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

from insight_core.errors import InsightError

COLUMNS = ("robot_id", "episode_id", "first_step", "last_step", "help")
_BOOL = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("label", help="strong step labels for a sidecar recording")
    cmds = p.add_subparsers(dest="label_command", required=True, metavar="ACTION")
    imp = cmds.add_parser("import", help="append labelled step intervals from a CSV file")
    imp.add_argument("csv", help="CSV, one row per interval: robot_id,episode_id,first_step,last_step,help")
    imp.add_argument("--recording", required=True, action="append",
                     help="recording folder (insight serve --record DIR); repeat for every folder of a "
                          "fleet: rows are checked against all, written into the first")
    imp.add_argument("--labeller", default=None, help="who labelled, where the file has no labeller column")
    imp.set_defaults(func=_import)


def read_label_csv(path: Path, default_labeller: str, time_ns: int) -> list:
    """The rows of a label CSV as LabelRecords; errors name the row and the field."""
    from insight_core.recordings import LabelRecord

    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise InsightError(f"{path.name} header", f"the columns {list(COLUMNS)}", reader.fieldnames)
        labels = []
        for n, row in enumerate(reader, start=2):  # line 1 is the header
            where = f"{path.name} line {n}"
            try:
                first, last = int(row["first_step"]), int(row["last_step"])
            except (TypeError, ValueError):
                raise InsightError(f"{where}.first_step/last_step", "integers",
                                   (row["first_step"], row["last_step"])) from None
            help_ = _BOOL.get(str(row["help"]).strip().lower())
            if help_ is None:
                raise InsightError(f"{where}.help", "1/0, true/false or yes/no", repr(row["help"]))
            try:
                labels.append(LabelRecord(row["robot_id"], row["episode_id"], first, last, help_,
                                          row.get("labeller") or default_labeller, time_ns + n))
            except InsightError as e:
                raise InsightError(f"{where}.{e.field}", e.expected, e.got) from None
    if not labels:
        raise InsightError(path.name, "at least one labelled interval", "no rows")
    return labels


def _import(args: argparse.Namespace) -> int:
    from insight_core.recordings import LABELS, check_label, import_labels_name, read_recordings

    path = Path(args.csv)
    if not path.is_file():
        raise InsightError("csv", "a readable CSV file", args.csv)
    rec = read_recordings(args.recording)
    now = time.time_ns()
    labels = read_label_csv(path, args.labeller or f"import:{path.name}", now)
    steps = rec.episode_steps()
    for n, lab in enumerate(labels):
        check_label(lab, steps, f"{path.name} line {n + 2}")  # line 1 is the header
    out = Path(args.recording[0]) / LABELS / import_labels_name(now)
    out.parent.mkdir(exist_ok=True)
    with out.open("x") as fh:
        fh.writelines(lab.to_line() for lab in labels)
    print(f"appended {len(labels)} labelled intervals ({sum(b.last_step - b.first_step + 1 for b in labels)} "
          f"steps) to {out}")
    return 0
