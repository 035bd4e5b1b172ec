"""Model runtimes (insight_core.runtime): the AOTInductor package against the eager reference.

The float32 package is compiled once for the module (tens of seconds) into a temporary cache.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from prometheus_client import CollectorRegistry

from insight_core.checkpoint import read_meta
from insight_core.context import StepContext, model_inputs
from insight_core.default_model import DEFAULT_CHECKPOINT
from insight_core.errors import InsightError
from insight_core.features import features_from_topk
from insight_core.research.synthetic import synthetic_features
from insight_core.runtime import PARITY_TOLERANCE, RUNTIMES, has_bf16, package_key, parity_delta
from insight_core.scoring import Scorer
from insight_server.batcher import MicroBatcher, Ready
from insight_server.prometheus import Metrics

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def eager() -> Scorer:
    return Scorer.from_checkpoint(DEFAULT_CHECKPOINT)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("runtime-cache")


@pytest.fixture(scope="module")
def compiled(cache: Path) -> Scorer:
    scorer = Scorer.from_checkpoint(DEFAULT_CHECKPOINT, runtime="compiled", cache_dir=cache)
    assert scorer.runtime.name == "compiled", scorer.runtime.note
    return scorer


SHIPPED = read_meta(DEFAULT_CHECKPOINT)[0].model  # what the shipped model reads: its context, its width


def _dataset_steps() -> list[np.ndarray]:
    """The shipped model's inputs for synthetic steps as the fixture datasets draw them (1-100
    tokens, good to bad), read as one episode."""
    rng = np.random.default_rng(7)
    steps = [synthetic_features(rng, int(rng.integers(1, 101)), float(rng.uniform(0, 1.5)))
             for _ in range(80)]
    return model_inputs(steps, SHIPPED.context)


def test_compiled_matches_eager_alone_and_in_padded_batches(eager: Scorer, compiled: Scorer) -> None:
    steps = _dataset_steps()
    assert len(steps) > 50 and len({s.shape[0] for s in steps}) > 5
    alone = np.array([compiled.step_logits([s])[0] for s in steps])
    reference = np.array([eager.step_logits([s])[0] for s in steps])
    assert np.abs(alone - reference).max() <= 1e-4
    for size in (8, 16, 33):
        batch = steps[:size]
        assert np.abs(compiled.step_logits(batch) - eager.step_logits(batch)).max() <= 1e-4
    long = [np.tile(steps[0], (20, 1))[:256]]  # 256 tokens: the contract's longest step
    assert np.abs(compiled.step_logits(long) - eager.step_logits(long)).max() <= 1e-4


def test_threads_scoring_at_once_get_their_own_logits(eager: Scorer, compiled: Scorer) -> None:
    steps = _dataset_steps()
    batches = [steps[i:i + 1 + i % 7] for i in range(48)]  # 1 to 7 steps, mixed lengths
    reference = [eager.step_logits(b) for b in batches]
    worst: list[float] = []

    def score(offset: int) -> None:
        for _ in range(10):
            for i in range(offset, len(batches), 6):
                worst.append(float(np.abs(compiled.step_logits(batches[i]) - reference[i]).max()))

    threads = [threading.Thread(target=score, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(worst) == 480 and max(worst) <= 1e-4


def test_a_busy_fleet_is_batched_on_the_compiled_model(compiled: Scorer) -> None:
    # The serving loop computes the next steps' features while the model thread scores a batch.
    # A compiled forward that held the GIL (torch's own package loader does) froze the loop for
    # the pass: the model thread took each step as it came, and every batch held one step.
    sizes: list[int] = []

    class Recording:  # the compiled scorer, recording the size of each forward pass
        def step_logits(self, steps: list[np.ndarray]) -> np.ndarray:
            sizes.append(len(steps))
            return compiled.step_logits(steps)

    rng = np.random.default_rng(3)
    top_k = -np.sort(-rng.normal(0.0, 3.0, (64, 30)), axis=1)  # one robot's 64-token payload
    batcher = MicroBatcher(Metrics(CollectorRegistry()), max_batch=16, max_queue=64, inline_gap_s=0.0)
    scorer = Recording()

    async def robot(name: str) -> None:
        for _ in range(15):
            features = features_from_topk(top_k, compiled.contract).values  # as the servicer does
            features = compiled.model_input(features, StepContext())  # an episode's first step
            await batcher.score_async(scorer, Ready(features), time.monotonic() + 60.0, name)

    async def fleet() -> None:
        await asyncio.gather(*(robot(f"r{i}") for i in range(32)))

    asyncio.run(fleet())
    batcher.stop()
    assert sum(sizes) == 32 * 15
    assert sum(sizes) / len(sizes) > 4, sizes


def test_compiled_matches_eager_on_meta_world_steps(tmp_path: Path, eager: Scorer, compiled: Scorer) -> None:
    """Real rollout steps of all three settings, from the benchmark builder's tiny preset."""
    pytest.importorskip("metaworld", reason="the sim extra is not installed")
    from insight_cli.main import main
    from insight_core.research.datasets import read_dataset

    assert main(["sim", "build", "--out", str(tmp_path / "small"), "--small", "--quiet"]) == 0
    for setting in ("in_distribution", "shift", "ood"):
        ds = read_dataset(tmp_path / "small" / "datasets" / setting)
        episodes = ([s.features for s in ep.steps] for ep in ds.episodes)
        steps = [x for ep in episodes for x in model_inputs(ep, SHIPPED.context)]
        assert steps
        alone = np.array([compiled.step_logits([s])[0] for s in steps])
        assert np.abs(alone - eager.step_logits(steps)).max() <= 1e-4, setting
        assert np.abs(compiled.step_logits(steps) - eager.step_logits(steps)).max() <= 1e-4, setting


