"""Sidecar recordings on disk: the segment schema, the labels files, and the reader that merges them.

Layout of a recording folder `DIR/` (written by `insight_server.recorder.Recorder`, torch-free to
read):

- `segments/w<worker>-<instance>-<start_ns>-<seq>.arrows`: a closed segment, an Arrow IPC
  *stream* (schema, record batches, end-of-stream marker). `...arrows.open` is the segment being
  written, or the one a crashed process left behind. One row per event (`kind` "step" or "end"),
  columns `SCHEMA`. The schema's metadata holds the feature contract (`contract`, JSON), the
  worker id and the recorder instance.
- `labels/<source>.jsonl`: strong labels, one JSON object per line (`LabelRecord`), append-only;
  a later label wins where intervals overlap. `<source>` is `w<worker>-<instance>` (the LabelSteps
  RPC) or `import-<ns>-<random>` (`insight label import`). A label may also carry the episode's
  `outcome` (a help desk's *abort*: the episode failed): it replaces the outcome of the episode's
  end rows as read (`apply_outcomes`; the later label wins), never the recording on disk.

Names unique across a fleet: `<instance>` (`new_instance`) is `<host>.<random>`, the host name's
first label (characters other than letters and digits as `_`, at most 32) and 48 random bits
drawn when the Recorder starts. The random part alone keeps names apart (two containers may share
a host name and a pid), the host part tells a reader which machine wrote a file. `<worker>` is the
worker id the server gives (its worker index). So replicas may share one folder, or their folders
may be copied into one, without two files of the same name; the rows' `worker` column holds the
same `w<worker>-<instance>`. Segments written before instances existed (`w<worker>-<start_ns>-<seq>`)
still read.

Several folders of one fleet (`read_recordings`) are read as one recording: an episode's steps,
its end row and its labels may lie in different folders. A segment found in two folders under
the same name (a folder copied while its writer ran, then copied again) is read once, the copy
with more rows, where one copy's rows are the head of the other's; an identical label line found
twice is kept once.

Crash safety: every record batch is a length-framed IPC message whose body length is in its
header, so a batch cut short by `kill -9` fails to decode. `scan_segment` reads the complete
batches of a segment and reports the bytes after the last one as the torn tail; a segment is
never half-read. A torn last line of a labels file fails to parse and is skipped the same way.
"""

from __future__ import annotations

import json
import re
import secrets
import socket
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from insight_core.config_io import from_dict, to_dict
from insight_core.contract import FeatureContract
from insight_core.errors import InsightError

SEGMENTS = "segments"
LABELS = "labels"
CLOSED_SUFFIX = ".arrows"
OPEN_SUFFIX = ".arrows.open"
EOS = b"\xff\xff\xff\xff\x00\x00\x00\x00"  # the IPC stream's end-of-stream marker
OUTCOMES = ("success", "failure", "unknown")

SCHEMA = pa.schema([
    ("kind", pa.string()),  # "step" | "end"
    ("time_ns", pa.int64()),  # server wall clock (Unix ns) when the event was recorded
    ("worker", pa.string()),  # the recorder that wrote it: w<worker>-<instance> (see the docstring)
    ("robot_id", pa.string()),
    ("episode_id", pa.string()),
    ("step_index", pa.int32()),  # null for "end"
    ("task", pa.string()),
    ("form", pa.string()),  # the payload form that came in (features | top_k | top_k_only)
    ("decode_failed", pa.bool_()),
    ("n_tokens", pa.int32()),  # T of the trimmed features
    ("features", pa.list_(pa.float32())),  # T*4 values, row-major [T, 4] = [AU, EU, entropy, logp]
    ("help", pa.bool_()),
    ("probability", pa.float64()),  # NaN for a fail-safe answer
    ("logit", pa.float64()),
    ("reason", pa.string()),  # model | decode_failure | fail_safe
    ("threshold", pa.float64()),
    ("threshold_applies_to", pa.string()),
    ("model_version", pa.string()),  # the model that decided this step
    ("approximate", pa.bool_()),
    ("server_seconds", pa.float64()),  # request received to reply built
    ("digest", pa.binary()),  # payload identity: tells an idempotent retry from a conflict
    ("outcome", pa.string()),  # "end" only: success | failure | unknown
    ("scored_steps", pa.int32()),  # "end" only: steps the episode's session scored
])


STEP_INDEX_MAX = 2**31 - 1  # the step_index column is int32


def new_instance() -> str:
    """`<host>.<random>`: what makes one Recorder's file names unique across a fleet (module docstring)."""
    host = re.sub(r"[^A-Za-z0-9]", "_", socket.gethostname().split(".")[0])[:32] or "host"
    return f"{host}.{secrets.token_hex(6)}"


def source_name(worker: str, instance: str) -> str:
    """`w<worker>-<instance>`: a recorder's segment-name prefix, labels file stem and `worker` column."""
    return f"w{worker}-{instance}"


