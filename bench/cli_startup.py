"""`insight --help` and every command's `--help`: wall time, before and after the lazy CLI.

Both entry points run in the same invocation, interleaved, on the same machine: the current
`insight_cli/main.py` and the one at `--baseline` (a git revision, default the commit
before the lazy command table). The baseline's whole tree is taken from git into a temp folder
(`git archive`) and its entry point runs there, on that tree's own packages (the package split
moved every command module), with the same interpreter and the same installed third-party
packages. Each figure is the median of `--repeats` fresh processes.

    python bench/cli_startup.py [--repeats 5] [--baseline d1b54d3]   # -> bench/results/cli_startup.json
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Loads the entry point from a file, runs it, then reports whether torch was imported.
PROBE = (
    "import importlib.util, sys\n"
    "spec = importlib.util.spec_from_file_location('insight_cli_main', sys.argv[1])\n"
    "m = sys.modules[spec.name] = importlib.util.module_from_spec(spec)\n"
    "spec.loader.exec_module(m)\n"
    "try:\n    m.main(sys.argv[2:])\nexcept SystemExit:\n    pass\n"
    "sys.stderr.write('TORCH=%d\\n' % ('torch' in sys.modules))\n"
)


def run_once(main_py: Path, argv: list[str], tree: Path = ROOT,
             env: dict[str, str] | None = None) -> tuple[float, bool, bool]:
    """Seconds, whether torch was imported, and whether the help text was printed."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", PROBE, str(main_py), *argv], capture_output=True,
                          text=True, cwd=tree, env=env, timeout=120)
    seconds = time.perf_counter() - t0
    if "TORCH=" not in done.stderr:
        raise RuntimeError(f"{main_py} {argv}: {done.stderr.strip()[-500:]}")
    return seconds, "TORCH=1" in done.stderr, done.stdout.startswith("usage:")


def baseline_tree(rev: str, dest: Path) -> tuple[Path, Path, dict[str, str]]:
    """`rev`'s entry point, its tree (under `dest`), and an environment in which its packages import.

    insight_core (and insight_cli, after the split) come from the working directory (the tree);
    the folders whose import names differ (server/, client/, sim/, fleet/) are linked under their names
    on PYTHONPATH, ahead of this checkout's editable install.
    """
    tree, links = dest / "tree", dest / "links"
    tree.mkdir()
    links.mkdir()
    archive = subprocess.run(["git", "archive", "--format=tar", rev], cwd=ROOT, capture_output=True,
                             check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(tree, filter="data")
    for name, folder in (("insight_server", "server"), ("insight_client", "client"), ("insight_sim", "sim"),
                         ("insight_fleet", "fleet")):
        if (tree / folder).is_dir():
            (links / name).symlink_to(tree / folder)
    main_py = tree / "insight_cli" / "main.py"
    if not main_py.exists():
        main_py = tree / "insight_core" / "cli" / "main.py"
    return main_py, tree, {**os.environ, "PYTHONPATH": str(links)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--baseline", default="d1b54d3", help="git revision of the eager entry point")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "cli_startup.json"))
    args = ap.parse_args()
    load_before = os.getloadavg()

    from insight_cli.main import COMMANDS

    with tempfile.TemporaryDirectory() as tmp:
        # label -> (entry point, the tree it runs in, its environment)
        where = {"before": baseline_tree(args.baseline, Path(tmp)),
                 "after": (ROOT / "insight_cli" / "main.py", ROOT, None)}
        invocations = [["--help"]] + [[c.name, "--help"] for c in COMMANDS]
        rows = []
        for argv in invocations:
            times: dict[str, list[float]] = {"before": [], "after": []}
            torch_loaded, helped = {}, {}
            row = {"argv": " ".join(["insight", *argv])}
            try:
                for _ in range(args.repeats):  # interleaved, so load changes hit both alike
                    for label, (path, tree, env) in where.items():
                        seconds, torch_loaded[label], helped[label] = run_once(path, argv, tree, env)
                        times[label].append(seconds)
            except RuntimeError as e:  # the shared tree may hold a half-edited module: say so
                rows.append({**row, "error": str(e)[-300:]})
                print(f"{row['argv']:32s} error: {str(e)[-120:]}")
                continue
            for label in ("before", "after"):
                row[f"{label}_median_s"] = round(statistics.median(times[label]), 3)
                row[f"{label}_imports_torch"] = torch_loaded[label]
                row[f"{label}_printed_help"] = helped[label]  # False: no such command then
            rows.append(row)
            print(f"{row['argv']:32s} before {row['before_median_s']:6.3f} s   after "
                  f"{row['after_median_s']:6.3f} s   torch after: {row['after_imports_torch']}")
    doc = {
        "what": "wall time of a fresh process running the entry point, median of repeats",
        "baseline": args.baseline, "repeats": args.repeats, "python": platform.python_version(),
        "cpu_count": os.cpu_count(), "load_average_before": load_before, "rows": rows,
        "note": "machine shared with other jobs: compare before/after within this run only",
    }
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
