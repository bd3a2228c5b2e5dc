"""Which views see the same surfaces, how to sample connected view sets, and map-like scans.

  - `overlap(i -> j)`: the fraction of view i's pixels (depth subsampled to a long side of about
    224) whose back-projected point lands inside view j with matching depth, |z_proj - z_j| <
    0.1 m + 0.005 z (MapAnything's covisibility test without its log-2 temperature term); the
    denominator is all pixels of i, MapAnything's "full" mode.
  - `covisibility_matrix` computes it for every ordered pair of a scene's frames and caches it.
  - `sample_views` draws N connected views: a depth-first random walk on the symmetrised,
    self-normalised matrix thresholded at 0.25 (the paper's 25 %), restarting up to 4 times,
    padding with repeats when the scene is too small; views whose overlap with the scan is below
    the threshold are never drawn. The first view drawn is view 0.
  - `aggregate_clouds` merges nearby clouds into one map-like scan (small-scene datasets):
    each moved into the reference frame, then voxel-downsampled.
  - Sequences of single-view LiDAR items (Argoverse 2, PandaSet, Oxford Spires, GrandTour): a
    frame's depth is its own scan z-buffered into its camera at the covisibility grid
    (`scan_depth`), its pose the camera's in the sequence's world frame (the reader's
    `world_pose`); `CovisibleItems` draws N-view samples inside one group (a sequence and
    camera) whose scan is view 0's, its matrix cached per group (`group_cache`; precomputed for a
    whole root by `python -m drs_vpt_jax.data.precompute`).
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Callable

import numpy as np

from drs_vpt_jax.data.depth_maps import back_project, save_atomic
from drs_vpt_jax.data.sample import relative_to_view0, views_sample
from drs_vpt_jax.data.transforms import voxel_downsample

THRESHOLD = 0.25
# Frames of a LiDAR sequence more than this many apart are not compared (about 5 s at 10 Hz:
# a driving camera has left the scene by then; a full matrix of a 150-sweep log is 22,500
# overlaps, a windowed one 14,000).
WINDOW = 50
DEFAULT_CACHE = os.path.join("~", ".cache", "drs_vpt_jax", "covisibility")


def grid(image_hw: tuple[int, int], K: np.ndarray, long_side: int = 224
         ) -> tuple[int, np.ndarray]:
  """The covisibility grid of an image: every step-th pixel (offset step // 2) for a long side
  of about long_side, and its K: u' = (u - off) / step."""
  step = max(1, int(np.ceil(max(image_hw) / long_side)))
  K = np.asarray(K, np.float64).copy()
  K[:2, :2] /= step
  K[:2, 2] = (K[:2, 2] - step // 2) / step
  return step, K


def subsample_depth(depth: np.ndarray, K: np.ndarray, long_side: int = 224
                    ) -> tuple[np.ndarray, np.ndarray]:
  """The depth map at its covisibility `grid` and that grid's K."""
  step, K = grid(depth.shape, K, long_side)
  return depth[step // 2::step, step // 2::step], K


def overlap(depth_i: np.ndarray, K_i: np.ndarray, T_world_i: np.ndarray, depth_j: np.ndarray,
            K_j: np.ndarray, T_world_j: np.ndarray) -> float:
  """Fraction of view i's pixels seen by view j (depths in metres, 0 = invalid)."""
  h, w = depth_i.shape
  cam_i = back_project(depth_i, K_i)
  T = np.linalg.inv(T_world_j) @ T_world_i
  cam_j = cam_i @ T[:3, :3].T + T[:3, 3]
  zj = cam_j[:, 2]
  front = zj > 1e-6
  uj = np.round(cam_j[:, 0] / np.where(front, zj, 1) * K_j[0, 0] + K_j[0, 2]).astype(np.int64)
  vj = np.round(cam_j[:, 1] / np.where(front, zj, 1) * K_j[1, 1] + K_j[1, 2]).astype(np.int64)
  inside = front & (uj >= 0) & (uj < depth_j.shape[1]) & (vj >= 0) & (vj < depth_j.shape[0])
  dj = np.zeros_like(zj)
  dj[inside] = depth_j[vj[inside], uj[inside]]
  seen = inside & (dj > 0) & (np.abs(zj - dj) < 0.1 + 0.005 * zj)
  return float(np.sum(seen) / (h * w))


def covisibility_matrix(num_frames: int, load: Callable[[int], tuple], cache: str | None = None,
                        long_side: int = 224, window: int | None = None) -> np.ndarray:
  """[F, F] overlap(i -> j); load(i) -> (depth [H, W], K [3, 3], T_world_cam [4, 4]).
  Pairs more than `window` frames apart are 0, not computed (None: all pairs). Cached at
  `cache` (.npy, written whole or not at all) when given: a second call reads it."""
  if cache and os.path.isfile(cache):
    matrix = np.load(cache)
    if matrix.shape == (num_frames, num_frames):
      return matrix
  views = [subsample_depth(d, K, long_side) + (np.asarray(T, np.float64),)
           for d, K, T in (load(i) for i in range(num_frames))]
  reach = num_frames if window is None else window
  matrix = np.zeros((num_frames, num_frames), np.float32)
  for i, a in enumerate(views):
    for j in range(max(0, i - reach), min(num_frames, i + reach + 1)):
      matrix[i, j] = overlap(*a, *views[j])
  if cache:
    save_atomic(cache, matrix)
  return matrix


def adjacency(matrix: np.ndarray, threshold: float = THRESHOLD) -> np.ndarray:
  """Symmetrised, divided by the self-score, diagonal zeroed, thresholded: [F, F] bool."""
  sym = (matrix + matrix.T) / 2
  self_score = np.maximum(np.diagonal(matrix), 1e-8)
  score = sym / self_score[:, None]
  np.fill_diagonal(score, 0.0)
  return score > threshold


def sample_views(matrix: np.ndarray, num_views: int, rng: np.random.Generator,
                 scan_overlap: np.ndarray | None = None, threshold: float = THRESHOLD,
                 restarts: int = 4) -> list[int]:
  """num_views frame indices, a connected set where possible; the first is view 0."""
  allowed = np.ones(len(matrix), bool) if scan_overlap is None else scan_overlap >= threshold
  if not allowed.any():
    raise ValueError("no view overlaps the scan enough to be sampled")
  adj = adjacency(matrix, threshold) & allowed[None] & allowed[:, None]
  best: list[int] = []
  explored = np.zeros(len(matrix), bool)
  for _ in range(restarts + 1):
    candidates = np.flatnonzero(allowed & ~explored)
    if not len(candidates):
      break
    walk = _random_walk(adj, int(rng.choice(candidates)), num_views, rng)
    explored[walk] = True
    if len(walk) > len(best):
      best = walk
    if len(best) == num_views:
      return best
  return best + [int(i) for i in rng.choice(best, num_views - len(best))]


def walk_from(adj: np.ndarray, start: int, num_views: int, rng: np.random.Generator
              ) -> list[int]:
  """num_views frames: a depth-first random walk on adjacency adj [F, F] from `start` (first),
  padded with random repeats of the walk when its component is smaller."""
  walk = _random_walk(adj, start, num_views, rng)
  return walk + [int(j) for j in rng.choice(walk, num_views - len(walk))]


def _random_walk(adj: np.ndarray, start: int, num_views: int, rng: np.random.Generator
                 ) -> list[int]:
  visited, stack = [start], [start]
  while stack and len(visited) < num_views:
    options = [int(j) for j in np.flatnonzero(adj[stack[-1]]) if j not in visited]
    if not options:
      stack.pop()
      continue
    nxt = options[int(rng.integers(len(options)))]
    visited.append(nxt)
    stack.append(nxt)
  return visited


def aggregate_clouds(clouds: list[np.ndarray], T_ref_cloud: list[np.ndarray], voxel: float,
                     seed: int = 0) -> np.ndarray:
  """Clouds [N_k, 3] moved into the reference frame by T_ref_cloud [4, 4], merged, voxelised."""
  merged = np.concatenate([c.astype(np.float64) @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
                           for c, T in zip(clouds, T_ref_cloud)])
  return merged[voxel_downsample(merged, voxel, seed)].astype(np.float32)


class CovisibleSets:
  """Random-access source of N-view samples of one posed-depth scene (depth_maps.PosedDepthScene):
  item i is a connected set drawn by `sample_views` with the generator seeded by (seed, i), the
  scan the scene's map. The covisibility of the split's frames is computed once and cached."""

  def __init__(self, scene, num_views: int, split: str = "train", seed: int = 0,
               cache: str | None = None, long_side: int = 224, threshold: float = THRESHOLD):
    self.scene, self.num_views, self.seed, self.threshold = scene, num_views, seed, threshold
    self.frames = scene.frames(split)
    views = lambda k: (lambda v: (v.depth, v.K, v.T_world_cam))(scene.view(self.frames[k]))
    self.matrix = covisibility_matrix(len(self.frames), views, cache, long_side)

  def __len__(self) -> int:
    return len(self.frames)

  def __getitem__(self, i: int):
    rng = np.random.default_rng([self.seed, int(i)])
    chosen = sample_views(self.matrix, self.num_views, rng, threshold=self.threshold)
    return self.scene.sample([self.frames[k] for k in chosen])


def scan_depth(scan, long_side: int = 224) -> tuple[np.ndarray, np.ndarray]:
  """(z-buffer [h, w] of a reader's `Scan` (readers.base: points, T_cam_scan, its camera's K
  and image size) in that camera at the covisibility grid, the grid's K)."""
  h, w = scan.image_hw
  step, K = grid((h, w), scan.K, long_side)
  hw = (-(-h // step), -(-w // step))
  T = np.asarray(scan.T_cam_scan, np.float64)
  cam = np.asarray(scan.points, np.float64) @ T[:3, :3].T + T[:3, 3]
  cam = cam[cam[:, 2] > 0.1]
  u = np.round(cam[:, 0] / cam[:, 2] * K[0, 0] + K[0, 2]).astype(np.int64)
  v = np.round(cam[:, 1] / cam[:, 2] * K[1, 1] + K[1, 2]).astype(np.int64)
  keep = (u >= 0) & (u < hw[1]) & (v >= 0) & (v < hw[0])
  depth = np.full(hw[0] * hw[1], np.inf)
  np.minimum.at(depth, v[keep] * hw[1] + u[keep], cam[keep, 2])
  return np.where(np.isfinite(depth), depth, 0.0).reshape(hw), K


def cache_folder(cache_dir: str, spec: dict, window: int | None, long_side: int = 224) -> str:
  """cache_dir/<kind>-<digest of the reader's arguments, window, grid>: matrices of one
  reader configuration (PandaSet's LiDAR choice or Spires' mode change the depths)."""
  spec = {k: v for k, v in spec.items() if k not in ("num_views", "seed", "covisibility_cache")}
  key = json.dumps([spec, window, long_side], sort_keys=True, default=str)
  return os.path.join(cache_dir, f"{spec.get('kind', 'source')}-"
                                 f"{hashlib.sha1(key.encode()).hexdigest()[:10]}")


def scene_cache(scene) -> str:
  """Where a posed-depth scene's matrix computed here goes: its cache_dir, keyed by its folder
  and depth (never into the user's dataset folder)."""
  key = f"{os.path.abspath(scene.root)}|{getattr(scene, 'depth_key', '')}"
  return os.path.join(scene.cache_dir, f"{scene.dataset}-{os.path.basename(str(scene.scene))}-"
                                       f"{hashlib.sha1(key.encode()).hexdigest()[:10]}-covis.npy")


def group_cache(folder: str, group: str) -> str:
  """Where a group's matrix is cached: folder/<group, '/' as '__'>.npy."""
  return os.path.join(folder, group.replace("/", "__") + ".npy")


def group_matrix(source, items: list[int], cache: str | None = None, long_side: int = 224,
                 window: int | None = None) -> np.ndarray:
  """[F, F] overlaps of a group's items of a sequence reader (readers.base.Sequence: their
  scans as depth, no image read; `world_pose`)."""
  def load(k):
    depth, K = scan_depth(source.scan(items[k]), long_side)
    return depth, K, source.world_pose(items[k])
  return covisibility_matrix(len(items), load, cache, long_side, window)


def groups(source) -> dict[str, list[int]]:
  """{group name: item indices in source order} of a source with `group(i)`."""
  out: dict[str, list[int]] = {}
  for i in range(len(source)):
    out.setdefault(source.group(i), []).append(i)
  return out


class CovisibleItems:
  """Random-access source of N-view samples of a sequence reader (readers.base.Sequence: items
  grouped by `group(i)`, a sequence and camera in time order; `world_pose(i)`): item i, then a
  depth-first walk from it over its group's covisible items that also see at least 25 % of item
  i's scan, the scan item i's own (the reference scan of the paper's multi-view sampling).
  Matrices are cached per group in `folder` (`cache_folder`)."""

  def __init__(self, source, num_views: int, folder: str, seed: int = 0,
               window: int | None = WINDOW, long_side: int = 224):
    self.source, self.num_views, self.seed = source, num_views, seed
    self.groups = list(groups(source).items())
    self.matrices = [group_matrix(source, items, group_cache(folder, name), long_side, window)
                     for name, items in self.groups]
    self._adjacency = [adjacency(m) for m in self.matrices]
    self._where = {item: (g, k) for g, (_, items) in enumerate(self.groups)
                   for k, item in enumerate(items)}

  def __len__(self) -> int:
    return len(self.source)

  def views(self, i: int) -> list[int]:
    """The source items of sample i, item i first (repeated when its group is too small)."""
    g, k = self._where[int(i)]
    items, matrix = self.groups[g][1], self.matrices[g]
    sees_scan = matrix[k] / max(float(matrix[k, k]), 1e-8) >= THRESHOLD
    adj = self._adjacency[g] & sees_scan[None] & sees_scan[:, None]
    rng = np.random.default_rng([self.seed, int(i)])
    return [items[j] for j in walk_from(adj, k, self.num_views, rng)]

  def __getitem__(self, i: int):
    chosen = self.views(i)
    return views_sample([self.source.image_view(j) for j in chosen], self.source.scan(chosen[0]),
                        relative_to_view0(np.stack([self.source.world_pose(j) for j in chosen])),
                        self.source.dataset)
