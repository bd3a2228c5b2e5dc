"""Oracle pyramids: alignment features whose energy has its minimum at the truth by construction.

The diagnostic of the learned refinement's fixed point: the model's own refinement path (its
level pixel maps and map intrinsics, bilinear sampling, L2 normalisation, the robust IRLS) run
on features computed from a rendered scene's geometry instead of the network's. Per level:
  - the rendered view's inverse depth and camera-frame normal at image resolution, blurred by a
    Gaussian as wide as the level's cell (band-limited, so that a cell grid holds it);
  - image side: that map read at each cell's image position a d + b
    (`models.heads.pyramid.level_pixel_maps`, passed in) by bilinear interpolation (NumPy,
    independent of `geometry.map_intrinsics`);
  - point side, `point_side="cells"`: the cell grid itself read where each scan point's true
    pixel u = pi(K, T_gt P) falls on it, (u - b) / a (NumPy): every residual is exactly 0 at
    the truth, so any drift from there is the path's (pixel centres, level intrinsics, the
    points' frame), not the features';
  - `point_side="image"`: the blurred map read at u at image resolution: at the truth every
    residual is the cell grid's interpolation error, the floor that any features of the
    level's resolution start from.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from drs_vpt_jax.align.types import PyramidLevel

PixelMaps = list[tuple[tuple[float, float], tuple[float, float]]]


def geometry_features(depth: np.ndarray, normals: np.ndarray, depth_scale: float) -> np.ndarray:
  """[..., 4] = (depth_scale / depth, normal): 0 where depth is 0 (nothing hit)."""
  inv = np.where(depth > 0, depth_scale / np.maximum(depth, 1e-6), 0.0)
  return np.concatenate([inv[..., None], normals * (depth > 0)[..., None]], -1)


def _read(features: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
  """features [H, W, D] at fractional (rows, cols) [...] -> [..., D], bilinear, edge-clamped."""
  return np.stack([ndimage.map_coordinates(features[..., c], [rows, cols], order=1,
                                           mode="nearest")
                   for c in range(features.shape[-1])], -1)


def oracle_levels(depth: np.ndarray, normals_cam: np.ndarray, points: np.ndarray,
                  T_cam_scan: np.ndarray, K: np.ndarray, grid_hw: tuple[int, int],
                  maps: PixelMaps, depth_scale: float = 2.0, point_side: str = "cells"
                  ) -> list[PyramidLevel]:
  """One element's oracle pyramid, batched [1, ...] for `refine`.

  depth [H, W] z-depth (0: nothing hit) and normals_cam [H, W, 3] (camera frame) of view 0 at
  image resolution; points [N, 3] in the scan frame; T_cam_scan the truth [4, 4]; K [3, 3];
  grid_hw the patch grid; maps the model's level pixel maps for it
  (`models.heads.pyramid.level_pixel_maps`, coarse to fine). Level l has grid_hw * 2^(l + 1)
  cells (the DPT path it reads). Points out of view at the truth get weight 0.
  """
  if point_side not in ("cells", "image"):
    raise ValueError(f"point_side must be 'cells' or 'image', got {point_side!r}")
  full = geometry_features(depth, normals_cam, depth_scale)
  p = points @ T_cam_scan[:3, :3].T + T_cam_scan[:3, 3]
  uv = p[:, :2] / np.maximum(p[:, 2:], 1e-6) * K[[0, 1], [0, 1]] + K[:2, 2]
  h, w = depth.shape
  seen = ((p[:, 2] > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0)
          & (uv[:, 1] <= h - 1)).astype(np.float32)
  f32 = lambda x: jnp.asarray(x, jnp.float32)[None]
  out = []
  for level, ((ax, ay), (bx, by)) in enumerate(maps):
    blurred = ndimage.gaussian_filter(full, (ay, ax, 0), mode="nearest")
    rows, cols = np.meshgrid(ay * np.arange(grid_hw[0] << (level + 1)) + by,
                             ax * np.arange(grid_hw[1] << (level + 1)) + bx, indexing="ij")
    cells = _read(blurred, rows, cols)
    points_at = (_read(cells, (uv[:, 1] - by) / ay, (uv[:, 0] - bx) / ax)
                 if point_side == "cells" else _read(blurred, uv[:, 1], uv[:, 0]))
    out.append(PyramidLevel(f32(points_at), f32(seen), f32(cells), f32(np.ones(cells.shape[:2]))))
  return out
