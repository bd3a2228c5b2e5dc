"""Resampling layers of the DPT heads, matching PyTorch exactly (reference note 5.4).

  - `resize_align_corners`: `F.interpolate(mode="bilinear", align_corners=True)` to any size,
    as two small (out x in) interpolation matrices applied separably (jax.image.resize uses
    half-pixel centres and differs);
  - `PatchUpsample`: `nn.ConvTranspose2d` with kernel = stride and no padding, i.e. one matmul
    to factor^2 * out channels and a depth-to-space.
Channel-last layout [N, H, W, C] throughout.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


def align_corners_matrix(size_in: int, size_out: int) -> np.ndarray:
  """[size_out, size_in] linear interpolation weights at positions o * (in - 1) / (out - 1)."""
  pos = np.arange(size_out) * ((size_in - 1) / (size_out - 1) if size_out > 1 else 0.0)
  lo = np.minimum(np.floor(pos).astype(int), size_in - 1)
  hi = np.minimum(lo + 1, size_in - 1)
  frac = pos - lo
  m = np.zeros((size_out, size_in), np.float32)
  np.add.at(m, (np.arange(size_out), lo), 1.0 - frac)
  np.add.at(m, (np.arange(size_out), hi), frac)
  return m


def resize_align_corners(x: Array, size: tuple[int, int]) -> Array:
  """Bilinear resize of [N, H, W, C] to size = (H', W') with align_corners=True."""
  my = jnp.asarray(align_corners_matrix(x.shape[1], size[0]), x.dtype)
  mx = jnp.asarray(align_corners_matrix(x.shape[2], size[1]), x.dtype)
  hp = jax.lax.Precision.HIGHEST
  x = jnp.einsum("oh,nhwc->nowc", my, x, precision=hp)
  return jnp.einsum("pw,nowc->nopc", mx, x, precision=hp)


class PatchUpsample(nn.Module):
  """ConvTranspose2d(kernel = stride = factor): each pixel becomes a factor x factor patch.

  kernel [in, factor, factor, out] = PyTorch weight (in, out, kh, kw).transpose(0, 2, 3, 1).
  """
  features: int
  factor: int

  @nn.compact
  def __call__(self, x: Array) -> Array:
    n, h, w, c = x.shape
    f = self.factor
    kernel = self.param("kernel", nn.initializers.lecun_normal(in_axis=0, out_axis=(1, 2, 3)),
                        (c, f, f, self.features))
    bias = self.param("bias", nn.initializers.zeros, (self.features,))
    y = jnp.einsum("nhwc,cijd->nhiwjd", x, kernel)
    return y.reshape(n, h * f, w * f, self.features) + bias
