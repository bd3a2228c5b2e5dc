"""The refinement's static settings (AlignConfig) and one pyramid level's features
(PyramidLevel)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax

from drs_vpt_jax.align.robust import RobustKernel

Array = jax.Array

CPU_CHUNK = 1024


@dataclasses.dataclass(frozen=True)
class AlignConfig:
  """Static settings of the refinement (hashable: safe as a jit static argument)."""
  num_iters: int = 5  # Gauss-Newton iterations per level (paper: five)
  robust: RobustKernel = RobustKernel("cauchy", 0.1)
  border: float = 2.0  # pixels excluded at the map edge, at every level
  min_depth: float = 1e-3  # metres; closer points are invalid
  min_points: int = 10  # fewer valid points: the element keeps its pose and fails
  rcond: float = 1e-6  # singularity threshold on the Jacobi-scaled Hessian's pivots
  # Unit features where they meet: each point's, and the map's bilinear sample normalised
  # after sampling (residuals.linearize; PixLoc's unit features without the pull towards cell
  # centres that normalising the cells before interpolating adds).
  normalize_features: bool = True
  detach_between_levels: bool = True
  remat: bool = False  # jax.checkpoint each iteration (memory for backward)
  # Points per block when accumulating the normal equations (cache blocking). None: by the
  # platform compiled for (utils.platform.by_platform): 1024 on CPU (linear in N; 1.8x faster at
  # N = 50k, measured), one block on GPU/TPU (points padded to a multiple of 1024 either way).
  chunk_size: int | None = None
  # Batch elements solved with jax.vmap ("vmap") or one after another with lax.map ("map").
  # On a single-threaded CPU, map is 1.6x faster at batch 8 x 20k points (XLA:CPU's batched
  # gathers are slow); with 2 threads vmap is 1.1-1.3x faster, as on GPU/TPU (RESULTS.md).
  batch_mode: str = "vmap"
  # The normal equations in one fused pass on CPU (align/fused.py: a C++ kernel through XLA's
  # FFI, built on first use; float32, not differentiated). False: XLA's ops everywhere.
  fused_cpu: bool = True

  def __post_init__(self):
    if self.batch_mode not in ("map", "vmap"):
      raise ValueError(f"batch_mode must be 'map' or 'vmap', got {self.batch_mode!r}")

  def points_per_chunk(self, num_points: int) -> int:
    """The block the point axis is padded to (the CPU block when chunk_size is None)."""
    return max(1, min(self.chunk_size or CPU_CHUNK, num_points))


class PyramidLevel(NamedTuple):
  """Features of one level: the scan side per point, the image side per pixel.

  Shapes are batched [B, ...] as below, or per element (no B) inside the vmapped solver.
  """
  point_features: Array  # [B, N, D]
  point_weights: Array  # [B, N]  w_P; zero for padded points
  image_features: Array  # [B, h, w, D]
  image_weights: Array  # [B, h, w]  w_I
