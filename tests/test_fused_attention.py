"""The fused CPU attention (models/fused_attention.py, kernels/attention.cc) against a float64
softmax and XLA's attention: values, masks, batching, derivatives, platforms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drs_vpt_jax.models import fused_attention
from drs_vpt_jax.models.attention import dot_product_attention

pytestmark = pytest.mark.skipif(not fused_attention.available(),
                                reason="the fused attention kernel did not build")


def _qkv(b, t, s, heads, d, seed=0, scale=1.0):
  rng = np.random.default_rng(seed)
  q = (scale * rng.normal(size=(b, t, heads, d))).astype(np.float32)
  k, v = (rng.normal(size=(b, s, heads, d)).astype(np.float32) for _ in range(2))
  return q, k, v, rng.uniform(size=(b, s)) > 0.3


def _float64(q, k, v, mask):
  """softmax(q k^T / sqrt(d)) v over the valid keys, in float64; zero where none is valid."""
  logits = np.einsum("btnd,bsnd->bnts", q, k, dtype=np.float64) / np.sqrt(q.shape[-1])
  logits = np.where(mask[:, None, None, :], logits, -np.inf)
  top = np.max(logits, -1, keepdims=True)
  e = np.exp(logits - np.where(np.isfinite(top), top, 0.0))
  p = e / np.maximum(e.sum(-1, keepdims=True), 1e-300)
  return np.einsum("bnts,bsnd->btnd", p, v.astype(np.float64))


def _assert_close(got, ref):
  # float32 logits (d terms) and P V sums (S terms) against float64: relative 1e-5 of the
  # output's scale covers their rounding with margin; a wrong mask or scale is O(1).
  np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=1e-5 * np.abs(ref).max())


@pytest.mark.parametrize("b,t,s,heads,d", [(2, 100, 100, 3, 16), (1, 37, 150, 2, 64),
                                           (3, 50, 20, 2, 24), (1, 5, 7, 1, 8)])
def test_equals_a_float64_softmax(b, t, s, heads, d):
  """Queries not a multiple of the 48-row block, keys not of the 16-wide tile, head widths
  that are and are not multiples of 16; T != S."""
  q, k, v, mask = _qkv(b, t, s, heads, d)
  _assert_close(jax.jit(fused_attention.attention_cpu)(q, k, v, mask), _float64(q, k, v, mask))


def test_large_logits_no_valid_key_and_no_mask():
  """Logits up to hundreds (the max is subtracted, the exp's clamp is reached); an element
  with no valid key gives zeros; no mask means every key."""
  q, k, v, mask = _qkv(2, 40, 60, 2, 16, scale=30.0)
  mask[1] = False
  out = np.asarray(jax.jit(fused_attention.attention_cpu)(q, k, v, mask))
  _assert_close(out[:1], _float64(q, k, v, mask)[:1])
  np.testing.assert_array_equal(out[1], 0.0)
  every = np.ones_like(mask)
  _assert_close(jax.jit(fused_attention.attention_cpu)(q, k, v), _float64(q, k, v, every))


def test_under_vmap_with_a_shared_mask_and_nested():
  q, k, v, mask = _qkv(6, 30, 30, 2, 16)
  split = lambda x: x.reshape((2, 3) + x.shape[1:])
  qs, ks, vs = split(q), split(k), split(v)
  shared = jax.jit(jax.vmap(fused_attention.attention_cpu, (0, 0, 0, None)))(qs, ks, vs, mask[:3])
  ref = _float64(q, k, v, np.concatenate([mask[:3], mask[:3]]))
  _assert_close(np.asarray(shared).reshape(q.shape), ref)
  per_head = lambda q, k, v, m: fused_attention.attention_cpu(q[None], k[None], v[None], m[None])[0]
  nested = jax.jit(jax.vmap(jax.vmap(per_head)))(qs, ks, vs, split(mask))
  _assert_close(np.asarray(nested).reshape(q.shape), _float64(q, k, v, mask))


def test_auto_takes_it_on_cpu_with_the_reference_derivatives_and_platforms():
  """"auto" on CPU float32 runs the kernel; its gradients are the blocked XLA path's, bit for
  bit; GPU and TPU programs, bfloat16 inputs and the gradient program have no custom call."""
  q, k, v, mask = _qkv(2, 64, 64, 2, 16)
  auto = lambda q, k, v: dot_product_attention(q, k, v, mask, query_block=16)
  blocked = lambda q, k, v: dot_product_attention(q, k, v, mask, query_block=16,
                                                  implementation="blocked")
  _assert_close(jax.jit(auto)(q, k, v), _float64(q, k, v, mask))
  weights = np.random.default_rng(1).normal(size=q.shape).astype(np.float32)
  loss = lambda f: lambda q, k, v: jnp.sum(f(q, k, v) * weights)
  grads = [jax.jit(jax.grad(loss(f), (0, 1, 2)))(q, k, v) for f in (auto, blocked)]
  for a, b in zip(grads[0], grads[1]):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  traced = jax.jit(auto).trace(q, k, v)
  assert fused_attention.TARGET in traced.lower(lowering_platforms=("cpu",)).as_text()
  for platform in ("cuda", "tpu"):
    assert fused_attention.TARGET not in traced.lower(lowering_platforms=(platform,)).as_text()
  assert fused_attention.TARGET not in jax.jit(jax.grad(loss(auto))).lower(q, k, v).as_text()
  bf16 = [jnp.asarray(x, jnp.bfloat16) for x in (q, k, v)]
  assert fused_attention.TARGET not in jax.jit(auto).lower(*bf16).as_text()
  with pytest.raises(ValueError, match="'fused' needs float32"):
    dot_product_attention(*bf16, mask, implementation="fused")
