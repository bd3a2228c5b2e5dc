"""Space-filling-curve codes of voxel grid coordinates, bit-exact with Sonata's serialization.

Orders: "z", "z-trans", "hilbert", "hilbert-trans" ("-trans" swaps the x and y columns first).
  - z-order: bit i of x, y, z goes to bit 3i + 2, 3i + 1, 3i (x most significant in a triple);
    the value does not depend on the depth as long as the depth covers the coordinates.
  - Hilbert: John Skilling's transpose algorithm (2004) on `depth` bits per axis, axes in
    (x, y, z) order, most significant bit first, then Gray decoding. The code *does* depend on
    the depth: extra leading zero bits still rotate and reflect the sub-curves, so the depth
    must be Sonata's adaptive one, `adaptive_depth`.
A batch index is placed above the curve bits: code = batch << 3 depth | code.
All arithmetic is int64/uint64 NumPy; N points cost O(N depth) vector operations.
"""

from __future__ import annotations

import numpy as np

ORDERS = ("z", "z-trans", "hilbert", "hilbert-trans")
MAX_DEPTH = 16


def adaptive_depth(grid_coord: np.ndarray) -> int:
  """Sonata's depth: bit length of max(grid_coord) + 1 over all clouds and axes, at least 1."""
  depth = int(int(np.max(grid_coord, initial=0)) + 1).bit_length()
  if depth > MAX_DEPTH:
    raise ValueError(f"grid coordinates up to {int(np.max(grid_coord))} need depth {depth} > "
                     f"{MAX_DEPTH}: use a coarser grid (48-bit curve codes)")
  return depth


def z_order_code(grid_coord: np.ndarray, depth: int) -> np.ndarray:
  """Morton codes [N] (int64) of non-negative grid coordinates [N, 3]."""
  g = np.asarray(grid_coord, np.int64)
  code = np.zeros(len(g), np.int64)
  for i in range(depth):
    for axis, shift in ((0, 2), (1, 1), (2, 0)):
      code |= ((g[:, axis] >> i) & 1) << (3 * i + shift)
  return code


def hilbert_code(grid_coord: np.ndarray, depth: int) -> np.ndarray:
  """Hilbert codes [N] (int64) of non-negative grid coordinates [N, 3] on `depth` bits per axis."""
  x = [np.asarray(grid_coord[:, d], np.int64) & ((1 << depth) - 1) for d in range(3)]
  # Skilling's axes-to-transpose, bit planes from the most significant down.
  # Branch-free: with on = bit of axis d in {0, 1}, -on is all ones where set and on - 1 where not.
  for b in range(depth):
    bit = depth - 1 - b
    lower = np.int64((1 << bit) - 1)
    for d in range(3):
      on = (x[d] >> bit) & 1
      x[0] ^= -on & lower  # set: invert the lower bits of axis 0
      if d:
        flip = (x[0] ^ x[d]) & lower & (on - 1)  # clear: exchange lower bits of axes 0 and d
        x[d] ^= flip
        x[0] ^= flip
  # Interleave to one Gray code, most significant (bit plane, axis) first, then Gray -> binary.
  gray = np.zeros(len(x[0]), np.uint64)
  for b in range(depth):
    for d in range(3):
      gray = (gray << np.uint64(1)) | ((x[d] >> (depth - 1 - b)) & 1).astype(np.uint64)
  binary = gray.copy()
  for s in (1, 2, 4, 8, 16, 32):
    binary ^= binary >> np.uint64(s)
  return binary.astype(np.int64)


def encode(grid_coord: np.ndarray, order: str, depth: int,
           batch: np.ndarray | None = None) -> np.ndarray:
  """Curve code [N] (int64) of grid_coord [N, 3] in one of ORDERS, with the batch above it."""
  if order not in ORDERS:
    raise ValueError(f"unknown serialization order {order!r}; expected one of {ORDERS}")
  g = np.asarray(grid_coord, np.int64)
  if g.ndim != 2 or g.shape[1] != 3 or (len(g) and g.min() < 0):
    raise ValueError(f"grid_coord must be non-negative [N, 3] integers, got shape {g.shape}")
  if order.endswith("-trans"):
    g = g[:, [1, 0, 2]]
  code = (hilbert_code if order.startswith("hilbert") else z_order_code)(g, depth)
  if batch is not None:
    b = np.asarray(batch, np.int64)
    num_clouds = int(b.max(initial=0)) + 1
    if 3 * depth + num_clouds.bit_length() > 63:  # Sonata's assert, on the number of clouds
      raise ValueError(f"{num_clouds} clouds do not fit above {3 * depth} code bits")
    code = (b << (3 * depth)) | code
  return code


def serialize(grid_coord: np.ndarray, orders: tuple[str, ...] = ORDERS,
              batch: np.ndarray | None = None, depth: int | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Codes, orders (argsort) and inverse permutations, each [len(orders), N] int64.

  Codes are unique when there is one point per voxel, so the sort is unambiguous.
  """
  depth = adaptive_depth(grid_coord) if depth is None else depth
  codes = np.stack([encode(grid_coord, o, depth, batch) for o in orders])
  perm = np.argsort(codes, axis=1, kind="stable")
  inverse = np.empty_like(perm)
  np.put_along_axis(inverse, perm, np.arange(perm.shape[1])[None].repeat(len(orders), 0), 1)
  return codes, perm, inverse
