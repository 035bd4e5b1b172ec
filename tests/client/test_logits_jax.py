"""The JAX token statistics (insight_client.logits_jax) against the numpy reference
(insight_client.logits, itself matched to insight_core.features), with jax on CPU: eager, jitted,
per token inside lax.scan and inside an openpi-shaped lax.while_loop decode loop, and the request
built from them. Skipped without jax (`pip install 'insight-sidecar[jax]'`), except the check that
the module imports without jax and names the install."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys

import numpy as np
import pytest

from insight_client.logits import top_k_payload
from insight_client.logits_jax import (
    packed_stats_jax,
    payload_from_rows,
    row_width,
    token_stats_jax,
    top_k_payload_jax,
)
from insight_core.contract import DEFAULT_CONTRACT
from insight_core.errors import InsightError
from insight_core.features import features_from_logits, features_from_topk

HAVE_JAX = importlib.util.find_spec("jax") is not None
needs_jax = pytest.mark.skipif(not HAVE_JAX,
                               reason="jax is not installed (pip install 'insight-sidecar[jax]')")
ATOL = 1e-5


def _logits(t: int, v: int, seed: int, scale: float = 3.0, masked: int = 0,
            offset: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = (rng.standard_normal((t, v)) * scale + offset).astype(np.float32)
    z[np.arange(t), rng.integers(0, v, t)] += 4 * scale  # a clear winner per token, as in decoding
    if masked:
        z[:, rng.choice(v, masked, replace=False)] = -np.inf
    return z


def _ties(t: int, v: int, seed: int) -> np.ndarray:
    """Integer-valued logits: the top-K holds many equal values; one row is constant."""
    z = np.random.default_rng(seed).integers(-4, 3, (t, v)).astype(np.float32)
    z[1] = 0.5
    return z


CASES = {  # name: (logits, sampled decoding)
    "moderate": (_logits(12, 1000, seed=1), False),
    "peaked-masked-sampled": (_logits(9, 4096, seed=2, scale=10.0, masked=100), True),
    "v-equals-k": (_logits(8, 30, seed=3, scale=1.0), False),
    "large-magnitudes": (_logits(6, 5000, seed=4, scale=1e3, offset=3e4), True),
    "ties": (_ties(7, 600, seed=5), True),
    "paligemma-vocab": (_logits(7, 257_152, seed=6, masked=128), True),
}


def _chosen(z: np.ndarray, sampled: bool) -> np.ndarray | None:
    if not sampled:
        return None
    finite = np.isfinite(z[0])
    return np.random.default_rng(7).choice(np.flatnonzero(finite), z.shape[0]).astype(np.int64)


def _features(p) -> np.ndarray:
    return features_from_topk(p.logits, DEFAULT_CONTRACT, p.log_normalizer, p.entropy, p.chosen_logit).values


def assert_same_payload(got, want) -> None:
    """The same arrays as the numpy builder: top-K and chosen logit exactly (they are selected, not
    computed), logsumexp and entropy to float32 rounding."""
    assert got.logits.dtype == np.float32 and got.logits.shape == want.logits.shape
    np.testing.assert_array_equal(got.logits, want.logits)
    np.testing.assert_allclose(got.log_normalizer, want.log_normalizer, rtol=1e-6, atol=ATOL)
    np.testing.assert_allclose(got.entropy, want.entropy, rtol=0, atol=ATOL)
    assert (got.chosen_logit is None) == (want.chosen_logit is None)
    if want.chosen_logit is not None:
        np.testing.assert_array_equal(got.chosen_logit, want.chosen_logit)


@needs_jax
@pytest.mark.parametrize("name", CASES)
def test_jax_matches_numpy_reference(name):
    z, sampled = CASES[name]
    chosen = _chosen(z, sampled)
    want = top_k_payload(z, chosen)
    got = top_k_payload_jax(z, chosen)
    assert_same_payload(got, want)
    if name != "large-magnitudes":  # the core's features (float64) agree as for the numpy builder
        np.testing.assert_allclose(_features(got), features_from_logits(z, DEFAULT_CONTRACT, chosen).values,
                                   atol=ATOL, rtol=0)


@needs_jax
def test_on_jax_arrays_of_half_precision():
    import jax.numpy as jnp

    z = jnp.asarray(_logits(10, 2048, seed=8)).astype(jnp.bfloat16)
    want = top_k_payload(np.asarray(z.astype(jnp.float32)))  # the same bfloat16 values, upcast
    assert_same_payload(top_k_payload_jax(z), want)


@needs_jax
def test_jit_compiles_once_per_shape_and_k():
    import jax

    traces = []

    def stats(z, chosen, top_k):
        traces.append((z.shape, top_k))
        return packed_stats_jax(z, chosen, top_k)

    f = jax.jit(stats, static_argnames=("top_k",))
    z1, z2 = _logits(6, 700, seed=9), _logits(6, 700, seed=10)
    ids = np.zeros(6, np.int32)
    for z in (z1, z2, z1):
        rows = f(z, ids, top_k=30)
        assert rows.shape == (6, row_width(30, sampled=True))
    assert len(traces) == 1
    f(z1, ids, top_k=16)
    f(_logits(7, 700, seed=9), np.zeros(7, np.int32), top_k=30)
    assert len(traces) == 3
    # jitted == eager, and equals the numpy builder
    assert_same_payload(payload_from_rows(f(z2, ids, top_k=30), 30, sampled=True), top_k_payload(z2, ids))
    eager = token_stats_jax(z2, ids)
    np.testing.assert_allclose(np.asarray(eager.log_normalizer), np.asarray(f(z2, ids, top_k=30))[:, 30],
                               rtol=1e-6, atol=ATOL)


@needs_jax
def test_per_token_inside_lax_scan():
    import jax
    import jax.numpy as jnp

    z, _ = CASES["peaked-masked-sampled"]
    ids = _chosen(z, True)

    @jax.jit
    def decode(logits, tokens):
        def body(carry, x):
            row_logits, token = x  # one token: (V,), ()
            return carry, packed_stats_jax(row_logits, token)

        return jax.lax.scan(body, 0, (logits, tokens))[1]

    rows = decode(jnp.asarray(z), jnp.asarray(ids))
    assert rows.shape == (z.shape[0], row_width(30, sampled=True))
    assert_same_payload(payload_from_rows(rows, sampled=True), top_k_payload(z, ids))


@needs_jax
def test_openpi_shaped_while_loop_decode():
    """The structure of openpi's `Pi0FAST.sample_actions`: `lax.while_loop(cond, step, carry)`, each
    step draws a token from `last_logit` (B, 1, V) and decodes the next; here the next logits come
    from a table instead of the LLM. The stats of each step's `last_logit` go into a buffer row."""
    import jax
    import jax.numpy as jnp

    b, steps, v, eos = 2, 12, 3000, 1
    table = _logits(steps * b, v, seed=11, scale=4.0).reshape(steps, b, v)
    table[7, :, eos] = 1e3  # every row draws EOS at step 7: the loop stops after 8 tokens
    width = row_width(30, sampled=True)

    @jax.jit
    def sample(table, rng, temperature):
        def step(carry):
            rng, last_logit, out, stats, _, i = carry
            rng, rng_step = jax.random.split(rng)
            token = jax.lax.cond(  # (B, 1), as openpi draws it
                temperature > 0.0,
                lambda _: jax.random.categorical(rng_step, last_logit / temperature, axis=-1),
                lambda _: jnp.argmax(last_logit, axis=-1), operand=None)
            stats = stats.at[:, i].set(packed_stats_jax(last_logit[:, 0], token[:, 0]))
            out = out.at[:, i].set(token[:, 0])
            all_eos = jnp.all(token == eos)
            last_logit = table[jnp.minimum(i + 1, steps - 1)][:, None]  # the "LLM" decodes the next step
            return rng, last_logit, out, stats, all_eos, i + 1

        def cond(carry):
            return (~carry[4]) & (carry[5] < steps)

        init = (rng, table[0][:, None], jnp.zeros((b, steps), jnp.int32), jnp.zeros((b, steps, width)),
                False, 0)
        _, _, out, stats, _, n = jax.lax.while_loop(cond, step, init)
        return out, stats, n

    for temperature in (0.0, 1.0):
        out, stats, n = jax.device_get(sample(jnp.asarray(table), jax.random.key(0), temperature))
        assert int(n) == 8
        for row in range(b):
            tokens = out[row, :8]
            got = payload_from_rows(stats[row, :8], sampled=True)
            want = top_k_payload(table[:8, row], tokens)
            assert_same_payload(got, want)
            if temperature == 0.0:  # greedy: the chosen logit is the top one
                np.testing.assert_array_equal(got.chosen_logit, got.logits[:, 0])


