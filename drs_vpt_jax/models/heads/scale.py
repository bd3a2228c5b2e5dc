"""The metric scale head on the scale token (MapAnything V1's MLPHead, note 2.3).

Linear 768 -> 196 (no activation), [Linear 196 -> 196, ReLU] x 2, Linear 196 -> 1, exp,
clipped below at 1e-8: s > 0.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array


class ScaleHead(nn.Module):
  width: int = 196
  layers: int = 2

  @nn.compact
  def __call__(self, scale_token: Array) -> Array:
    """scale_token [B, C] -> s [B]."""
    x = nn.Dense(self.width, name="proj")(scale_token)
    for i in range(self.layers):
      x = nn.relu(nn.Dense(self.width, name=f"mlp_{i}")(x))
    return jnp.maximum(jnp.exp(nn.Dense(1, name="output_proj")(x)[..., 0]), 1e-8)
