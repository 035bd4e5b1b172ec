"""How a `Scorer` runs its model: eager PyTorch (the reference), or an AOTInductor-compiled package.

Runtimes (`RUNTIMES`), chosen once at load:

- `eager`: the `nn.Module` itself; the reference every other runtime is checked against.
- `compiled`: the model exported with `torch.export` (dynamic batch size and token count) and
  compiled ahead of time by AOTInductor into one shared library, float32. Far fewer dispatched
  ops than eager, so much less cold cost at a robot's cadence (docs/runtime.md).
- `bf16`: the same with bfloat16 weights and activations (AMX / AVX-512-BF16); its logits differ
  from eager, so the scorer's version says `+bf16`. Only where the CPU has bf16 support.
- `auto`: `compiled`.

A compiled package is cached on disk (`cache_dir`, default `~/.cache/insight/runtime` or
`$INSIGHT_RUNTIME_CACHE`), keyed by the weights' SHA-256, the model config, the torch version,
the CPU's flags and the runtime; it is built locally, never downloaded. Concurrent loaders (worker
processes) serialise on a lock file, so one compiles and the rest load its result. Every compiled
forward is checked against eager on fixed steps at load; a build, load or parity failure falls
back to eager, logged, with the reason in `Runtime.note`.
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import json
import logging
import math
import os
import shutil
import tempfile
import threading
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from insight_core.errors import InsightError
from insight_core.models import EpisodeScorer, StepScorer, pad_steps

log = logging.getLogger(__name__)

RUNTIMES = ("auto", "eager", "compiled", "bf16")
# Bump when the exported graph or the compile options change: old cached packages stop matching.
PACKAGE_FORMAT = 1
# Largest |logit - eager logit| accepted at load on the parity steps, per dtype.
PARITY_TOLERANCE = {"compiled": 1e-4, "bf16": 0.25}
MAX_BATCH = 4096  # the largest batch a compiled package accepts (larger batches run eager)
RUNNERS = 4  # concurrent calls one loaded package serves without waiting

Forward = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # x (N, T, F), mask (N, T) -> (N,)


@dataclass(frozen=True)
class Runtime:
    """The forward a scorer runs, what was asked for, and why it differs when it does."""

    name: str  # the runtime in use: eager, compiled or bf16
    requested: str  # what the caller asked for
    forward: Forward
    note: str = ""  # why `name` differs from the request ("" when it does not)
    startup_s: float = 0.0  # export + compile (or cache load) + parity check, seconds
    cached: bool = False  # the package came from the on-disk cache

    @property
    def exact(self) -> bool:
        """True when logits match eager to PARITY_TOLERANCE['compiled'] (eager or float32 compiled)."""
        return self.name in ("eager", "compiled")


def default_cache_dir() -> Path:
    env = os.environ.get("INSIGHT_RUNTIME_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "insight" / "runtime"


def _cpuinfo(field: str) -> str | None:
    """The first `field` line's value in Linux /proc/cpuinfo, or None."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(field):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_flags() -> str:
    """The CPU's feature flags (Linux /proc/cpuinfo), or the machine name where there is none."""
    flags = _cpuinfo("flags")
    return " ".join(sorted(flags.split())) if flags is not None else os.uname().machine


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), or the machine name where there is none."""
    return _cpuinfo("model name") or os.uname().machine


def has_bf16() -> bool:
    flags = cpu_flags().split()
    return "amx_bf16" in flags or "avx512_bf16" in flags


def load_runtime(model: StepScorer | EpisodeScorer, weights_sha: str, runtime: str = "eager",
                 cache_dir: str | Path | None = None) -> Runtime:
    """The forward for `runtime` (one of RUNTIMES); falls back to eager, logged, when it cannot."""
    if runtime not in RUNTIMES:
        raise InsightError("runtime", f"one of {list(RUNTIMES)}", runtime)
    eager = _eager_forward(model)
    if runtime == "eager":
        return Runtime("eager", runtime, eager)
    variant = "compiled" if runtime == "auto" else runtime
    if variant == "bf16" and not has_bf16():
        return _fallback(runtime, eager, "this CPU has no bf16 support (amx_bf16 or avx512_bf16)", 0.0)
    t0 = time.perf_counter()
    try:
        path, cached = _package(model, weights_sha, variant, Path(cache_dir or default_cache_dir()))
        forward = _compiled_forward(path, eager, model.config.max_positions)
        delta = parity_delta(forward, eager, model.config.input_width)
    except Exception as e:  # no compiler, export or load failure: the eager model still serves
        return _fallback(runtime, eager, f"{variant} runtime failed: {type(e).__name__}: {e}",
                         time.perf_counter() - t0)
    if not delta <= PARITY_TOLERANCE[variant]:
        return _fallback(runtime, eager, f"{variant} runtime differs from eager by {delta:.3g} "
                         f"(tolerance {PARITY_TOLERANCE[variant]}) on the parity steps",
                         time.perf_counter() - t0)
    startup = time.perf_counter() - t0
    log.info("model runtime ready", extra={"runtime": variant, "requested": runtime, "cached": cached,
                                           "startup_s": round(startup, 3), "parity_delta": delta})
    return Runtime(variant, runtime, forward, startup_s=startup, cached=cached)


def parity_steps(n_features: int) -> list[np.ndarray]:
    """Fixed steps of several lengths, scored alone and batched by the load-time parity check."""
    rng = np.random.default_rng(20261215)
    return [rng.normal(0.0, 1.0, size=(t, n_features)).astype(np.float32) for t in (1, 7, 64, 64, 200)]


def parity_delta(forward: Forward, eager: Forward, n_features: int) -> float:
    """max |forward - eager| over the parity steps, each alone and all in one padded batch."""
    steps = parity_steps(n_features)
    worst = 0.0
    for batch in [[s] for s in steps] + [steps]:
        x, mask = pad_steps(batch, n_features)
        delta = float((forward(x, mask) - eager(x, mask)).abs().max())
        worst = max(worst, delta if math.isfinite(delta) else math.inf)  # NaN must fail the check
    return worst


def _fallback(requested: str, eager: Forward, why: str, spent: float) -> Runtime:
    log.warning("compiled model runtime unavailable; serving the eager model",
                extra={"requested": requested, "error": why})
    return Runtime("eager", requested, eager, note=why, startup_s=spent)


def _eager_forward(model: StepScorer | EpisodeScorer) -> Forward:
    def forward(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return model.step_logits(x, mask)
    return forward


def _compiled_forward(path: Path, eager: Forward, max_tokens: int) -> Forward:
    # The package's shared library, called through AOTInductor's C ABI with ctypes, which drops
    # the GIL for the call. torch's own loader (AOTIModelPackageLoader.run / boxed_run) holds the
    # GIL for the whole forward pass: the event loop then stood still while the model thread
    # scored, nothing queued behind a pass, and every batch held one step (docs/runtime.md).
    # torch._inductor.aoti_load_package would also import Inductor (seconds) and probe the CPU's
    # vector ISA by compiling test programs (seconds more), which the cache key already covers.
    container = _Container(path)

    def forward(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if x.shape[0] > MAX_BATCH or x.shape[1] > max_tokens:
            return eager(x, mask)  # outside the exported shape range
        return container.run(x.contiguous(), mask.contiguous())
    return forward


class _Container:
    """One AOTInductor model container: RUNNERS model instances sharing the weights; each call
    takes a free one (the container is thread-safe), so threads score in parallel as with eager."""

    def __init__(self, package: Path):
        with zipfile.ZipFile(package) as z:
            names = [n for n in z.namelist() if n.endswith(".wrapper.so")]
            if len(names) != 1:
                raise RuntimeError(f"{package.name}: expected one compiled model library, got {len(names)}")
            self._lib = _library(z, names[0])
        handle = ctypes.c_void_p()
        self._check(self._lib.AOTInductorModelContainerCreateWithDevice(
            ctypes.byref(handle), ctypes.c_size_t(RUNNERS), b"cpu", None), "create")
        self._handle = handle
        outputs = ctypes.c_size_t()
        self._check(self._lib.AOTInductorModelContainerGetNumOutputs(handle, ctypes.byref(outputs)),
                    "outputs")
        if outputs.value != 1:
            raise RuntimeError(f"{package.name}: expected one output (step logits), got {outputs.value}")
        self._run = self._lib.AOTInductorModelContainerRun
        self._run.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_void_p), ctypes.c_size_t,
                              ctypes.POINTER(ctypes.c_void_p), ctypes.c_size_t, ctypes.c_void_p,
                              ctypes.c_void_p]

    @staticmethod
    def _check(code: int, what: str) -> None:
        if code != 0:
            raise RuntimeError(f"AOTInductor model container {what} failed (error {code})")

    def run(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        # New tensor handles the call takes over; the output handle is ours, and becomes a tensor.
        inputs = (ctypes.c_void_p * 2)(*(_capsule_pointer(c, None) for c in
                                         torch._C._aoti.unsafe_alloc_void_ptrs_from_tensors([x, mask])))
        output = (ctypes.c_void_p * 1)()
        self._check(self._run(self._handle, inputs, 2, output, 1, None, None), "run")
        logits = _new_capsule(output[0], None, None)
        return torch._C._aoti.alloc_tensors_by_stealing_from_void_ptrs([logits])[0]

    def __del__(self) -> None:
        if getattr(self, "_handle", None):
            self._lib.AOTInductorModelContainerDelete(self._handle)


# Loaded libraries by the SHA-256 of their bytes. A library is never unloaded (ctypes offers no
# unload), so loading the same package
# again (a reload of unchanged weights, a second runtime of one model) must reuse it: a fresh copy
# on every reload cost its size (2.4 MiB for the shipped model) for the life of the process
# (bench/soak.py). Every container made from one library has its own model instances.
_LIBRARIES: dict[str, ctypes.CDLL] = {}
_LIBRARIES_LOCK = threading.Lock()


def _library(z: zipfile.ZipFile, name: str) -> ctypes.CDLL:
    """The package's shared library, loaded once per process for each distinct library."""
    with z.open(name) as src:
        digest = hashlib.file_digest(src, "sha256").hexdigest()
    with _LIBRARIES_LOCK:
        lib = _LIBRARIES.get(digest)
        if lib is None:
            lib = _LIBRARIES[digest] = _load_library(z, name)
        return lib


