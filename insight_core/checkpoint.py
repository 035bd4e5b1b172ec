"""Checkpoints without pickle: a folder with `model.safetensors` and `insight.json`.

`insight.json` holds the format version, the model config, the feature contract, the decision
threshold (and whether it applies to the logit or the probability), provenance, and the SHA-256
of the weights. Loading validates all of it and never unpickles.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

import insight_core
from insight_core.config_io import from_dict, to_dict
from insight_core.contract import FeatureContract
from insight_core.errors import CheckpointError, InsightError
from insight_core.models import EpisodeScorer, ModelConfig, StepScorer, build_model

FORMAT = "insight-checkpoint"
FORMAT_VERSION = 1
META_FILE = "insight.json"
WEIGHTS_FILE = "model.safetensors"
THRESHOLD_SPACES = ("probability", "logit")
# Why a step lies outside a model card's token_range (`Provenance.out_of_range`).
OUT_OF_RANGE_REASONS = ("fewer_tokens", "more_tokens")


@dataclass(frozen=True)
class Threshold:
    """A step asks for help when its score reaches `value` in the given space."""

    # The cut-off: help iff score >= value.
    value: float = 0.5
    # "probability" (sigmoid of the logit) or "logit" (the official release uses logit >= 0.5).
    applies_to: str = "probability"

    def __post_init__(self) -> None:
        if self.applies_to not in THRESHOLD_SPACES:
            raise InsightError("applies_to", f"one of {list(THRESHOLD_SPACES)}", self.applies_to)
        v = self.value
        if not isinstance(v, int | float) or isinstance(v, bool) or not np.isfinite(v):
            raise InsightError("value", "a finite number", v)
        if self.applies_to == "probability" and not 0 < v < 1:
            raise InsightError("value", "a probability in (0, 1)", v)

    def decide(self, logits: np.ndarray) -> np.ndarray:
        """Help decisions (bool) for step logits; a NaN or infinite logit is never "no help"."""
        logits = np.asarray(logits, dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            score = logits if self.applies_to == "logit" else 1.0 / (1.0 + np.exp(-logits))
            return (score >= self.value) | ~np.isfinite(logits)


@dataclass(frozen=True)
class Provenance:
    """Where a checkpoint came from."""

    # How it was made: "train", "import-official:<file>", ...
    source: str = "unknown"
    # The data it was trained on (a path or a dataset id), if known.
    data: str | None = None
    # Random seed of training, if known.
    seed: int | None = None
    # UTC time of writing, ISO 8601.
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    # insight_core version that wrote it.
    code_version: str = insight_core.__version__
    # Fewest and most scored tokens per step (feature rows, after the contract's trim) among the
    # training steps, if known: the range the model has seen. The sidecar counts steps outside it
    # (`insight_out_of_range_steps_total`); they are still scored.
    token_range: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        r = self.token_range
        if r is None:
            return
        ints = isinstance(r, list | tuple) and len(r) == 2 and all(
            isinstance(v, int) and not isinstance(v, bool) for v in r)
        if not ints or not 0 <= r[0] <= r[1]:
            raise InsightError("token_range", "[fewest, most] tokens per step, 0 <= fewest <= most", r)
        object.__setattr__(self, "token_range", (r[0], r[1]))

    def out_of_range(self, n_tokens: int) -> str | None:
        """"fewer_tokens" or "more_tokens" when a step of `n_tokens` scored tokens lies outside
        `token_range`, else None (also when the range is unknown)."""
        if self.token_range is None:
            return None
        fewer, more = OUT_OF_RANGE_REASONS
        if n_tokens < self.token_range[0]:
            return fewer
        return more if n_tokens > self.token_range[1] else None


@dataclass(frozen=True)
class CheckpointMeta:
    """Everything in `insight.json` except the bookkeeping fields."""

    model: ModelConfig
    contract: FeatureContract = FeatureContract()
    threshold: Threshold = Threshold()
    provenance: Provenance = field(default_factory=Provenance)

    def __post_init__(self) -> None:
        if self.contract.n_features != self.model.n_features:
            raise InsightError(
                "model.n_features", f"{self.contract.n_features} (the contract's)", self.model.n_features
            )
        if self.contract.max_tokens > self.model.max_positions:
            raise InsightError(
                "contract.max_tokens",
                f"<= model.max_positions = {self.model.max_positions}",
                self.contract.max_tokens,
            )


# Sizes `insight.json` may ask for, checked before anything is allocated (a checkpoint is data
# from disk: `max_positions: 50000000` must fail the load, not exhaust the machine's memory).
MAX_DIMS = {"d_model": 4096, "n_heads": 64, "n_layers": 48, "d_ff": 65536, "pool_hidden": 4096,
            "head_hidden": 4096, "max_positions": 65536}
# Largest model (parameters and buffers, float32) a checkpoint may describe.
MAX_MODEL_BYTES = 1 << 30


def model_bytes(config: ModelConfig) -> int:
    """The float32 bytes of the state dict `build_model(config)` allocates (both kinds)."""
    d, f, ff, p = config.d_model, config.input_width, config.d_ff, config.max_positions
    layer = (3 * d * d + 3 * d) + (d * d + d) + (d * ff + ff) + (ff * d + d) + 4 * d
    encoder = (f * d + d) + p * d + config.n_layers * layer + (d * config.pool_hidden + config.pool_hidden)
    encoder += config.pool_hidden
    head = d * config.head_hidden + config.head_hidden + config.head_hidden + 1
    return 4 * (encoder + head)


def check_model_size(config: ModelConfig, where: str) -> None:
    """Refuse a config whose sizes exceed MAX_DIMS or MAX_MODEL_BYTES (nothing allocated yet)."""
    for name, limit in MAX_DIMS.items():
        value = getattr(config, name)
        if value > limit:
            raise CheckpointError(f"{where}.{name}", f"at most {limit}", value)
    n = model_bytes(config)
    if n > MAX_MODEL_BYTES:
        raise CheckpointError(where, f"a model of at most {MAX_MODEL_BYTES} bytes of float32 weights",
                              f"{n} bytes")


# Model options added after format_version 1, with the value every earlier checkpoint has: written
# (and hashed into the model version) only when they differ, so an earlier model's insight.json
# and version stay what they were.
LATER_MODEL_OPTIONS = {"context": "none"}


def model_doc(config: ModelConfig) -> dict:
    """The model config as insight.json holds it."""
    doc = to_dict(config)
    return {k: v for k, v in doc.items() if LATER_MODEL_OPTIONS.get(k, object()) != v}


def model_version(meta: CheckpointMeta, weights_sha256: str, variant: str = "") -> str:
    """`<kind>-<12 hex>[+variant]`: a hash of everything that changes decisions: the weights, the
    model config, the feature contract and the threshold (not provenance). `variant` names a
    runtime that scores differently from the float32 reference (e.g. "bf16"), appended as `+bf16`."""
    doc = {"weights_sha256": weights_sha256, "model": model_doc(meta.model),
           "contract": to_dict(meta.contract), "threshold": to_dict(meta.threshold)}
    digest = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]
    return f"{meta.model.kind}-{digest}" + (f"+{variant}" if variant else "")


def _sha256(path: Path) -> str:
    with path.open("rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def save_checkpoint(path: str | Path, model: StepScorer | EpisodeScorer, meta: CheckpointMeta) -> Path:
    """Write `model` and `meta` to the folder `path` (created); returns the folder."""
    if model.config != meta.model:
        raise InsightError("meta.model", f"the model's own config {model.config}", meta.model)
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    weights = out / WEIGHTS_FILE
    state = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(weights), metadata={"format": FORMAT})
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "weights_sha256": _sha256(weights),
        "model": model_doc(meta.model),
        "contract": to_dict(meta.contract),
        "threshold": to_dict(meta.threshold),
        "provenance": to_dict(meta.provenance),
    }
    (out / META_FILE).write_text(json.dumps(doc, indent=2) + "\n")
    return out


def read_meta(path: str | Path) -> tuple[CheckpointMeta, str]:
    """Parse and validate `insight.json`; returns the metadata and the weights' SHA-256."""
    folder = Path(path)
    meta_path = folder / META_FILE
    if not meta_path.is_file():
        raise CheckpointError("checkpoint", f"a folder holding {META_FILE} and {WEIGHTS_FILE}", str(folder))
    try:
        doc = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(META_FILE, "valid JSON", str(e)) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise CheckpointError(f"{META_FILE}.format", repr(FORMAT), got)
    if doc.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{META_FILE}.format_version", FORMAT_VERSION, doc.get("format_version"))
    sha = doc.get("weights_sha256")
    if not isinstance(sha, str) or len(sha) != 64:
        raise CheckpointError(f"{META_FILE}.weights_sha256", "a hex SHA-256", sha)
    known = {"format", "format_version", "weights_sha256", "model", "contract", "threshold", "provenance"}
    if set(doc) - known:
        raise CheckpointError(META_FILE, f"only the keys {sorted(known)}", sorted(set(doc) - known))
    if "model" not in doc:
        raise CheckpointError(f"{META_FILE}.model", "the model config", "nothing")
    try:
        meta = CheckpointMeta(
            model=from_dict(ModelConfig, doc["model"], "model"),
            contract=from_dict(FeatureContract, doc.get("contract", {}), "contract"),
            threshold=from_dict(Threshold, doc.get("threshold", {}), "threshold"),
            provenance=from_dict(Provenance, doc.get("provenance", {}), "provenance"),
        )
    except InsightError as e:
        raise CheckpointError(f"{META_FILE}.{e.field}", e.expected, e.got) from None
    check_model_size(meta.model, f"{META_FILE}.model")
    return meta, sha


