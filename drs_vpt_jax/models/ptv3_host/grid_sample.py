"""Voxel grid sampling as Sonata's `GridSample(hash_type="fnv", mode="train")`, and the
adaptive grid size of DRS-VPT.

As Sonata's default transform, the cloud is first centred (`CenterShift(apply_z=True)`: x and
y at the centre of the bounding box, z at its minimum, in the coordinates' own dtype), so the
voxel set does not depend on where the scan frame's origin lies and equals upstream's for the
same cloud, grid size and seed. Sonata keeps one *random* point per voxel (also at inference) and returns voxels in ascending
order of an FNV-style 64-bit hash of their grid coordinates (multiply by the prime, then XOR, per
axis). Here the random choice takes an explicit seed or `np.random.RandomState`, which draws
exactly what Sonata's global `np.random.randint` draws after `np.random.seed(seed)`, so a sample
is replayable. `inverse` maps every raw point to its voxel row.
"""

from __future__ import annotations

import dataclasses

import numpy as np

FNV_OFFSET = np.uint64(14695981039346656037)
FNV_PRIME = np.uint64(1099511628211)
GRID_RANGE_M = (0.005, 0.10)  # paper: 5 mm to 10 cm
CELLS_PER_MEAN_RANGE = 100  # metric grid = mean point range / 100, clipped to GRID_RANGE_M


@dataclasses.dataclass(frozen=True)
class GridSample:
  grid_coord: np.ndarray  # [M, 3] int64, non-negative voxel coordinates of the kept points
  index: np.ndarray  # [M] int64, raw point kept for each voxel
  inverse: np.ndarray  # [N] int64, voxel row of every raw point
  grid_size: float
  min_coord: np.ndarray  # [3] float, metres: the grid's origin in the input frame


def fnv_hash(grid_coord: np.ndarray) -> np.ndarray:
  """Sonata's fnv_hash_vec: [N, 3] non-negative ints -> [N] uint64."""
  g = np.asarray(grid_coord).astype(np.uint64)
  h = np.full(len(g), FNV_OFFSET, np.uint64)
  with np.errstate(over="ignore"):
    for j in range(g.shape[1]):
      h = (h * FNV_PRIME) ^ g[:, j]
  return h


def center_shift(coord: np.ndarray) -> np.ndarray:
  """[3] Sonata's CenterShift(apply_z=True): (x, y) centre of the bounding box, z minimum, in
  coord's dtype (upstream subtracts it in place from float32 coordinates)."""
  low, high = coord.min(0), coord.max(0)
  return np.array([(low[0] + high[0]) / 2, (low[1] + high[1]) / 2, low[2]], coord.dtype)


def grid_sample(coord: np.ndarray, grid_size: float,
                rng: int | np.random.RandomState = 0) -> GridSample:
  """One random point per voxel of size `grid_size` (metres or scene units)."""
  coord = np.asarray(coord)
  if coord.ndim != 2 or coord.shape[1] != 3 or len(coord) == 0:
    raise ValueError(f"coord must be a non-empty [N, 3] array, got shape {coord.shape}")
  if not np.all(np.isfinite(coord)):
    raise ValueError(f"coord has {int(np.sum(~np.isfinite(coord)))} non-finite values")
  if not grid_size > 0:
    raise ValueError(f"grid_size must be > 0, got {grid_size}")
  rng = rng if isinstance(rng, np.random.RandomState) else np.random.RandomState(rng)
  shift = center_shift(coord)
  grid = np.floor((coord - shift) / np.asarray(grid_size)).astype(np.int64)
  origin = grid.min(0)
  grid -= origin
  key = fnv_hash(grid)
  order = np.argsort(key)  # Sonata's default (unstable) sort: same ties as upstream
  _, run_of_sorted, count = np.unique(key[order], return_inverse=True, return_counts=True)
  start = np.cumsum(np.insert(count, 0, 0)[:-1])
  index = order[start + rng.randint(0, count.max(), count.size) % count]
  inverse = np.zeros(len(coord), np.int64)
  inverse[order] = run_of_sorted
  return GridSample(grid[index], index.astype(np.int64), inverse, float(grid_size),
                    shift + origin * grid_size)


def adaptive_grid_size(coord: np.ndarray, is_metric: bool, max_points: int = 20000,
                       seed: int = 0) -> float:
  """DRS-VPT's grid size.

  Metric scans: mean distance of the points from their centroid / 100, clipped to 5 mm-10 cm
  (9.5 cm for the shared KITTI sweep, near the benchmark's 0.1 m voxel; 1-2 cm for a room). Non-metric clouds: the
  median nearest-neighbour distance (on a seeded subsample of `max_points`). The paper gives
  the range and the non-metric rule but not the metric formula; this one is our choice.
  """
  coord = np.asarray(coord, np.float64)
  if len(coord) < 2:
    raise ValueError(f"need at least 2 points to choose a grid size, got {len(coord)}")
  if is_metric:
    mean_range = float(np.mean(np.linalg.norm(coord - coord.mean(0), axis=1)))
    return float(np.clip(mean_range / CELLS_PER_MEAN_RANGE, *GRID_RANGE_M))
  from scipy.spatial import cKDTree  # noqa: PLC0415
  if len(coord) > max_points:
    coord = coord[np.random.default_rng(seed).choice(len(coord), max_points, replace=False)]
  dist, _ = cKDTree(coord).query(coord, k=2)
  nn = dist[:, 1][dist[:, 1] > 0]
  if nn.size == 0:
    raise ValueError("all points coincide; no grid size can be derived")
  return float(np.median(nn))
