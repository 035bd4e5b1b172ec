"""Suite-wide settings.

Sidecars started by tests (`insight serve` subprocesses and `load_config`) serve the eager model
unless a test asks for another runtime: most tests make a fresh checkpoint, and compiling each one
(AOTInductor, about 45 s on two cores) would dominate the suite. The compiled runtime has its own
tests (tests/core/test_runtime.py) and the README tour serves the shipped model with the default
runtime (`auto`).

`--heavy` adds the tests marked `heavy`, the share CI runs and a developer's default run skips
(saying so): they build large virtual environments of real packages once, under
~/.cache/insight-tests/ (LeRobot 0.4.4 with its own torch, about 8.5 GB; a fresh venv set up with
the README's own commands, about 1.5 GB) or the container image, build the simulator benchmark,
or load both cores for minutes (fifty robots, the scale-out replicas). `.ci/run` passes it.
"""

import os

import pytest

os.environ.setdefault("INSIGHT_RUNTIME", "eager")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--heavy", action="store_true",
                     help="also run the heavy tests: venvs, the image, long load runs (what CI runs)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--heavy"):
        return
    skip = pytest.mark.skip(reason="heavy (a large venv or image, a simulator build or a long load run): "
                                   "run with --heavy, as CI does")
    for item in items:
        if "heavy" in item.keywords:
            item.add_marker(skip)
