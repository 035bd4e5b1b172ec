"""Behaviour cloning resumes after a kill: the training state is saved every few steps, and a
training that finds it goes on to the same policy, bit for bit, as one never interrupted."""

from __future__ import annotations

import numpy as np
import pytest
import torch

NO_SIM = "the sim extra is not installed (pip install 'insight-sidecar[sim]')"
pytest.importorskip("tokenizers", reason=NO_SIM)

from insight_sim.bc import BCConfig, train_policy  # noqa: E402
from insight_sim.build import PI0FAST_LIKE  # noqa: E402
from insight_sim.demos import Demonstrations  # noqa: E402
from insight_sim.fast import FastTokenizer  # noqa: E402
from insight_sim.policy_model import PolicyConfig  # noqa: E402

from .test_pi0fast_profile import smooth_chunks  # noqa: E402


class Killed(Exception):
    """Stands for the process being killed mid-training (raised from inside a step)."""


def train_until_killed(monkeypatch, step: int, *args, **kwargs) -> None:
    """`train_policy(*args, **kwargs)`, killed inside step `step` (1-based: its gradient clip)."""
    clip = torch.nn.utils.clip_grad_norm_
    calls = [0]

    def dies(*a, **k):
        calls[0] += 1
        if calls[0] == step:
            raise Killed
        return clip(*a, **k)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", dies)
    with pytest.raises(Killed):
        train_policy(*args, **kwargs)
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", clip)


def setup(bucketed: bool):
    rng = np.random.default_rng(4)
    chunks = np.stack(smooth_chunks(120, 5))
    demos = Demonstrations(rng.normal(size=(120, 39)).astype(np.float32), np.arange(120) % 4,
                           chunks.astype(np.float32), np.arange(120), 1.0)
    tok = FastTokenizer.train(chunks, PI0FAST_LIKE.fast_config())
    shape = PolicyConfig(fast_vocab=tok.vocab_size, d_model=32, n_layers=1, d_ff=64, max_fast_tokens=128)
    return demos, tok, BCConfig(steps=14, batch_size=8, seed=3, bucketed=bucketed), shape


@pytest.mark.parametrize("bucketed", [False, True], ids=["uniform", "bucketed"])
def test_a_killed_training_resumes_to_the_same_policy_bit_for_bit(tmp_path, monkeypatch, bucketed):
    demos, tok, bc, shape = setup(bucketed)
    whole, whole_record = train_policy(demos, tok, bc, shape)
    resume = tmp_path / "bc_resume.pt"
    train_until_killed(monkeypatch, 11, demos, tok, bc, shape, resume=resume, save_every=4)
    assert torch.load(resume, weights_only=True)["step"] == 8  # saved before steps 4 and 8
    torch.manual_seed(999)  # the global generator is restored from the state, whatever it holds now
    resumed, record = train_policy(demos, tok, bc, shape, resume=resume, save_every=4)
    for name, tensor in whole.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[name], tensor, rtol=0, atol=0)
    assert record["final_loss"] == whole_record["final_loss"]
    assert not resume.exists()  # done: the state is removed


def test_a_state_of_another_training_is_not_resumed(tmp_path, monkeypatch):
    demos, tok, bc, shape = setup(False)
    resume = tmp_path / "bc_resume.pt"
    other = BCConfig(steps=14, batch_size=8, seed=4)  # another seed: another run
    train_until_killed(monkeypatch, 6, demos, tok, other, shape, resume=resume, save_every=4)
    assert resume.exists()
    fresh, _ = train_policy(demos, tok, bc, shape)
    got, _ = train_policy(demos, tok, bc, shape, resume=resume, save_every=4)
    for name, tensor in fresh.state_dict().items():
        torch.testing.assert_close(got.state_dict()[name], tensor, rtol=0, atol=0)