def load_checkpoint(path: str | Path) -> tuple[StepScorer | EpisodeScorer, CheckpointMeta]:
    """Load and validate a checkpoint folder; the model is returned in eval mode on the CPU."""
    folder = Path(path)
    meta, sha = read_meta(folder)
    weights = folder / WEIGHTS_FILE
    if not weights.is_file():
        raise CheckpointError(WEIGHTS_FILE, "the weights file beside insight.json", "missing")
    # The safetensors header is JSON of a few KiB at most for these models.
    limit = model_bytes(meta.model) + (1 << 20)
    if weights.stat().st_size > limit:
        raise CheckpointError(WEIGHTS_FILE, f"at most {limit} bytes for this model config",
                              f"{weights.stat().st_size} bytes")
    actual = _sha256(weights)
    if actual != sha:
        raise CheckpointError(WEIGHTS_FILE, f"SHA-256 {sha[:12]}... (from {META_FILE})", f"{actual[:12]}...")
    try:
        state = load_file(str(weights))
    except Exception as e:  # safetensors raises its own error types on corrupt headers
        raise CheckpointError(WEIGHTS_FILE, "a valid safetensors file", str(e)) from None
    model = build_model(meta.model)
    load_state(model, state, WEIGHTS_FILE)
    return model.eval(), meta


def load_state(model: torch.nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    """Load `state` into `model` requiring identical keys, shapes and finite float values."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            where,
            f"the {type(model).__name__} state-dict keys",
            f"missing {missing[:5]}, unexpected {unexpected[:5]}",
        )
    for key, ref in expected.items():
        t = state[key]
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            raise CheckpointError(f"{where}[{key}]", "a floating-point tensor", type(t).__name__)
        if tuple(t.shape) != tuple(ref.shape):
            raise CheckpointError(f"{where}[{key}]", f"shape {tuple(ref.shape)}", f"shape {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise CheckpointError(f"{where}[{key}]", "finite values", "NaN or inf")
    model.load_state_dict({k: v.float() for k, v in state.items()}, strict=True)