def segment_name(worker: str, instance: str, start_ns: int, seq: int) -> str:
    return f"{source_name(worker, instance)}-{start_ns:020d}-{seq:06d}"


@dataclass(frozen=True)
class SegmentName:
    """The parts of a segment's file name (`instance` "" for a segment named before instances)."""

    worker: str
    instance: str
    start_ns: int
    seq: int

    @property
    def base(self) -> str:
        """The name without its suffix (.arrows / .arrows.open): one segment, open or closed."""
        return (segment_name(self.worker, self.instance, self.start_ns, self.seq) if self.instance
                else f"w{self.worker}-{self.start_ns:020d}-{self.seq:06d}")


def parse_segment_name(name: str) -> SegmentName | None:
    """The parts of `w<worker>-<instance>-<start_ns>-<seq>.arrows[.open]` (or the older
    `w<worker>-<start_ns>-<seq>...`); None for another file."""
    for suffix in (OPEN_SUFFIX, CLOSED_SUFFIX):
        if name.endswith(suffix):
            parts = name[:-len(suffix)].split("-")
            break
    else:
        return None
    if len(parts) not in (3, 4) or not parts[0].startswith("w") or not (parts[-1] + parts[-2]).isdigit():
        return None
    return SegmentName(parts[0][1:], parts[1] if len(parts) == 4 else "", int(parts[-2]), int(parts[-1]))


def segment_files(directory: str | Path) -> list[Path]:
    """Every segment (closed or open) under `directory`, oldest first (by start time)."""
    folder = Path(directory) / SEGMENTS
    named = [(n, p) for p in folder.glob("w*") if (n := parse_segment_name(p.name)) is not None]
    return [p for n, p in sorted(named, key=lambda np_: (np_[0].start_ns, np_[1].name))]


@dataclass(frozen=True)
class SegmentScan:
    """What reading one segment found."""

    path: str
    rows: int  # rows in complete batches
    batches: int  # complete batches read
    closed: bool  # the writer closed it (end-of-stream marker present)
    torn_bytes: int  # bytes after the last complete batch (0: nothing was cut)
    error: str  # why reading stopped early ("" when it did not)


def scan_segment(path: str | Path) -> tuple[pa.Table | None, SegmentScan]:
    """The complete batches of one segment and what was found; a torn tail is skipped, never read.
    An empty segment (0 bytes: a kill right after the recorder created it, before its first
    write) holds nothing and is no error."""
    path = Path(path)
    if path.stat().st_size == 0:
        return None, SegmentScan(str(path), 0, 0, False, 0, "")
    data = pa.memory_map(str(path), "r")
    size = data.size()
    batches: list[pa.RecordBatch] = []
    good_end, error, schema = 0, "", None
    try:
        reader = pa.ipc.open_stream(data)
        schema = reader.schema
        good_end = data.tell()
        while True:
            batches.append(reader.read_next_batch())
            good_end = data.tell()
    except StopIteration:
        pass
    except (pa.ArrowInvalid, OSError) as e:  # a cut-short message: the torn tail
        error = str(e).splitlines()[0][:200]
    finally:
        data.close()
    tail = size - good_end
    closed = tail == len(EOS) and _last_bytes(path, len(EOS)) == EOS
    torn = 0 if closed else tail
    table = pa.Table.from_batches(batches, schema) if schema is not None else None
    return table, SegmentScan(str(path), sum(b.num_rows for b in batches), len(batches), closed, torn,
                              error)


def _last_bytes(path: Path, n: int) -> bytes:
    with path.open("rb") as fh:
        fh.seek(-n, 2)
        return fh.read(n)


def contract_of(table: pa.Table) -> FeatureContract:
    raw = (table.schema.metadata or {}).get(b"contract")
    if raw is None:
        raise InsightError("segment.schema.metadata.contract", "the feature contract (JSON)", "nothing")
    return from_dict(FeatureContract, json.loads(raw), "contract")


def contract_metadata(contract: FeatureContract, worker: str, instance: str = "") -> dict[bytes, bytes]:
    return {b"contract": json.dumps(to_dict(contract), sort_keys=True).encode(), b"worker": worker.encode(),
            b"instance": instance.encode()}


