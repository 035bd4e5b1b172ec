"""Runs the README's 60-second tour as written (imported by tests/test_docs_commands.py, and run
as a script by a fresh venv's python, so it needs nothing but the project).

    python tests/readme_tour.py WORKDIR     # prints the tour commands' outputs as one JSON list

The bash blocks between `<!-- tour:begin` and `<!-- tour:end -->` in README.md: the first holds
`insight serve`, which becomes a real sidecar child of this interpreter on port 0
(`insight_fleet.process.spawn_sidecar`); the other lines run in a shell, in WORKDIR holding a
copy of `examples/data/`, with the README's default addresses replaced by the child's. The
`insight` on PATH runs them (the one beside this interpreter first).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FENCE = re.compile(r"```(bash|text)\n(.*?)```", re.S)


def tour_blocks(text: str) -> list[list[str]]:
    tour = text[text.index("<!-- tour:begin"):text.index("<!-- tour:end -->")]
    return [[line for line in body.splitlines() if line.strip()] for _, body in FENCE.findall(tour)]


def run_tour(workdir: Path) -> list[str]:
    """Each tour command's stdout, in order; raises if one fails."""
    from insight_fleet.process import spawn_sidecar

    (serve,), commands = tour_blocks(README.read_text())
    argv = shlex.split(serve)
    if argv[:2] != ["insight", "serve"]:
        raise ValueError(f"the tour's first block must start the sidecar, got {serve!r}")
    shutil.copytree(ROOT / "examples" / "data", workdir / "examples" / "data", dirs_exist_ok=True)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    outputs = []
    # `--runtime auto` is the default a user gets; it undoes the suite's INSIGHT_RUNTIME=eager.
    with spawn_sidecar(None, "--runtime", "auto", *argv[2:]) as sidecar:
        for line in commands:
            line = line.replace("127.0.0.1:50051", sidecar.grpc_address)
            line = line.replace("127.0.0.1:9464", f"127.0.0.1:{sidecar.metrics_port}")
            done = subprocess.run(["bash", "-o", "pipefail", "-c", line], cwd=workdir, env=env,
                                  capture_output=True, text=True, timeout=120)
            if done.returncode != 0:
                raise RuntimeError(f"{line}: exit {done.returncode}\n{done.stderr}")
            outputs.append(done.stdout)
    return outputs


if __name__ == "__main__":
    print(json.dumps(run_tour(Path(sys.argv[1]))))
