"""Bilinear sampling of an [H, W, D] map at sub-pixel positions, with its analytic gradient.

Pixel centres sit at integer coordinates (torch's grid_sample with align_corners=True), and
taps outside the map read zero. The gradient returned is the exact derivative of the bilinear
interpolant (piecewise constant across cell boundaries), computed from the same four taps, so
values and gradient cost one gather. PixLoc instead uses +-1 px central differences (four
extra samples); those agree with this only for smooth maps (reference note A4), and the
Gauss-Newton Jacobian built from them is not the derivative of the residual it linearises.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def bilinear_sample(fmap: Array, uv: Array) -> tuple[Array, Array]:
  """Sample fmap [H, W, D] at uv [N, 2] = (u, v) = (column, row).

  Returns values [N, D] and the gradient [2, N, D]: d values / du, then d values / dv.
  (Two contiguous blocks rather than a trailing axis of 2: consumers reduce over D, which
  stays the minor axis; measured 2x faster on CPU than an interleaved [N, D, 2].)
  """
  h, w, d = fmap.shape
  x0f, y0f = jnp.floor(uv[:, 0]), jnp.floor(uv[:, 1])
  ax, ay = (uv[:, 0] - x0f)[:, None], (uv[:, 1] - y0f)[:, None]
  x0, y0 = x0f.astype(jnp.int32), y0f.astype(jnp.int32)

  flat = fmap.reshape(h * w, d)
  xs = jnp.stack([x0, x0 + 1, x0, x0 + 1], -1)  # taps 00, 10, 01, 11 as (dx, dy)
  ys = jnp.stack([y0, y0, y0 + 1, y0 + 1], -1)
  inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
  idx = jnp.clip(ys, 0, h - 1) * w + jnp.clip(xs, 0, w - 1)
  taps = jnp.take(flat, idx, axis=0) * inside[..., None].astype(fmap.dtype)  # [N, 4, D]
  f00, f10, f01, f11 = taps[:, 0], taps[:, 1], taps[:, 2], taps[:, 3]

  top = f00 + ax * (f10 - f00)
  bottom = f01 + ax * (f11 - f01)
  values = top + ay * (bottom - top)
  d_du = (f10 - f00) + ay * ((f11 - f01) - (f10 - f00))
  d_dv = bottom - top
  return values, jnp.stack([d_du, d_dv])
