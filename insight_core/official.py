"""Import a checkpoint of the official INSIGHT release (a `torch.save`d state dict).

The file is read with `torch.load(weights_only=True)`, which refuses pickled code. The model's
shape is read off the tensors; its contract and its deployment rule (logit >= 0.5) are the
release's.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

from insight_core.checkpoint import CheckpointMeta, Provenance, Threshold, load_state, save_checkpoint
from insight_core.contract import DEFAULT_CONTRACT
from insight_core.errors import CheckpointError
from insight_core.models import ModelConfig, build_model

# The release deploys with the (fold-averaged) raw logit >= 0.5, not probability 0.5.
OFFICIAL_THRESHOLD = Threshold(value=0.5, applies_to="logit")


def _config_from_state(state: dict[str, torch.Tensor], kind: str, n_heads: int) -> ModelConfig:
    pre = "token_enc." if kind == "weak" else ""
    try:
        proj = state[f"{pre}proj.weight"]
        pe = state[f"{pre}pos.pe"]
        linear1 = state[f"{pre}enc.layers.0.linear1.weight"]
        v = state[f"{pre}v.weight"]
        head0 = state["head.0.weight"]
    except KeyError as e:
        raise CheckpointError(
            "state_dict", f"the official {kind} model's keys", f"no key {e.args[0]!r}"
        ) from None
    layers = {int(m.group(1)) for k in state if (m := re.match(rf"{re.escape(pre)}enc\.layers\.(\d+)\.", k))}
    return ModelConfig(
        kind=kind,
        n_features=proj.shape[1],
        d_model=proj.shape[0],
        n_heads=n_heads,
        n_layers=len(layers),
        d_ff=linear1.shape[0],
        pool_hidden=v.shape[0],
        head_hidden=head0.shape[0],
        max_positions=pe.shape[-2],
    )


def import_official(src: str | Path, kind: str, out: str | Path, n_heads: int = 4) -> Path:
    """Convert an official `.pt` state dict into a checkpoint folder `out`."""
    try:
        obj = torch.load(str(src), map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling refused or a corrupt file
        raise CheckpointError(
            str(src), "a torch.save'd state dict loadable with weights_only=True", str(e)
        ) from None
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(k, str) for k in obj):
        raise CheckpointError(str(src), "a dict of named tensors", type(obj).__name__)
    state = {k.removeprefix("module."): v for k, v in obj.items()}
    config = _config_from_state(state, kind, n_heads)
    model = build_model(config)
    pe_key = "token_enc.pos.pe" if kind == "weak" else "pos.pe"
    if state[pe_key].ndim == 2:  # some versions keep the table as (P, D)
        state[pe_key] = state[pe_key][None]
    load_state(model, state, str(src))
    meta = CheckpointMeta(
        model=config,
        contract=DEFAULT_CONTRACT,
        threshold=OFFICIAL_THRESHOLD,
        provenance=Provenance(source=f"import-official:{Path(src).name}"),
    )
    return save_checkpoint(out, model.eval(), meta)