def _load_library(z: zipfile.ZipFile, name: str) -> ctypes.CDLL:
    """The package's shared library, loaded from an anonymous in-memory file where Linux has one:
    nothing is written to disk, so a read-only root and a `noexec` /tmp (Docker's `--tmpfs`
    default) do not matter. Elsewhere (or where memfd exec is refused) from a temporary folder."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create(Path(name).name)
        try:
            with z.open(name) as src, os.fdopen(os.dup(fd), "wb") as dst:
                shutil.copyfileobj(src, dst)
            # The fd stays open as long as the process, as the library stays mapped (ctypes never
            # unloads one): dlopen knows a library by its path, which must never name another.
            return ctypes.CDLL(f"/proc/self/fd/{fd}")
        except OSError:
            os.close(fd)  # no /proc, or vm.memfd_noexec: the temporary folder below
    with tempfile.TemporaryDirectory(prefix="insight-aoti-") as tmp:
        # Loaded, the library no longer needs its file: the folder goes, the mapping stays.
        return ctypes.CDLL(z.extract(name, tmp))


# torch hands tensor handles over as unnamed PyCapsules; the C ABI wants the raw pointers.
_capsule_pointer = ctypes.pythonapi.PyCapsule_GetPointer
_capsule_pointer.restype = ctypes.c_void_p
_capsule_pointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
_new_capsule = ctypes.pythonapi.PyCapsule_New
_new_capsule.restype = ctypes.py_object
_new_capsule.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p]


class _StepLogits(torch.nn.Module):
    """What gets exported: float32 features in, float32 step logits out, the model in `dtype`."""

    def __init__(self, model: StepScorer | EpisodeScorer, dtype: torch.dtype):
        super().__init__()
        self.model = model
        self.dtype = dtype

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.model.step_logits(x.to(self.dtype), mask).float()  # (N,)


def package_key(model: StepScorer | EpisodeScorer, weights_sha: str, variant: str) -> str:
    """Everything a compiled package depends on, hashed: weights, config, torch, CPU, runtime."""
    parts = {"weights": weights_sha, "config": asdict(model.config), "torch": torch.__version__,
             "cpu": cpu_flags(), "runtime": variant, "format": PACKAGE_FORMAT}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def _package(model: StepScorer | EpisodeScorer, weights_sha: str, variant: str,
             cache_dir: Path) -> tuple[Path, bool]:
    """The cached package for this model and variant, built first if missing; (path, was cached)."""
    path = cache_dir / f"{model.config.kind}-{variant}-{package_key(model, weights_sha, variant)[:24]}.pt2"
    if path.is_file():  # complete (renamed into place whole): no lock, so a read-only cache serves too
        return path, True
    cache_dir.mkdir(parents=True, exist_ok=True)
    with (cache_dir / f"{path.name}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be compiling the same package
        if path.is_file():
            return path, True
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.pt2")  # AOTInductor wants .pt2
        try:
            _compile(model, variant, tmp)
            os.replace(tmp, path)  # readers never see a half-written package
        finally:
            tmp.unlink(missing_ok=True)
    return path, False


def _compile(model: StepScorer | EpisodeScorer, variant: str, out: Path) -> None:
    import copy

    dtype = torch.bfloat16 if variant == "bf16" else torch.float32
    wrapper = _StepLogits(copy.deepcopy(model).to(dtype).eval(), dtype)
    x, mask = pad_steps(parity_steps(model.config.input_width)[2:4], model.config.input_width)  # (2, 64, F)
    n = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    t = torch.export.Dim("tokens", min=1, max=model.config.max_positions)
    with torch.inference_mode():
        exported = torch.export.export(wrapper, (x, mask), dynamic_shapes=({0: n, 1: t}, {0: n, 1: t}))
    from torch._inductor import aoti_compile_and_package  # only to build: importing Inductor takes seconds

    # freezing: weights become constants, so Inductor prepacks them for oneDNN (AMX for bf16).
    aoti_compile_and_package(exported, package_path=str(out), inductor_configs={"freezing": True})
