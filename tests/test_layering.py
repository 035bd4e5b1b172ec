"""Imports point one way (docs/architecture.md, the package map):

    insight_cli  ->  insight_fleet, insight_server, insight_sim, insight_client, insight_core.research,
                     insight_core
    insight_fleet  ->  insight_server, insight_client, insight_core.research, insight_core
    insight_core.research  ->  insight_core (the runtime)        insight_sim  ->  insight_core.research
    insight_server  ->  insight_core, insight_client (the generated proto; the clients its probe drives)
    insight_client  ->  insight_core.contract, .errors, .logit_stats   insight_sim.demo  ->  insight_client
    insight_desk  ->  insight_core.errors, insight_client.net, .desk_contract (no sidecar, no torch)

Nothing of the product imports insight_fleet (the load generator, the child-process helpers) but
insight_cli (`insight fleet`, `insight demo`): each package's rule below leaves it out. Benchmarks
and tests may use it.

Checked on the source's import statements (ast), function-level imports included. Every module of
insight_core is named in RUNTIME or RESEARCH, so a new module has to be placed on the map.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "insight_core"
RUNTIME = ("errors", "contract", "context", "features", "logit_stats", "model_config", "models",
           "checkpoint", "config_io", "scoring", "runtime", "official", "default_model", "recordings")
RESEARCH = ("records", "datasets", "dataset_writer", "npz_io", "splits", "batches", "train_config",
            "eval_config", "train", "conformal", "baselines", "baseline_runs", "metrics", "ranking_metrics",
            "evalstats", "evaluate", "fold_store", "pipeline", "report", "plots", "synthetic",
            "from_recordings", "lerobot_io", "promote")
# The robot SDK may use these three numpy-only runtime modules and nothing else of the project's
# (logit_stats: the one numpy routine of the token statistics, shared with insight_core.features).
CLIENT_MAY_USE = ("insight_core.contract", "insight_core.errors", "insight_core.logit_stats")
# The help desk (insight_desk) may use these light modules and nothing else of the project's; never
# torch or the sidecar (it runs beside them, with its own database).
DESK_MAY_USE = ("insight_desk", "insight_core.errors", "insight_core.contract", "insight_client.net",
                "insight_client.desk_contract")
# What of the project's the load generator and the child-process helpers may use.
FLEET_MAY_USE = ("insight_fleet", "insight_server", "insight_client", "insight_core")


def imported(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def project(names: set[str]) -> set[str]:
    return {n for n in names if n.split(".")[0].startswith("insight_")}


def under(name: str, *packages: str) -> bool:
    return any(name == p or name.startswith(f"{p}.") for p in packages)


def modules(folder: str) -> list[Path]:
    return sorted(p for p in (ROOT / folder).rglob("*.py") if "proto" not in p.relative_to(ROOT).parts)


def ids(path: Path) -> str:
    return str(path.relative_to(ROOT))


def test_every_core_module_is_on_the_map() -> None:
    assert sorted(p.stem for p in CORE.glob("*.py") if p.stem != "__init__") == sorted(RUNTIME)
    research = sorted(p.stem for p in (CORE / "research").glob("*.py") if p.stem != "__init__")
    assert research == sorted(RESEARCH)


@pytest.mark.parametrize("path", sorted(CORE.glob("*.py")), ids=ids)
def test_runtime_imports_only_the_runtime(path: Path) -> None:
    bad = {n for n in project(imported(path))
           if not under(n, "insight_core") or under(n, "insight_core.research")}
    assert not bad, f"{ids(path)} (runtime) imports {sorted(bad)}"


@pytest.mark.parametrize("path", sorted((CORE / "research").glob("*.py")), ids=ids)
def test_research_imports_only_insight_core(path: Path) -> None:
    bad = {n for n in project(imported(path)) if not under(n, "insight_core")}
    assert not bad, f"{ids(path)} (research) imports {sorted(bad)}"


@pytest.mark.parametrize("path", modules("client"), ids=ids)
def test_robot_sdk_imports_only_itself_and_the_contract(path: Path) -> None:
    bad = {n for n in project(imported(path)) if not under(n, "insight_client", *CLIENT_MAY_USE)}
    assert not bad, f"{ids(path)} (robot SDK) imports {sorted(bad)}"


@pytest.mark.parametrize("path", modules("server"), ids=ids)
def test_server_imports_the_core_and_the_sdk_only(path: Path) -> None:
    names = project(imported(path))
    bad = {n for n in names if not under(n, "insight_server", "insight_client", "insight_core")
           or under(n, "insight_core.research")}
    assert not bad, f"{ids(path)} (sidecar) imports {sorted(bad)}"


@pytest.mark.parametrize("path", modules("fleet"), ids=ids)
def test_fleet_imports_the_sidecar_the_sdk_and_the_core_only(path: Path) -> None:
    bad = {n for n in project(imported(path)) if not under(n, *FLEET_MAY_USE)}
    assert not bad, f"{ids(path)} (fleet) imports {sorted(bad)}"



@pytest.mark.parametrize("path", modules("desk"), ids=ids)
def test_desk_imports_only_light_modules_and_no_torch(path: Path) -> None:
    names = imported(path)
    bad = {n for n in project(names) if not under(n, *DESK_MAY_USE)}
    bad |= {n for n in names if under(n, "torch")}
    assert not bad, f"{ids(path)} (desk) imports {sorted(bad)}"


@pytest.mark.parametrize("path", modules("sim"), ids=ids)
def test_sim_imports_no_server_or_cli_and_only_its_demo_uses_the_sdk(path: Path) -> None:
    names = project(imported(path))
    allowed = ("insight_core", "insight_sim", *(("insight_client",) if "demo" in path.parts else ()))
    bad = {n for n in names if not under(n, *allowed)}
    assert not bad, f"{ids(path)} imports {sorted(bad)}"


def test_the_command_table_names_only_insight_cli_modules() -> None:
    from insight_cli.main import COMMANDS

    assert all(c.module.startswith("insight_cli.") and (ROOT / "insight_cli" / f"{c.module[12:]}.py").exists()
               for c in COMMANDS), [c.module for c in COMMANDS]
    # and no command module is left outside the CLI package
    strays = [ids(p) for folder in ("insight_core", "server", "client", "sim", "fleet", "desk")
              for p in modules(folder) if "def add_parser(" in p.read_text()]
    assert not strays, strays
