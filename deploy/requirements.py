"""Print the requirements of the project with some extras, one a line, from pyproject.toml alone.

`python deploy/requirements.py pyproject.toml [EXTRA ...]` -> the base dependencies and the
extras' (default: `IMAGE_EXTRAS`, what the image runs: the sidecar and the help desk), the
project's own extras (`insight-sidecar[train]`) expanded. deploy/Dockerfile installs
them before it copies the source, so that a change to the code leaves that layer cached; the image
test (tests/deploy/test_image.py) builds its wheels from the same list. Standard library only.
"""

from __future__ import annotations

import re
import sys
import tomllib

IMAGE_EXTRAS = ["server"]  # `insight serve` and (its extra includes `desk`) `insight desk serve`


def requirements(pyproject: str, extras: list[str]) -> list[str]:
    with open(pyproject, "rb") as f:
        project = tomllib.load(f)["project"]
    optional = project.get("optional-dependencies", {})
    own = re.compile(rf"{re.escape(project['name'])}\s*\[([\w,\s-]+)\]")
    out, todo, seen = list(project.get("dependencies", [])), list(extras), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        for req in optional[extra]:
            if m := own.fullmatch(req.strip()):
                todo += [e.strip() for e in m.group(1).split(",")]
            else:
                out.append(req)
    return sorted(set(out))


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit("usage: requirements.py PYPROJECT [EXTRA ...]")
    print("\n".join(requirements(sys.argv[1], sys.argv[2:] or IMAGE_EXTRAS)))
