"""`insight label import FILE.csv --recording DIR [--recording DIR ...]`: strong labels, offline;
`insight label import --desk DB --recording DIR ...`: the help desk's answers as labels.

One CSV row per interval, header `robot_id,episode_id,first_step,last_step,help[,labeller]`
(`help`: 1/0, true/false, yes/no; steps inclusive). Every row is checked against the recording
first (unknown episodes, steps outside the recorded range, an interval holding no recorded step);
nothing is written unless all rows pass. With several `--recording` folders (the replicas and
workers of one fleet), the check is against all of them joined: an episode's steps may lie in
any. Accepted rows are appended as a new file `labels/import-<ns>-<random>.jsonl` of the first
folder (the recording is never rewritten); `insight dataset from-recordings` over the same
folders finds them there.

With `--desk DB` (the desk's database URL, `sqlite:///PATH` or `postgresql://...`, read through
`insight_desk.store` opened read-only: a database without the desk's schema is refused, never
created or migrated), every answered request becomes a one-step label: *resume* help false,
*take over* and *abort* help true, labeller `desk:<operator>`, time the answer's; an *abort* also
carries the outcome `failure` (`LabelRecord.outcome`: the episode failed). Requests whose episode
or step is not in the recordings are counted and named, not fatal (the desk also serves robots
whose sidecar did not record). Importing again is idempotent: a label already in the recordings
(the same request's answer gives the same LabelRecord) is not written twice.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

from insight_core.errors import InsightError
from insight_desk.store import MAX_ANSWERED_PAGE  # standard library only (psycopg is imported lazily)

COLUMNS = ("robot_id", "episode_id", "first_step", "last_step", "help")
_BOOL = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("label", help="strong step labels for a sidecar recording")
    cmds = p.add_subparsers(dest="label_command", required=True, metavar="ACTION")
    imp = cmds.add_parser("import", help="append labelled step intervals from a CSV file")
    imp.add_argument("csv", nargs="?", help="CSV, one row per interval: robot_id,episode_id,first_step,"
                                            "last_step,help (or --desk)")
    imp.add_argument("--desk", metavar="DB", help="the help desk's database (sqlite:///PATH or "
                                                 "postgresql://...): its answered requests as labels")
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

    if (args.csv is None) == (args.desk is None):
        raise InsightError("label import", "a CSV file or --desk DB (one of them)",
                           "both" if args.csv else "neither")
    if args.desk is not None:
        if args.labeller is not None:
            raise InsightError("--labeller", "no labeller with --desk (each answer names its operator)",
                               args.labeller)
        return _import_desk(args)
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


NAMED_MAX = 100  # requests not in the recordings named in the output (all counted)
DESK_PAGE = MAX_ANSWERED_PAGE  # answered requests read per query: the desk's own page bound


def desk_labels(rows: list[dict]) -> list:
    """Answered desk requests (`insight_desk.store.Store.answered`) as one-step LabelRecords."""
    from insight_core.recordings import LabelRecord

    return [LabelRecord(r["robot_id"], r["episode_id"], int(r["step"]), int(r["step"]),
                        r["answer"] != "resume", f"desk:{r['answered_by']}",
                        round(float(r["answered_at"]) * 1e9), "failure" if r["answer"] == "abort" else "")
            for r in rows]


def answered_rows(store, page: int = DESK_PAGE) -> list[dict]:
    """Every answered request, in answer order, read `page` rows at a time."""
    rows: list[dict] = []
    while True:
        last = rows[-1] if rows else None
        got = store.answered(None if last is None else last["answered_at"],
                             "" if last is None else last["request_id"], page)
        rows += got
        if len(got) < page:
            return rows


def _open_desk(url: str):
    """The desk's store, opened read-only (`Store(url, migrate=False)`: nothing created or migrated,
    no write lock taken on a running desk's database); a database without the desk's schema is an
    error naming --desk."""
    from insight_desk.store import Store

    if not url.startswith(("sqlite:///", "postgresql://", "postgres://")):
        raise InsightError("--desk", "the desk's database URL: sqlite:///PATH or postgresql://...", url)
    try:
        return Store(url, migrate=False)
    except InsightError as e:
        if e.field != "db":
            raise  # the database did not answer (DatabaseError)
        raise InsightError("--desk", e.expected, e.got) from None


def _import_desk(args: argparse.Namespace) -> int:
    from collections import Counter

    from insight_core.recordings import LABELS, import_labels_name, label_misfit, read_recordings

    store = _open_desk(args.desk)  # first: a wrong --desk fails before the recordings are read
    try:
        rec = read_recordings(args.recording)
        rows = answered_rows(store)
    finally:
        store.close()
    steps, have = rec.episode_steps(), set(rec.labels)
    new, again, missing = [], 0, []
    for row, lab in zip(rows, desk_labels(rows), strict=True):
        misfit = label_misfit(lab, steps)
        if misfit is not None:
            missing.append(f"request {row['request_id']} ({lab.robot_id}/{lab.episode_id} step "
                           f"{row['step']}, {row['answer']} by {row['answered_by']}): {misfit[0]}: expected "
                           f"{misfit[1]}, got {misfit[2]}")
        elif lab in have:
            again += 1
        else:
            new.append((row, lab))
            have.add(lab)
    kinds = Counter(row["answer"] for row, _ in new)
    where = "nothing written"
    if new:
        out = Path(args.recording[0]) / LABELS / import_labels_name(time.time_ns())
        out.parent.mkdir(exist_ok=True)
        with out.open("x") as fh:
            fh.writelines(lab.to_line() for _, lab in new)
        where = f"appended to {out}"
    print(f"{len(rows)} answered desk requests: {len(new)} new labels ({kinds['resume']} resume, "
          f"{kinds['take_over']} take_over, {kinds['abort']} abort: the episode failed), {again} already "
          f"imported, {len(missing)} not in the recordings; {where}")
    for line in missing[:NAMED_MAX]:
        print(f"not in the recordings: {line}")
    if len(missing) > NAMED_MAX:
        print(f"not in the recordings: ... and {len(missing) - NAMED_MAX} more")
    return 0