def test_compiled_keeps_the_version_and_reports_what_it_runs(eager: Scorer, compiled: Scorer) -> None:
    assert compiled.version == eager.version  # float32 matches eager: same decisions
    assert compiled.runtime.requested == "compiled" and compiled.runtime.note == ""
    assert eager.runtime.name == "eager"


def test_second_load_comes_from_the_cache(cache: Path, compiled: Scorer) -> None:
    again = Scorer.from_checkpoint(DEFAULT_CHECKPOINT, runtime="auto", cache_dir=cache)
    assert again.runtime.name == "compiled" and again.runtime.cached
    steps = _dataset_steps()[:16]
    np.testing.assert_array_equal(again.step_logits(steps), compiled.step_logits(steps))


def _loaded_model_libraries() -> set[str]:
    """The inodes of the compiled model libraries mapped into this process (Linux)."""
    maps = Path("/proc/self/maps").read_text().splitlines()
    return {line.split()[4] for line in maps if ".wrapper.so" in line}


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs Linux /proc")
def test_loading_the_same_package_again_reuses_its_library(cache: Path, compiled: Scorer) -> None:
    # A reload of unchanged weights used to copy and dlopen the library again, never unloaded:
    # 2.4 MiB a reload for the life of a worker (bench/soak.py).
    steps = _dataset_steps()[:16]
    reference = compiled.step_logits(steps)
    before = _loaded_model_libraries()
    assert len(before) >= 1
    for _ in range(4):
        again = Scorer.from_checkpoint(DEFAULT_CHECKPOINT, runtime="compiled", cache_dir=cache)
        assert again.runtime.name == "compiled"
        np.testing.assert_array_equal(again.step_logits(steps), reference)  # its own container
        del again
        gc.collect()  # the container is deleted; the library it came from stays for the next
    assert _loaded_model_libraries() == before
    np.testing.assert_array_equal(compiled.step_logits(steps), reference)


