"""The scan branch after the trunk: gated fusion (paper eq. f_out) and the point decoder.

Each level-0 voxel k takes the context feature f_ctx of the point token whose stretch of the
space-filling curve holds it, and its own Sonata feature f_local (projected to the fusion
width); a scalar gate g_k = Dense([f_ctx, f_local]) mixes them,
    f_out = sigmoid(g_k) f_ctx + (1 - sigmoid(g_k)) f_local.
The decoder is one Dense on f_out: transformed point X~^P (view-0 frame, up to scale) and a
confidence 1 + exp(c) (as the image head's).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array


class GatedFusion(nn.Module):
  dim: int

  @nn.compact
  def __call__(self, context: Array, local: Array) -> Array:
    """context [..., K, C_ctx], local [..., K, C_local] -> f_out [..., K, dim]."""
    if context.shape[-1] != self.dim:
      context = nn.Dense(self.dim, name="context_proj")(context)
    local = nn.Dense(self.dim, name="local_proj")(local)
    gate = jax.nn.sigmoid(nn.Dense(1, name="gate")(jnp.concatenate([context, local], -1)))
    return gate * context + (1.0 - gate) * local


class ScanHead(nn.Module):
  @nn.compact
  def __call__(self, fused: Array) -> tuple[Array, Array]:
    """fused [..., K, C] -> (X~^P [..., K, 3], confidence W^P [..., K] >= 1)."""
    out = nn.Dense(4, name="decoder")(fused)
    return out[..., :3], 1.0 + jnp.exp(out[..., 3])