@dataclass(frozen=True)
class LabelRecord:
    """A strong label for the steps first_step..last_step (inclusive) of one recorded episode."""

    robot_id: str
    episode_id: str
    first_step: int
    last_step: int
    help: bool  # True: these steps should have asked for help
    labeller: str  # who gave it (an operator id, a credential's subject, "import:<file>")
    time_ns: int = 0  # when it was given (Unix ns); later labels win where intervals overlap
    outcome: str = ""  # "" (says nothing of the outcome) or the episode's outcome (OUTCOMES)

    def __post_init__(self) -> None:
        if self.outcome not in ("", *OUTCOMES):
            raise InsightError("outcome", f"'' or one of {list(OUTCOMES)}", repr(self.outcome))
        for name in ("robot_id", "episode_id", "labeller"):
            v = getattr(self, name)
            if not isinstance(v, str) or not v:
                raise InsightError(name, "a non-empty string", repr(v))
        for name in ("first_step", "last_step", "time_ns"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise InsightError(name, "an integer >= 0", repr(v))
            if name != "time_ns" and v > STEP_INDEX_MAX:
                raise InsightError(name, f"a step index <= {STEP_INDEX_MAX}", v)
        if self.last_step < self.first_step:
            raise InsightError("last_step", f">= first_step ({self.first_step})", self.last_step)
        if not isinstance(self.help, bool):
            raise InsightError("help", "true or false", repr(self.help))

    def to_line(self) -> str:
        fields = asdict(self)
        if not self.outcome:  # lines without an outcome stay as they always were
            del fields["outcome"]
        return json.dumps(fields, sort_keys=True, separators=(",", ":")) + "\n"


def read_labels(directory: str | Path) -> tuple[list[LabelRecord], int]:
    """Every label under `directory/labels` in time order, and the count of unreadable lines."""
    labels, bad = [], 0
    for f in sorted((Path(directory) / LABELS).glob("*.jsonl")):
        for line in f.read_text(errors="replace").splitlines():
            try:
                labels.append(LabelRecord(**json.loads(line)))
            except (ValueError, TypeError):  # a torn or foreign line: skipped and counted
                bad += 1
            except InsightError:  # a line no LabelRecord accepts (hand-edited): the same
                bad += 1
    labels.sort(key=lambda lab: lab.time_ns)
    return labels, bad


def import_labels_name(time_ns: int) -> str:
    """The file `insight label import` appends to: `import-<ns>-<random>.jsonl` (unique across a fleet)."""
    return f"import-{time_ns}-{secrets.token_hex(4)}.jsonl"


@dataclass(frozen=True)
class Recording:
    """Every complete row of one or more recording folders, merged over workers, in time order."""

    table: pa.Table  # columns SCHEMA, sorted by time_ns (end rows: outcome labels applied, apply_outcomes)
    contracts: tuple[FeatureContract, ...]  # distinct contracts found, oldest first
    segments: tuple[SegmentScan, ...]  # the segments read (a duplicate copy not among them)
    labels: tuple[LabelRecord, ...]  # in time order, each distinct label once
    bad_label_lines: int
    folders: tuple[str, ...] = ()
    duplicate_segments: int = 0  # copies of a segment found in another folder, not read twice
    duplicate_labels: int = 0  # label lines found again (in a copied folder), kept once

    @property
    def torn_segments(self) -> int:
        return sum(s.torn_bytes > 0 for s in self.segments)

    def episode_steps(self) -> dict[tuple[str, str], np.ndarray]:
        """(robot_id, episode_id) -> the recorded step indices (sorted, unique)."""
        t = self.table.filter(pc.equal(self.table["kind"], "step"))
        out: dict[tuple[str, str], set[int]] = {}
        for r, e, i in zip(t["robot_id"].to_pylist(), t["episode_id"].to_pylist(),
                           t["step_index"].to_pylist(), strict=True):
            out.setdefault((r, e), set()).add(i)
        return {k: np.array(sorted(v), dtype=np.int64) for k, v in out.items()}


def _scan_live(path: Path) -> tuple[pa.Table | None, SegmentScan] | None:
    """`scan_segment` of a segment a running sidecar may close (rename .open -> closed) or rotate
    out (delete) between the listing and the read: the closed file then, or None when it is gone."""
    for candidate in (path, path.with_name(path.name.removesuffix(OPEN_SUFFIX) + CLOSED_SUFFIX)):
        try:
            return scan_segment(candidate)
        except FileNotFoundError:
            continue
    return None


def read_recording(directory: str | Path) -> Recording:
    """Read and merge every segment and label file of a recording folder (torn tails skipped)."""
    return read_recordings([directory])


def read_recordings(directories: Iterable[str | Path]) -> Recording:
    """Read the recording folders of one fleet as one recording: every segment and label file of
    each, a folder named twice read once, a segment or label copied into two folders read once
    (module docstring); torn tails skipped."""
    if isinstance(directories, str | Path):  # one folder
        directories = [directories]
    folders: list[Path] = []
    for d in map(Path, directories):
        if not (d / SEGMENTS).is_dir():
            raise InsightError("recording", f"a folder with a {SEGMENTS}/ subfolder (insight serve --record)",
                               str(d))
        if all(d.resolve() != f.resolve() for f in folders):
            folders.append(d)
    if not folders:
        raise InsightError("recording", "at least one recording folder", "none")
    # base name -> the copies kept so far: (table or None, scan); one copy per distinct content
    kept: dict[str, list[tuple[pa.Table | None, SegmentScan]]] = {}
    order: list[tuple[int, str, int]] = []  # (start_ns, base, copy) in reading order
    duplicates = 0
    for folder in folders:
        for f in segment_files(folder):
            if (found := _scan_live(f)) is None:
                continue  # rotated out (deleted) since the listing
            table, scan = found
            if table is not None and table.num_rows and table.schema.remove_metadata() != SCHEMA:
                raise InsightError(f"{f.name}.schema", f"the recording schema {SCHEMA.names}",
                                   table.schema.names)
            name = parse_segment_name(Path(scan.path).name)
            copies = kept.setdefault(name.base, [])
            for n, (other, _) in enumerate(copies):
                if _same_head(table, other):
                    duplicates += 1
                    if _rows(table) > _rows(other):
                        copies[n] = (table, scan)
                    break
            else:
                order.append((name.start_ns, name.base, len(copies)))
                copies.append((table, scan))
    tables, scans, contracts = [], [], []
    for _, base, n in sorted(order, key=lambda o: o[0]):  # stable: folder order among equal starts
        table, scan = kept[base][n]
        scans.append(scan)
        if table is None or table.num_rows == 0:
            continue
        contract = contract_of(table)
        if contract not in contracts:
            contracts.append(contract)
        tables.append(table.replace_schema_metadata(None))
    table = pa.concat_tables(tables) if tables else SCHEMA.empty_table()
    table = table.sort_by([("time_ns", "ascending")])  # a stable sort
    labels: dict[LabelRecord, None] = {}  # insertion-ordered set
    bad = n_labels = 0
    for folder in folders:
        found, n_bad = read_labels(folder)
        bad, n_labels = bad + n_bad, n_labels + len(found)
        labels.update(dict.fromkeys(found))
    ordered = sorted(labels, key=lambda lab: lab.time_ns)
    table = apply_outcomes(table, ordered)
    return Recording(table, tuple(contracts), tuple(scans), tuple(ordered), bad,
                     tuple(str(f) for f in folders), duplicates, n_labels - len(ordered))


def apply_outcomes(table: pa.Table, labels: Iterable[LabelRecord]) -> pa.Table:
    """`table` with the outcome of each labelled episode's end rows replaced by its latest
    outcome label (`labels` in time order); unchanged where no label carries an outcome."""
    outcomes = {(lab.robot_id, lab.episode_id): lab.outcome for lab in labels if lab.outcome}
    if not outcomes:
        return table
    cols = [table[c].to_pylist() for c in ("kind", "robot_id", "episode_id", "outcome")]
    new = [outcomes.get((r, e), o) if k == "end" else o for k, r, e, o in zip(*cols, strict=True)]
    i = table.schema.get_field_index("outcome")
    return table.set_column(i, table.schema.field(i), pa.array(new, pa.string()))


def _rows(table: pa.Table | None) -> int:
    return 0 if table is None else table.num_rows


def _same_head(a: pa.Table | None, b: pa.Table | None) -> bool:
    """One table's rows are the first rows of the other's (two copies of one segment, one of them
    taken while it grew)."""
    n = min(_rows(a), _rows(b))
    if n == 0:
        return True
    return a.slice(0, n).replace_schema_metadata(None).equals(b.slice(0, n).replace_schema_metadata(None))


def label_misfit(label: LabelRecord,
                 steps: dict[tuple[str, str], np.ndarray]) -> tuple[str, str, object] | None:
    """Why `label` does not cover recorded steps of a recorded episode, as (field, expected, got),
    or None when it does: the episode has recorded steps, first_step and last_step lie in their
    range, and at least one recorded step lies between them."""
    key = (label.robot_id, label.episode_id)
    if key not in steps:
        return ("episode_id", f"an episode recorded for robot {label.robot_id!r}",
                f"unknown episode {label.episode_id!r}")
    idx = steps[key]
    lo, hi = int(idx[0]), int(idx[-1])
    for name in ("first_step", "last_step"):
        v = getattr(label, name)
        if not lo <= v <= hi:
            return name, f"a step index in the recorded range {lo}..{hi}", v
    if not ((idx >= label.first_step) & (idx <= label.last_step)).any():
        return ("first_step..last_step", "an interval holding at least one recorded step",
                f"{label.first_step}..{label.last_step}")
    return None


def check_label(label: LabelRecord, steps: dict[tuple[str, str], np.ndarray], where: str) -> None:
    """Raise InsightError (naming `where`) unless `label` covers recorded steps of a recorded
    episode (`label_misfit`)."""
    misfit = label_misfit(label, steps)
    if misfit is not None:
        field, expected, got = misfit
        raise InsightError(f"{where}.{field}", expected, got)
