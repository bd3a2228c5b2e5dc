"""Multi-head dot-product attention with the implementation chosen per backend.

q, k, v are [B, T, heads, head_dim] (the layout of jax.nn.dot_product_attention); an optional
key mask [B, S] marks real (True) vs padded (False) keys.

  - GPU/TPU: jax.nn.dot_product_attention with the caller's `implementation` (None lets JAX
    pick, "xla", or "cudnn" for the fused flash kernel with bf16/fp16 inputs on NVIDIA GPUs).
  - CPU: the same math over blocks of `query_block` queries under lax.map, so each block's
    [heads, block, S] logits stay in cache instead of streaming a [heads, T, S] tensor through
    memory: 2.6x faster than XLA's attention for ViT-S at 518x518 on the 2-core development
    machine (benchmarks/RESULTS.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def _blocked(q: Array, k: Array, v: Array, key_mask: Array | None, block: int) -> Array:
  b, t, n, h = q.shape
  pad = -t % block
  q = jnp.pad(q * jnp.asarray(h**-0.5, q.dtype), ((0, 0), (0, pad), (0, 0), (0, 0)))
  blocks = jnp.moveaxis(q.reshape(b, -1, block, n, h), 1, 0)  # [nb, B, block, heads, h]
  bias = None
  if key_mask is not None:
    bias = jnp.where(key_mask, 0.0, jnp.finfo(jnp.float32).min)[:, None, None, :]

  def one(qb):
    logits = jnp.einsum("bqnh,bsnh->bnqs", qb, k, preferred_element_type=jnp.float32)
    if bias is not None:
      logits = logits + bias
    e = jnp.exp(logits - jnp.max(logits, -1, keepdims=True))
    out = jnp.einsum("bnqs,bsnh->bqnh", e.astype(v.dtype), v,
                     preferred_element_type=jnp.float32)
    return (out / jnp.moveaxis(jnp.sum(e, -1), 1, 2)[..., None]).astype(q.dtype)

  out = jnp.moveaxis(jax.lax.map(one, blocks), 0, 1).reshape(b, t + pad, n, h)
  return out[:, :t]


def dot_product_attention(q: Array, k: Array, v: Array, key_mask: Array | None = None,
                          query_block: int = 256, implementation: str | None = None) -> Array:
  """softmax(q k^T / sqrt(d)) v per head: [B, T, heads, d] -> [B, T, heads, d]."""
  if jax.default_backend() == "cpu":
    if q.shape[1] > query_block:
      return _blocked(q, k, v, key_mask, query_block)
    implementation = None
  mask = None if key_mask is None else key_mask[:, None, None, :]
  return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=implementation)
