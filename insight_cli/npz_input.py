"""Reading a command's `.npz` input (never unpickles): one-line errors that name the flag.

numpy only, so the robot-side `insight client` reads files exactly as `insight score` does.
"""

from __future__ import annotations

import os
import zipfile

from insight_core.errors import InsightError


def read_npz(path: str, flag: str) -> dict[str, object]:
    """Every array of the `.npz` at `path`, in file order; `flag` names the option in errors."""
    import numpy as np

    if not os.path.isfile(path):
        raise InsightError(flag, "an existing .npz file", repr(path))
    if not zipfile.is_zipfile(path):  # np.load would call anything else "pickled (object) data"
        raise InsightError(flag, "an .npz file (a zip archive of .npy arrays)", f"{path!r}: not a zip")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:  # object arrays, truncated members
        raise InsightError(flag, "an .npz file of numeric arrays", f"{path!r}: {e}") from None


def read_feature_steps(path: str, flag: str = "--features") -> list[tuple[str, object]]:
    """The steps of a features `.npz`: at least one real-valued array, in file order."""
    steps = list(read_npz(path, flag).items())
    if not steps:
        raise InsightError(flag, "at least one step array", f"an empty .npz ({path!r})")
    for key, a in steps:
        if a.dtype.kind not in "fiu":
            raise InsightError(f"{flag}[{key!r}]", "a real-valued numeric array", f"dtype {a.dtype}")
    return steps


def check_out_path(path: str, flag: str = "--out") -> str:
    """An output file whose folder exists (checked before any work is done)."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InsightError(flag, "a file path in an existing folder", f"{path!r} (no folder {folder!r})")
    if os.path.isdir(path):
        raise InsightError(flag, "a file path, not a folder", repr(path))
    return path
