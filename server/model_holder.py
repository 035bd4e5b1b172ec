"""The model serving now, and its hot reload (SIGHUP or AdminService.ReloadModel).

A reload loads the configured checkpoint into a new `Scorer` beside the old one, warms it up,
and swaps the reference only when that succeeded: a bad file keeps the old model serving and is counted.
Requests already holding the old scorer finish with it (the batcher groups by scorer).
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insight_core.context import StepContext
from insight_core.scoring import Scorer
from insight_server.prometheus import Metrics

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReloadResult:
    reloaded: bool  # False: the old model keeps serving
    version: str  # the version serving after the attempt
    error: str  # why it failed ("" on success)


def checkpoint_loader(runtime: str = "eager",
                      cache_dir: str | Path | None = None) -> Callable[[str | Path], Scorer]:
    """`Scorer.from_checkpoint` with the configured runtime: what the first load and every reload use."""
    return functools.partial(Scorer.from_checkpoint, runtime=runtime, cache_dir=cache_dir)


def warm_up(scorer: Scorer) -> None:
    """Forward passes on dummy steps of a few token counts and batch sizes, so that the first real
    steps do not pay one-off costs (allocator growth, oneDNN primitives, first-call paths)."""
    t0 = time.perf_counter()
    token = np.array([[0.5, 0.5, 1.0, -0.5]], np.float32)  # (1, 4)
    for n_tokens in (8, 16, 64, 256):
        step = scorer.model_input(np.tile(token, (n_tokens, 1)), StepContext())  # (T, input width)
        for batch in (1, 8, 16):
            scorer.step_logits([step] * batch)
    log.info("model warmed up", extra={"version": scorer.version, "runtime": scorer.runtime.name,
                                       "runtime_requested": scorer.runtime.requested,
                                       "runtime_note": scorer.runtime.note,
                                       "runtime_startup_s": round(scorer.runtime.startup_s, 3),
                                       "warm_up_s": round(time.perf_counter() - t0, 3)})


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
