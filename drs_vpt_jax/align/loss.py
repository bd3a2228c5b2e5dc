"""Reprojection loss L_reproj between the ground-truth pose and each level's refined pose.

Choices (PixLoc's, reference note A11; the paper writes only sum_p sum_j rho(|...|^2)):
  - all levels are measured in full-resolution pixels, e_j = |pi(T_gt P_j) - pi(T_p P_j)|^2;
  - rho is Barron alpha = 1, c = 2 divided by 4: sqrt(e + 4) - 2, ~e/4 near 0, ~|du| far;
  - per element and level, a mean over the points visible under both the ground-truth and
    the refinement's starting pose, clamped at `clamp` (50 px) so a lost element cannot dominate;
  - levels are averaged; a finer level counts only if the previous level's error was below
    `success_factor * stride` of that level (3 * 4 = 12 px after a 1/4 level) when `gate`
    (each level gated on its predecessor only, not cumulatively);
  - an element with fewer than `min_points` co-visible points contributes zero.

Pixels are blind to depth: a pose that cannot line the scan up lowers the pixel error by
pushing the scan away, since shrinking its image shrinks every residual with it (to first
order, d/dk sum |k (u - c) + k e - (u - c)|^2 at k = 1 is 2 sum |e|^2 > 0 for misalignments e
uncorrelated with the radius u - c). Trained like that, the coarse level learns an energy that
drifts along the optical axis. `depth_weight` w > 0 adds each point's depth error in pixels,
e^2 = |du|^2 + (w f dz / z_gt)^2 (f the mean focal length): a pixel of depth error per pixel of
image error at w = 1. w = 0 is the paper's loss.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align.robust import RobustKernel

Array = jax.Array

_PSEUDO_HUBER = RobustKernel("barron", scale=2.0, alpha=1.0)


@dataclasses.dataclass(frozen=True)
class ReprojectionLossConfig:
  clamp: float = 50.0
  gate: bool = True
  success_factor: float = 3.0
  min_points: int = 10
  depth_weight: float = 0.0


def reprojection_loss(T_gt: Array, T_levels: Array, T_start: Array, points: Array,
                      point_mask: Array, K: Array, image_hw: tuple[int, int],
                      level_strides: tuple[float, ...],
                      config: ReprojectionLossConfig = ReprojectionLossConfig()
                      ) -> tuple[Array, Array]:
  """Loss per element [B] and the clamped error per level [L, B] (full-resolution pixels).

  T_gt, T_start (where the refinement began) [B, 4, 4]; T_levels [L, B, 4, 4] coarse to
  fine; points [B, N, 3] scan frame; point_mask [B, N]; K [B, 3, 3]; level_strides: image
  size / map size of each level.
  """
  p_gt = geo.transform(T_gt, points)
  uv_gt, vis_gt = geo.project(p_gt, K, image_hw)
  _, vis_start = geo.project(geo.transform(T_start, points), K, image_hw)
  mask = point_mask & vis_gt & vis_start
  count = jnp.sum(mask, -1)
  # Depth error to pixels: w f / z_gt per point (z_gt > 0 wherever mask is set).
  depth_px = (config.depth_weight * jnp.mean(geo.focal_center(K)[0], -1)[..., None]
              / jnp.maximum(p_gt[..., 2], 1e-3))

  def level_error(T):
    p = geo.transform(T, points)
    uv, _ = geo.project(p, K, image_hw)
    sq = jnp.sum((uv - uv_gt)**2, -1) + (depth_px * (p[..., 2] - p_gt[..., 2]))**2
    rho, _ = _PSEUDO_HUBER(sq)
    mean = jnp.sum(jnp.where(mask, rho / 4, 0.0), -1) / jnp.maximum(count, 1)
    return jnp.minimum(mean, config.clamp)

  errors = jax.vmap(level_error)(T_levels)  # [L, B]
  weights = jnp.ones_like(errors)
  if config.gate:  # level i counts if level i - 1 succeeded (not cumulative, as PixLoc)
    thresh = config.success_factor * jnp.asarray(level_strides[:-1], errors.dtype)
    success = jax.lax.stop_gradient(errors[:-1] < thresh[:, None]).astype(errors.dtype)
    weights = weights.at[1:].set(success)
  loss = jnp.sum(weights * errors, 0) / len(level_strides)
  return jnp.where(count >= config.min_points, loss, 0.0), errors
