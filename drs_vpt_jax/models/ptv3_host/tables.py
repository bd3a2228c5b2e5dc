"""Index tables of one level of a single cloud: attention patches, 3x3x3 neighbours, pooling.

All take and return int64 NumPy arrays; `structure.py` assembles them per level and pads them.
"""

from __future__ import annotations

import numpy as np

NUM_NEIGHBOURS = 27


def patch_tables(order: np.ndarray, patch_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Serialized patches of one curve order, with Sonata's (flash-attention) semantics.

  order [n]: point index at each curve position. n > K: ceil(n / K) patches of K consecutive
  curve positions, the last one being exactly the last K points (it overlaps its predecessor,
  so no patch is ever partly empty); n <= K: one patch of the n points.
  Returns gather [P, K] (point index per slot; n for an empty slot), key_valid [P, K] and
  unpatch [n] (flat slot P * K index holding each point's output: its first occurrence).
  """
  n, k = len(order), patch_size
  num_patches = max(1, -(-n // k))
  starts = np.maximum(0, np.minimum(np.arange(num_patches) * k, n - k))
  position = starts[:, None] + np.arange(k)[None, :]
  key_valid = position < n
  gather = np.where(key_valid, np.append(order, n)[np.minimum(position, n)], n)
  t = np.arange(n)
  patch = np.minimum(t // k, num_patches - 1)
  unpatch = np.empty(n, np.int64)
  unpatch[order] = patch * k + t - starts[patch]
  return gather.astype(np.int64), key_valid, unpatch


def _linear_key(grid_coord: np.ndarray) -> tuple[np.ndarray, int]:
  """key = x << 2b | y << b | z with b bits per axis: numeric order = lexicographic (x, y, z)."""
  bits = int(np.max(grid_coord, initial=0) + 1).bit_length()
  g = np.asarray(grid_coord, np.int64)
  return (g[:, 0] << (2 * bits)) | (g[:, 1] << bits) | g[:, 2], bits


def neighbour_table(grid_coord: np.ndarray) -> np.ndarray:
  """[n, 27] int32 row of the voxel at each offset d in {-1, 0, 1}^3, or n where there is none.

  Offset index k = 9 (dx + 1) + 3 (dy + 1) + (dz + 1): spconv's [Cout, kx, ky, kz, Cin] kernel
  flattened in that order (submanifold cross-correlation, out[p] = sum_d W[d] in[p + d]).
  The key is linear in the coordinates (shifted by +1 so no offset leaves its bit field), so the
  queries of one offset are the sorted keys plus a constant; the relation is symmetric, so 13
  searches fill all 26 off-centre columns.
  """
  n = len(grid_coord)
  keys, bits = _linear_key(np.asarray(grid_coord, np.int64) + 1)
  sort = np.argsort(keys)
  sorted_keys = keys[sort]
  table = np.full((n, NUM_NEIGHBOURS), n, np.int32)  # int32: what the device reads
  table[:, 13] = np.arange(n)
  offsets = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1).reshape(-1, 3)
  for k in range(14, NUM_NEIGHBOURS):  # the positive half; k and 26 - k are opposite offsets
    dx, dy, dz = offsets[k]
    q = sorted_keys + ((dx << (2 * bits)) + (dy << bits) + dz)
    pos = np.minimum(np.searchsorted(sorted_keys, q), n - 1)
    hit = sorted_keys[pos] == q
    src, dst = sort[hit], sort[pos[hit]]
    table[src, k] = dst
    table[dst, NUM_NEIGHBOURS - 1 - k] = src
  return table


def grid_pool(grid_coord: np.ndarray, stride: int = 2) -> tuple[np.ndarray, np.ndarray]:
  """Sonata's GridPooling structure: coarse voxels (grid // stride) in lexicographic (x, y, z)
  order [m, 3] (torch.unique(dim=0, sorted=True)) and the child id of every point [n]."""
  coarse = np.asarray(grid_coord, np.int64) // stride
  keys, _ = _linear_key(coarse)
  _, first, cluster = np.unique(keys, return_index=True, return_inverse=True)
  return coarse[first], cluster.reshape(-1).astype(np.int64)