def _decoded(arr) -> np.ndarray:
    return np.frombuffer(arr.data, dtype="<f4").reshape(tuple(arr.shape))


@needs_jax
@pytest.mark.parametrize("sampled", [False, True])
def test_request_equals_the_numpy_builders(sampled):
    z = _logits(69, 4096, seed=12, masked=10)  # 64 action tokens + 5, as in pi0-FAST
    chosen = _chosen(z, sampled)
    req_np = top_k_payload(z, chosen).request("arm-1", "ep", 3, task="t")
    req_jax = top_k_payload_jax(z, chosen).request("arm-1", "ep", 3, task="t")
    assert req_jax.WhichOneof("payload") == req_np.WhichOneof("payload") == "top_k"
    # everything but the computed floats' bytes is identical
    for field in ("log_normalizer", "entropy"):
        a, b = getattr(req_jax.top_k, field), getattr(req_np.top_k, field)
        assert (list(a.shape), a.dtype) == (list(b.shape), b.dtype)
        np.testing.assert_allclose(_decoded(a), _decoded(b), rtol=1e-6, atol=ATOL)
        getattr(req_jax.top_k, field).data = getattr(req_np.top_k, field).data
    assert req_jax.HasField("top_k") and req_jax.top_k.HasField("chosen_logit") == sampled
    assert req_jax.SerializeToString() == req_np.SerializeToString()


