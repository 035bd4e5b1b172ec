"""Imports point one way (docs/architecture.md): the runtime never needs the research pipeline.

Checked on the source's import statements (ast), function-level imports included. The two lists
are the proposed `insight_core` / `insight_core.research` split; a module in neither is not checked.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[1] / "insight_core"
RUNTIME = ("errors", "contract", "features", "features_torch", "model_config", "models", "checkpoint",
           "config_io", "scoring", "runtime", "official", "default_model", "recordings")
RESEARCH = ("records", "datasets", "dataset_writer", "npz_io", "splits", "batches", "train_config",
            "eval_config", "train", "conformal", "metrics", "evalstats", "evaluate", "pipeline", "report",
            "plots", "synthetic",
            "from_recordings", "lerobot_io", "promote")
OTHER_PACKAGES = ("insight_server", "insight_client", "insight_sim")


def imported(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


@pytest.mark.parametrize("module", [m for m in RUNTIME if (CORE / f"{m}.py").exists()])
def test_runtime_imports_no_research_module(module: str) -> None:
    bad = {n for n in imported(CORE / f"{module}.py")
           if n.removeprefix("insight_core.") in RESEARCH and n.startswith("insight_core.")}
    assert not bad, f"insight_core.{module} imports research modules {sorted(bad)}"


@pytest.mark.parametrize("path", sorted(CORE.glob("*.py")), ids=lambda p: p.stem)
def test_core_library_imports_no_other_project_package(path: Path) -> None:
    bad = {n for n in imported(path) if n.split(".")[0] in OTHER_PACKAGES}
    assert not bad, f"insight_core.{path.stem} imports {sorted(bad)}"
