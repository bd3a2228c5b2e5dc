"""Pose heads: MapAnything V1's convolutional pose head, written over token sets.

Reference note mapanything.md 2.2: 1x1 conv 768 -> 784, two residual blocks
[r + ReLU(c3(ReLU(c2(ReLU(c1(r))))))] of 1x1 convs, global average pooling, Linear-ReLU-Linear-
ReLU, then translation (3) and quaternion (4, x y z w, normalised). A 1x1 conv is a Dense on
each token, so the same module serves the per-view head (the h x w patch tokens of a view) and
DRS-VPT's global scan pose head (the point tokens, with padded tokens left out of the mean).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array


def normalize_quat(q: Array) -> Array:
  return q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-8)


class PoseHead(nn.Module):
  width: int = 784
  blocks: int = 2

  @nn.compact
  def __call__(self, tokens: Array, mask: Array | None = None) -> tuple[Array, Array]:
    """tokens [N, T, C], mask [N, T] -> (quaternion [N, 4], translation [N, 3])."""
    dense = lambda name, n=self.width: nn.Dense(n, name=name)
    x = dense("proj")(tokens)
    for i in range(self.blocks):
      y = x
      for j in range(3):
        y = nn.relu(dense(f"res_{i}_{j}")(y))
      x = x + y
    if mask is None:
      pooled = jnp.mean(x, 1)
    else:
      m = mask[..., None].astype(x.dtype)
      pooled = jnp.sum(x * m, 1) / jnp.maximum(jnp.sum(m, 1), 1.0)
    y = nn.relu(dense("mlp_1")(nn.relu(dense("mlp_0")(pooled))))
    return normalize_quat(dense("fc_rot", 4)(y)), dense("fc_t", 3)(y)