@needs_jax
@pytest.mark.parametrize("bad, message", [
    (np.nan, "no NaN values"), (np.inf, "no +inf values"), (-np.inf, "at least one finite logit")])
def test_refuses_bad_logits_like_numpy(bad, message):
    z = _logits(4, 64, seed=0)
    if bad == -np.inf:
        z[2, :] = bad
    else:
        z[2, 5] = bad
    pattern = re.escape(f"logits: expected {message}") + ".*token 2"
    for build in (top_k_payload, top_k_payload_jax):
        with pytest.raises(InsightError, match=pattern):
            build(z)


@needs_jax
def test_refuses_bad_chosen_vocab_and_rows():
    z = _logits(4, 64, seed=1)
    z[:, 7] = -np.inf
    with pytest.raises(InsightError, match="chosen: expected tokens with a finite logit"):
        top_k_payload_jax(z, np.array([7, 0, 1, 2]))
    with pytest.raises(InsightError, match=re.escape("chosen: expected integer token ids in [0, 64)")):
        top_k_payload_jax(z, np.array([64, 0, 1, 2]))
    with pytest.raises(InsightError, match="chosen: expected integer token ids"):
        top_k_payload_jax(z, np.zeros(3, np.int64))
    with pytest.raises(InsightError, match="vocabulary of at least top_k = 30"):
        top_k_payload_jax(z[:, :20])
    with pytest.raises(InsightError, match="logits: expected a non-empty floating-point array"):
        top_k_payload_jax(np.zeros((4, 64), np.int32))
    with pytest.raises(InsightError, match=re.escape("rows: expected a non-empty (T, 33) array")):
        payload_from_rows(np.zeros((4, 32), np.float32), sampled=True)


def test_imports_without_jax_and_names_the_install():
    probe = (
        "import sys; sys.modules['jax'] = None\n"  # an import of jax now fails as if not installed
        "import insight_client.logits_jax as m\n"
        "try:\n"
        "    m.token_stats_jax([[0.0] * 40])\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "needs jax (pip install 'insight-sidecar[jax]'" in done.stdout
