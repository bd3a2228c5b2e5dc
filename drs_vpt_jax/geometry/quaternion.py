"""Unit quaternions (x, y, z, w), as MapAnything, <-> rotation matrices, batched.

q and -q are the same rotation; `matrix_to_quat` returns the representative with w >= 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def quat_to_matrix(q: Array, eps: float = 1e-12) -> Array:
  """Rotation matrix of q [..., 4] (x, y, z, w); q need not be normalised. -> [..., 3, 3]."""
  q = q / jnp.sqrt(jnp.maximum(jnp.sum(q * q, -1, keepdims=True), eps))
  x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  xx, yy, zz = x * x, y * y, z * z
  xy, xz, yz = x * y, x * z, y * z
  wx, wy, wz = w * x, w * y, w * z
  return jnp.stack([
      jnp.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], -1),
      jnp.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], -1),
      jnp.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], -1),
  ], -2)


def matrix_to_quat(R: Array) -> Array:
  """Quaternion (x, y, z, w), w >= 0, of rotation matrices [..., 3, 3] -> [..., 4].

  Shepperd's method: of the four candidate formulas, each divides by one of 4w^2, 4x^2, 4y^2,
  4z^2; the one with the largest divisor is used, so no branch divides by a small number.
  """
  r = lambda i, j: R[..., i, j]
  tr = r(0, 0) + r(1, 1) + r(2, 2)
  # Squared magnitudes times 4 of (w, x, y, z); their maximum is >= 1.
  d = jnp.stack([1 + tr, 1 + r(0, 0) - r(1, 1) - r(2, 2), 1 - r(0, 0) + r(1, 1) - r(2, 2),
                 1 - r(0, 0) - r(1, 1) + r(2, 2)], -1)
  # Row k is 4 * q_k * (x, y, z, w) for the branch pivoting on component k of (w, x, y, z).
  cand = jnp.stack([
      jnp.stack([r(2, 1) - r(1, 2), r(0, 2) - r(2, 0), r(1, 0) - r(0, 1), d[..., 0]], -1),
      jnp.stack([d[..., 1], r(0, 1) + r(1, 0), r(0, 2) + r(2, 0), r(2, 1) - r(1, 2)], -1),
      jnp.stack([r(0, 1) + r(1, 0), d[..., 2], r(1, 2) + r(2, 1), r(0, 2) - r(2, 0)], -1),
      jnp.stack([r(0, 2) + r(2, 0), r(1, 2) + r(2, 1), d[..., 3], r(1, 0) - r(0, 1)], -1),
  ], -2)
  k = jnp.argmax(d, axis=-1)
  best = jnp.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
  q = best / (2.0 * jnp.sqrt(jnp.maximum(jnp.take_along_axis(d, k[..., None], -1), 1e-12)))
  q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
  return jnp.where(q[..., 3:] < 0, -q, q)
