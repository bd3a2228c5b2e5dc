"""Feature pyramids for the direct alignment: 3 coarse-to-fine levels per modality.

Image side (view 0): a small DPT-style decoder on the dense head's fusion paths, which already
mix all four hooks. Level l convolves path p3 / p2 / p1 (2h / 4h / 8h, i.e. 1/7, 1/3.5 and
1/1.75 of the image) and adds the upsampled (bilinear, align_corners) previous level through a
1x1 skip; a 1x1 conv gives D features and a confidence logit. At 518 x 392 the levels are
56 x 74, 112 x 148 and 224 x 296 ("write down the level resolutions": why these):
  - they are the DPT head's own resolutions, so no extra upsampling stack is paid for;
  - the coarsest at 1/7 still holds ~4k pixels, enough context for the basin of convergence
    from the pose head's initial guess; the finest at 1/1.75 keeps the final alignment
    sub-pixel at image scale (PixLoc's finest level is 1/1 at 640 px, ours is 1/1.75 at 518).
Point side: a residual MLP on the fused per-point features f_out (width `point_width`), one
residual block per level, each level read out by a Dense to D features and a confidence logit.
Confidences are sigmoids in (0, 1) (PixLoc's), multiplied into the alignment weights.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax

from drs_vpt_jax.models.heads.dpt import conv
from drs_vpt_jax.models.heads.resample import resize_align_corners

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class PyramidConfig:
  dim: int = 24  # feature dimension at every level (paper)
  image_channels: tuple[int, ...] = (128, 64, 32)  # decoder width per level, coarse to fine
  point_width: int = 256

  @property
  def levels(self) -> int:
    return len(self.image_channels)


def level_pixel_maps(grid_hw: tuple[int, int], levels: int = 3, patch: int = 14
                     ) -> list[tuple[tuple[float, float], tuple[float, float]]]:
  """Where the image pyramid's cells sit in the image, per level coarse to fine: cell d at
  pixel a d + b, as ((a_x, a_y), (b_x, b_y)) (pixel centres), for a patch grid grid_hw.

  Level l reads DPT path p_(3-l): the fusion of a skip grid of m = 2^l n cells (stride
  s = patch / 2^l, cell j centred at s j + (s - 1) / 2) upsampled 2x with align_corners, which
  puts cell d at j = d (m - 1) / (2m - 1). So a = s (m - 1) / (2m - 1), slightly less than s / 2:
  treating the map as the image resized would be a zoom of 1 - (2m - 2) / (2m - 1), 4.8 % at
  n = 11 patches, which the solver answers with a translation along the optical axis.
  A one-cell grid (m = 1) has no such geometry; it falls back to a plain resize.
  """
  maps = []
  for level in range(levels):
    a, b = [], []
    for n in (grid_hw[1], grid_hw[0]):
      m, stride = n << level, patch / (1 << level)
      a.append(stride * (m - 1) / (2 * m - 1) if m > 1 else stride / 2)
      b.append((stride - 1) / 2 if m > 1 else (stride / 2 - 1) / 2)
    maps.append((tuple(a), tuple(b)))
  return maps


def _split(out: Array, dim: int) -> tuple[Array, Array]:
  return out[..., :dim], jax.nn.sigmoid(out[..., dim])


class ImagePyramid(nn.Module):
  config: PyramidConfig = PyramidConfig()

  @nn.compact
  def __call__(self, paths: Sequence[Array]) -> tuple[list[Array], list[Array]]:
    """paths coarse to fine [N, h_l, w_l, F] -> features [N, h_l, w_l, D], weights [N, h_l, w_l]."""
    c = self.config
    features, weights, prev = [], [], None
    for level, (x, ch) in enumerate(zip(paths, c.image_channels)):
      y = nn.relu(conv(ch, 3, f"conv_{level}")(x))
      if prev is not None:
        y = y + conv(ch, 1, f"skip_{level}")(resize_align_corners(prev, y.shape[1:3]))
      prev = y
      f, w = _split(conv(c.dim + 1, 1, f"out_{level}")(y), c.dim)
      features.append(f)
      weights.append(w)
    return features, weights


class PointPyramid(nn.Module):
  config: PyramidConfig = PyramidConfig()

  @nn.compact
  def __call__(self, fused: Array) -> tuple[list[Array], list[Array]]:
    """fused [..., K, C] -> per level features [..., K, D] and weights [..., K]."""
    c = self.config
    width = c.point_width
    h = nn.Dense(width, name="input")(fused)
    features, weights = [], []
    for level in range(c.levels):
      y = nn.LayerNorm(epsilon=1e-6, name=f"norm_{level}")(h)
      y = nn.Dense(width, name=f"fc1_{level}")(y)
      h = h + nn.Dense(width, name=f"fc2_{level}")(nn.gelu(y, approximate=False))
      f, w = _split(nn.Dense(c.dim + 1, name=f"out_{level}")(h), c.dim)
      features.append(f)
      weights.append(w)
    return features, weights
