"""Coarse-to-fine direct image-scan alignment (paper: "Unrolled Direct Image-Scan Alignment").

The pose of the scan in camera 0, T_cam_scan, starts at the network's prediction
(R(Q^P), s * t~^P) and is refined by `AlignConfig.num_iters` Gauss-Newton iterations per
pyramid level, coarsest level first. Levels are full-image feature maps of any resolution;
each gets its own intrinsics by scaling K with the map/image size ratio. Between levels the
pose is passed on under stop_gradient (PixLoc), so each level's loss trains that level.

Choices the paper leaves open, made here (PixLoc's defaults):
  - features are unit vectors where they meet (`normalize_features`): each point's, and the
    image map's bilinear sample, normalised after sampling (residuals.linearize), so the
    Cauchy scale 0.1 is meaningful;
  - damping is Marquardt-style per parameter, fixed or learned (`solver.damping_from_logit`);
  - a border of 2 pixels at every level keeps the bilinear taps inside the map.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align.gauss_newton import LevelTrace, batched, gauss_newton
from drs_vpt_jax.align.types import AlignConfig, PyramidLevel

Array = jax.Array


class RefineResult(NamedTuple):
  T_start: Array  # [B, 4, 4] where the refinement started
  T_cam_scan: Array  # [B, 4, 4] after the finest level
  T_levels: Array  # [L, B, 4, 4] after each level, coarse to fine
  failed: Array  # [B] bool, a step failed at some level
  failed_levels: Array  # [L, B] bool
  trace: LevelTrace  # fields [L, B, num_iters]


def initial_pose(quat: Array, t_tilde: Array, scale: Array) -> Array:
  """T_cam_scan [..., 4, 4] from the scan pose head: R(Q^P) and t = sg(s) * t~^P.

  quat [..., 4] (x, y, z, w), t_tilde [..., 3] up to scale, scale [...] metric. The
  stop_gradient keeps the scale trained by its own loss only (paper, "Training Loss").
  """
  t = jax.lax.stop_gradient(scale)[..., None] * t_tilde
  return geo.make_pose(geo.quat_to_matrix(quat), t)


def level_intrinsics(K: Array, image_hw: tuple[int, int], level_hw: tuple[int, int]) -> Array:
  """K [..., 3, 3] of a full-image map of size level_hw, from the image's K."""
  return geo.scale_intrinsics(K, (level_hw[1] / image_hw[1], level_hw[0] / image_hw[0]))


def _solve_batch(T: Array, points: Array, level: PyramidLevel, K: Array, damping: Array,
                 config: AlignConfig) -> tuple[Array, Array, LevelTrace]:
  """`gauss_newton` for every batch element, by lax.map or vmap (`AlignConfig.batch_mode`)."""
  return batched(lambda args: gauss_newton(*args, damping, config), (T, points, level, K), config)


@jax.named_scope("refine")  # the refinement's ops in profiles (benchmarks/step_profile.py)
def refine(T_init: Array, points: Array, levels: Sequence[PyramidLevel], K: Array,
           image_hw: tuple[int, int], config: AlignConfig = AlignConfig(),
           damping: Array | float = 0.0,
           pixel_maps: Sequence[tuple[tuple[float, float], tuple[float, float]]] | None = None
           ) -> RefineResult:
  """Refine T_cam_scan [B, 4, 4] for scan points [B, N, 3] (scan frame).

  levels: coarse to fine. K [B, 3, 3] at image resolution image_hw = (H, W).
  damping: lambda per level, broadcastable to [L, 6] (0 = Gauss-Newton).
  pixel_maps: per level ((a_x, a_y), (b_x, b_y)): cell d of the map sits at image pixel
  a d + b (`geometry.map_intrinsics`); None: every map is the image resized (level_intrinsics).
  """
  damping = jnp.broadcast_to(jnp.asarray(damping, T_init.dtype), (len(levels), 6))
  T = T_init
  outputs = []
  for i, (lam, level) in enumerate(zip(damping, levels)):
    K_level = (level_intrinsics(K, image_hw, level.image_features.shape[1:3])
               if pixel_maps is None else geo.map_intrinsics(K, *pixel_maps[i]))
    T, failed, trace = _solve_batch(T, points, level, K_level, lam, config)
    outputs.append((T, failed, trace))
    if config.detach_between_levels:
      T = jax.lax.stop_gradient(T)

  T_levels = jnp.stack([o[0] for o in outputs])
  failed_levels = jnp.stack([o[1] for o in outputs])
  trace = jax.tree.map(lambda *x: jnp.stack(x), *[o[2] for o in outputs])
  return RefineResult(T_init, T_levels[-1], T_levels, jnp.any(failed_levels, 0), failed_levels,
                      trace)