def test_worker_processes_starting_together_compile_once(tmp_path: Path) -> None:
    code = ("import sys; from insight_core.scoring import Scorer\n"
            f"s = Scorer.from_checkpoint({str(DEFAULT_CHECKPOINT)!r}, runtime='compiled',"
            " cache_dir=sys.argv[1])\n"
            "print(s.runtime.name, s.runtime.cached)")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = sorted(p.communicate(timeout=600)[0].split()[-2:] for p in procs)
    assert outs == [["compiled", "False"], ["compiled", "True"]]  # one built it, the other loaded it
    assert len(list(tmp_path.glob("*.pt2"))) == 1


def test_a_broken_package_falls_back_to_eager_logged(
        tmp_path: Path, eager: Scorer, caplog: pytest.LogCaptureFixture) -> None:
    key = package_key(eager.model, _weights_sha(), "compiled")
    (tmp_path / f"strong-compiled-{key[:24]}.pt2").write_bytes(b"not a package")  # a corrupt cache entry
    with caplog.at_level(logging.WARNING, logger="insight_core.runtime"):
        scorer = Scorer.from_checkpoint(DEFAULT_CHECKPOINT, runtime="compiled", cache_dir=tmp_path)
    assert scorer.runtime.name == "eager" and scorer.runtime.requested == "compiled"
    assert "compiled runtime failed" in scorer.runtime.note
    assert any("serving the eager model" in r.getMessage() for r in caplog.records)
    steps = _dataset_steps()[:8]
    np.testing.assert_array_equal(scorer.step_logits(steps), eager.step_logits(steps))
    assert scorer.version == eager.version


def test_the_sidecar_loads_and_reloads_with_the_configured_runtime(cache: Path, compiled: Scorer) -> None:
    from prometheus_client import CollectorRegistry

    from insight_server.model_holder import ModelHolder, checkpoint_loader
    from insight_server.prometheus import Metrics

    loader = checkpoint_loader("compiled", cache)
    holder = ModelHolder(loader(DEFAULT_CHECKPOINT), DEFAULT_CHECKPOINT, Metrics(CollectorRegistry()), loader)
    first = holder.current
    result = holder.reload()
    assert result.reloaded and holder.current is not first
    assert holder.current.runtime.name == "compiled" and holder.current.runtime.cached
    assert result.version == compiled.version


def test_the_parity_check_fails_a_forward_that_gives_nan(eager: Scorer) -> None:
    def nan_forward(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return torch.full((x.shape[0],), float("nan"))

    width = eager.meta.model.input_width
    assert parity_delta(nan_forward, eager.runtime.forward, width) == float("inf")
    assert parity_delta(eager.runtime.forward, eager.runtime.forward, width) == 0.0


def test_an_unknown_runtime_is_refused_naming_the_field() -> None:
    with pytest.raises(InsightError, match=r"^runtime: expected one of .*'compiled'.*, got fast$"):
        Scorer.from_checkpoint(DEFAULT_CHECKPOINT, runtime="fast")


def test_serve_config_offers_the_same_runtimes() -> None:
    from insight_server.config import RUNTIMES as SERVE_RUNTIMES
    from insight_server.config import ServeConfig

    assert SERVE_RUNTIMES == RUNTIMES
    assert ServeConfig().runtime == "auto"
    with pytest.raises(InsightError, match="^runtime: "):
        ServeConfig(runtime="int4")


@pytest.mark.skipif(not has_bf16(), reason="this CPU has no bf16 support")
def test_bf16_is_close_and_says_so_in_its_version(tmp_path: Path, eager: Scorer) -> None:
    scorer = Scorer.from_checkpoint(DEFAULT_CHECKPOINT, runtime="bf16", cache_dir=tmp_path)
    assert scorer.runtime.name == "bf16", scorer.runtime.note
    assert scorer.version == eager.version + "+bf16"
    steps = _dataset_steps()
    delta = np.abs(scorer.step_logits(steps) - eager.step_logits(steps)).max()
    assert 0 < delta <= PARITY_TOLERANCE["bf16"]


def _weights_sha() -> str:
    from insight_core.checkpoint import read_meta

    return read_meta(DEFAULT_CHECKPOINT)[1]
