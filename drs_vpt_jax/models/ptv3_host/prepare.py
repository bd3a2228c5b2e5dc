"""One raw scan -> every array the model needs for it (host side, NumPy).

grid size (adaptive unless given) -> Sonata structure at a static bucket -> input features and
log(scene scale) of the level-0 voxels -> the trunk's point tokens. The result is a flat dict of
fixed-shape arrays for a bucket; `structure.stack_padded` batches clouds of one bucket.
"""

from __future__ import annotations

import numpy as np

from drs_vpt_jax.models.ptv3_host import features, structure as st
from drs_vpt_jax.models.ptv3_host.grid_sample import adaptive_grid_size
from drs_vpt_jax.models.ptv3_host.tokens import point_tokens


def check_points(points: np.ndarray, name: str = "scan") -> np.ndarray:
  """float64 [N, 3] or a ValueError naming `name` and what is wrong."""
  points = np.asarray(points)
  if points.ndim != 2 or points.shape[1] != 3:
    raise ValueError(f"{name}: expected points of shape [N, 3], got {points.shape}")
  bad = ~np.all(np.isfinite(points), axis=1)
  if bad.any():
    raise ValueError(f"{name}: {int(bad.sum())} of {len(points)} points are NaN or infinite")
  if len(points) < 2:
    raise ValueError(f"{name}: needs at least 2 points, got {len(points)}")
  return points.astype(np.float64)


def prepare_scan(points: np.ndarray, *, num_tokens: int, is_metric: bool = True,
                 grid_size: float | None = None, normals: np.ndarray | None = None,
                 token_order: str = "hilbert", seed: int = 0,
                 buckets: tuple[int, ...] = st.BUCKETS) -> dict[str, np.ndarray]:
  """Model inputs for raw points [N, 3] (scan frame).

  Keys: everything of `pad_structure` except raw_to_voxel (coord_0 [N_0, 3] are the voxel
  points the alignment projects), feat [N_0, 9], log_scale [], grid_size [], and the token
  tables of `point_tokens`. normals: per raw point, else estimated on the voxels.
  """
  points = check_points(points)
  if grid_size is None:
    grid_size = adaptive_grid_size(points, is_metric)
  cloud = st.build_structure(points, grid_size, st.order_permutations(seed), seed)
  caps = st.choose_bucket(cloud, buckets)
  padded = st.pad_structure(cloud, caps, raw_cap=len(points))
  del padded["raw_to_voxel"]
  voxels = points[cloud.sample.index]
  voxel_normals = (features.estimate_normals(voxels) if normals is None
                   else np.asarray(normals, np.float32)[cloud.sample.index])
  feat, log_scale = features.sonata_features(voxels, voxel_normals)
  feat_padded = np.zeros((caps[0], feat.shape[1]), np.float32)
  feat_padded[:len(feat)] = feat
  return padded | point_tokens(cloud, num_tokens, caps[0], token_order) | {
      "feat": feat_padded, "log_scale": np.asarray(log_scale, np.float32),
      "grid_size": np.asarray(grid_size, np.float32)}
