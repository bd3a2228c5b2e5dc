"""The CPU query-blocked attention equals jax.nn.dot_product_attention, with key masks."""

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax.models.attention import dot_product_attention


def test_blocked_attention_matches_xla_with_and_without_mask():
  rng = np.random.default_rng(0)
  q, k, v = (jnp.asarray(rng.normal(size=(2, 37, 3, 8)), jnp.float32) for _ in range(3))
  key_mask = jnp.asarray(rng.uniform(size=(2, 37)) > 0.3)
  for mask in (None, key_mask):
    ref = jax.nn.dot_product_attention(q, k, v, mask=None if mask is None else mask[:, None, None])
    got = dot_product_attention(q, k, v, mask, query_block=8)  # 37 = 4 blocks of 8 + padding
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=2e-6)
    whole = dot_product_attention(q, k, v, mask, query_block=64)  # the XLA path
    np.testing.assert_allclose(np.asarray(whole), np.asarray(ref), atol=2e-6)
