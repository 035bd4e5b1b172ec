"""The model serving now, and its hot reload (SIGHUP or AdminService.ReloadModel).

A reload loads the configured checkpoint into a new `Scorer` beside the old one, warms it up,
and swaps the reference only when that succeeded: a bad file keeps the old model serving and is counted.
Requests already holding the old scorer finish with it (the batcher groups by scorer).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insight_core.scoring import Scorer
from insight_server.metrics import Metrics

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReloadResult:
    reloaded: bool  # False: the old model keeps serving
    version: str  # the version serving after the attempt
    error: str  # why it failed ("" on success)


def warm_up(scorer: Scorer) -> None:
    """One forward pass on a dummy step, so the first real step does not pay torch's first-call cost."""
    step = np.tile(np.array([[0.5, 0.5, 1.0, -0.5]], np.float32), (16, 1))  # (16, 4)
    scorer.step_logits([step])


class ModelHolder:
    """Holds the current `Scorer`; `reload()` re-reads `path`."""

    def __init__(self, scorer: Scorer, path: str | Path | None, metrics: Metrics,
                 loader: Callable[[str | Path], Scorer] = Scorer.from_checkpoint):
        self._scorer = scorer
        self._path = path
        self._metrics = metrics
        self._loader = loader
        self._lock = threading.Lock()
        warm_up(scorer)
        metrics.set_model(scorer.version, scorer.kind)

    @property
    def current(self) -> Scorer:
        return self._scorer

    def reload(self) -> ReloadResult:
        with self._lock:
            if self._path is None:
                return self._failed("no checkpoint path configured to reload from")
            try:
                new = self._loader(self._path)
                warm_up(new)
            except Exception as e:  # any bad file: keep serving the old model
                return self._failed(f"{self._path}: {e}")
            old, self._scorer = self._scorer, new
        self._metrics.set_model(new.version, new.kind)
        self._metrics.reloads.labels("ok").inc()
        log.info("model reloaded", extra={"old_version": old.version, "version": new.version})
        return ReloadResult(True, new.version, "")

    def _failed(self, why: str) -> ReloadResult:
        self._metrics.reloads.labels("failure").inc()
        log.error("model reload failed; the old model keeps serving",
                  extra={"error": why, "version": self._scorer.version})
        return ReloadResult(False, self._scorer.version, why)
