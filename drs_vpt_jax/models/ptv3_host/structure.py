"""Per-cloud Sonata structure for all encoder stages, and its padding to static buckets.

`build_structure` follows Sonata's forward: grid-sample the scan, serialize the voxels in four
orders, then per stage build attention patches for every order slot and 3x3x3 neighbours, and
pool by stride 2 (lexicographic coarse voxels) into the next stage, which is serialized again at
its own adaptive depth. Sonata draws a random permutation of the four orders at every stage
(also at eval); here it is an explicit input, `order_permutations`, so a forward is replayable.
Block i of a stage uses order slot i % 4.

`pad_structure` turns it into int32 arrays of static shape: per stage a row cap N_s (a multiple of
the patch size), masks, and sentinels pointing at an appended zero row (index N_s), so the jitted
encoder gathers without branching; -1 marks padded rows in pooling maps (segment ops drop it).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from drs_vpt_jax.models.ptv3_host import grid_sample as gs
from drs_vpt_jax.models.ptv3_host import serialization, tables

NUM_STAGES = 5
PATCH_SIZE = 1024
# Row caps: every stage takes the smallest multiple of the patch size in CAP_STEPS that holds it
# (and no more than the stage before); level 0 draws from BUCKETS, the same ladder up to 128K. Pooling shrinks dense
# surfaces about 4x per stage but sparse LiDAR much less (the shared KITTI sweep keeps
# 1 / .47 / .19 / .07 / .03 of its voxels per stage at 10 cm, 1 / .83 / .55 / .28 / .12 at
# 1.9 cm), so fixed ratios would either overflow or waste most of the compute.
CAP_STEPS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128)
BUCKETS = tuple(m * PATCH_SIZE for m in CAP_STEPS)


@dataclasses.dataclass
class Stage:
  grid_coord: np.ndarray  # [n, 3]
  coord: np.ndarray  # [n, 3] float: the kept point (stage 0), else the mean of its children
  depth: int  # serialization depth (adaptive)
  order: np.ndarray  # [4, n] point at each curve position, in the stage's permuted slot order
  permutation: np.ndarray  # [4] order (index into CloudStructure.orders) held by each slot
  gather: np.ndarray  # [4, P, K] point per patch slot (n = empty)
  key_valid: np.ndarray  # [4, P, K]
  unpatch: np.ndarray  # [4, n] flat slot holding each point's output
  neighbours: np.ndarray  # [n, 27] (n = none)
  cluster: np.ndarray | None  # [n] child in the next stage; None at the last stage

  @property
  def size(self) -> int:
    return len(self.grid_coord)


@dataclasses.dataclass
class CloudStructure:
  sample: gs.GridSample  # level-0 voxelization of the raw scan
  stages: list[Stage]
  orders: tuple[str, ...] = serialization.ORDERS

  def curve(self, order: str, stage: int = 0) -> np.ndarray:
    """[n] points of a stage along the named curve (e.g. "hilbert")."""
    s = self.stages[stage]
    slot = int(np.flatnonzero(np.asarray(s.permutation) == self.orders.index(order))[0])
    return s.order[slot]


def order_permutations(seed: int | np.random.Generator, num_stages: int = NUM_STAGES,
                       num_orders: int = len(serialization.ORDERS)) -> np.ndarray:
  """[num_stages, num_orders] random permutations of the order slots (Sonata's shuffle_orders)."""
  rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
  return np.stack([rng.permutation(num_orders) for _ in range(num_stages)])


def _stage(grid_coord: np.ndarray, coord: np.ndarray, permutation: np.ndarray,
           orders: tuple[str, ...], patch_size: int, last: bool
           ) -> tuple[Stage, np.ndarray | None, np.ndarray | None]:
  depth = serialization.adaptive_depth(grid_coord)
  _, order, _ = serialization.serialize(grid_coord, orders, depth=depth)
  order = order[permutation]
  patches = [tables.patch_tables(o, patch_size) for o in order]
  coarse, cluster, coarse_coord = None, None, None
  if not last:
    coarse, cluster = tables.grid_pool(grid_coord)
    counts = np.bincount(cluster, minlength=len(coarse))[:, None]
    coarse_coord = np.stack([np.bincount(cluster, coord[:, a], len(coarse)) for a in range(3)],
                            1) / counts
  stage = Stage(grid_coord, coord, depth, order, np.asarray(permutation), np.stack([p[0] for p in patches]),
                np.stack([p[1] for p in patches]), np.stack([p[2] for p in patches]),
                tables.neighbour_table(grid_coord), cluster)
  return stage, coarse, coarse_coord


def build_structure(coord: np.ndarray, grid_size: float, permutations: np.ndarray,
                    sample_seed: int | np.random.RandomState = 0, *,
                    orders: tuple[str, ...] = serialization.ORDERS,
                    patch_size: int = PATCH_SIZE) -> CloudStructure:
  """All stages of one raw scan coord [N, 3]; permutations [num_stages, len(orders)]."""
  sample = gs.grid_sample(coord, grid_size, sample_seed)
  grid, points = sample.grid_coord, np.asarray(coord, np.float64)[sample.index]
  stages = []
  for s, permutation in enumerate(np.asarray(permutations)):
    stage, grid, points = _stage(grid, points, permutation, orders, patch_size,
                                 s == len(permutations) - 1)
    stages.append(stage)
  return CloudStructure(sample, stages, tuple(orders))


def stage_cap(n: int, patch_size: int = PATCH_SIZE) -> int:
  """Smallest cap for n rows: a power of two (>= 16) up to the patch size, then CAP_STEPS."""
  if n <= patch_size:
    return min(patch_size, max(16, 1 << max(0, n - 1).bit_length()))
  step = next((m * patch_size for m in CAP_STEPS if m * patch_size >= n), None)
  return step if step is not None else -(-n // patch_size) * patch_size


def choose_bucket(structure: CloudStructure, buckets: tuple[int, ...] = BUCKETS,
                  patch_size: int = PATCH_SIZE) -> tuple[int, ...]:
  """Static row caps per stage; ValueError if level 0 exceeds the largest bucket.

  A stage of at most one patch gets a power-of-two cap below the patch size (its single patch
  is then that short), so the deep stages of a small cloud do not pay for 1024 rows.
  """
  sizes = [s.size for s in structure.stages]
  level0 = next((b for b in sorted(buckets) if b >= sizes[0]), None)
  if level0 is None:
    raise ValueError(f"cloud with {sizes[0]} voxels exceeds the largest bucket {max(buckets)}: "
                     "raise the grid size or subsample")
  caps = [min(level0, stage_cap(sizes[0], patch_size))]
  for n in sizes[1:]:
    caps.append(min(caps[-1], stage_cap(n, patch_size)))
  return tuple(caps)


def pad_structure(structure: CloudStructure, caps: tuple[int, ...], raw_cap: int,
                  patch_size: int = PATCH_SIZE) -> dict[str, np.ndarray]:
  """Static-shape int32 tables (keys below, s = stage) for caps N_s and `raw_cap` raw points.

  valid_s [N_s] bool; coord_s [N_s, 3] float32 (Sonata's segment-mean coordinates, 0 padded);
  neighbours_s [N_s, 27] (sentinel N_s); gather_s [4, P_s, K] (sentinel
  N_s), key_valid_s [4, P_s, K]; unpatch_s [4, N_s] (0 on padded rows); cluster_s [N_s]
  (-1 on padded rows, for s < last); size_s []; raw_to_voxel [raw_cap] (sentinel N_0);
  voxel_index [N_0] raw point kept per voxel (-1 padded).
  """
  out: dict[str, np.ndarray] = {}
  for s, (stage, cap) in enumerate(zip(structure.stages, caps)):
    n = stage.size
    if n > cap:
      raise ValueError(f"stage {s} has {n} points, more than its cap {cap}")
    k = min(patch_size, cap)  # a cap below the patch size means one patch of `cap` slots
    p = -(-cap // k)
    orders = len(stage.order)
    gather = np.full((orders, p, k), cap, np.int32)
    key_valid = np.zeros((orders, p, k), bool)
    used = stage.gather.shape[1]
    gather[:, :used] = stage.gather[:, :, :k]
    key_valid[:, :used] = stage.key_valid[:, :, :k]
    gather[:, :used][~key_valid[:, :used]] = cap  # an empty slot points at the zero row
    unpatch = np.zeros((orders, cap), np.int32)
    unpatch[:, :n] = stage.unpatch
    neighbours = np.full((cap, tables.NUM_NEIGHBOURS), cap, np.int32)
    neighbours[:n] = stage.neighbours
    neighbours[:n][stage.neighbours == n] = cap
    coord = np.zeros((cap, 3), np.float32)
    coord[:n] = stage.coord
    out |= {f"valid_{s}": np.arange(cap) < n, f"neighbours_{s}": neighbours, f"coord_{s}": coord,
            f"gather_{s}": gather, f"key_valid_{s}": key_valid, f"unpatch_{s}": unpatch,
            f"size_{s}": np.asarray(n, np.int32)}
    if stage.cluster is not None:
      cluster = np.full(cap, -1, np.int32)
      cluster[:n] = stage.cluster
      out[f"cluster_{s}"] = cluster
  sample = structure.sample
  if len(sample.inverse) > raw_cap:
    raise ValueError(f"{len(sample.inverse)} raw points exceed raw_cap {raw_cap}")
  raw_to_voxel = np.full(raw_cap, caps[0], np.int32)
  raw_to_voxel[:len(sample.inverse)] = sample.inverse
  voxel_index = np.full(caps[0], -1, np.int32)
  voxel_index[:len(sample.index)] = sample.index
  return out | {"raw_to_voxel": raw_to_voxel, "voxel_index": voxel_index}


def stack_padded(clouds: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
  """Batch padded structures of the same caps along a leading axis."""
  keys = clouds[0].keys()
  for c in clouds[1:]:
    if c.keys() != keys or any(c[k].shape != clouds[0][k].shape for k in keys):
      raise ValueError("clouds padded to different caps cannot be batched; pad to one bucket")
  return {k: np.stack([c[k] for c in clouds]) for k in keys}
