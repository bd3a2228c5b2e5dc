"""DINOv2's positional-embedding resampling, reproduced exactly as separable matrices.

Upstream resizes the 37 x 37 table with torch.nn.functional.interpolate(mode="bicubic"):
  - non-register hub models: scale_factor ((h + 0.1) / 37, (w + 0.1) / 37), no antialiasing.
    PyTorch maps output index o to source (o + 0.5) / scale - 0.5 with the *given* scale, so even
    an axis that stays at 37 is resampled when the other is not; cubic A = -0.75, four taps,
    indices clamped to the table;
  - register models: size (h, w) with antialias=True: PIL-style filter, cubic A = -0.5, support
    widened by the downscale factor, taps outside the table dropped, weights renormalised;
  - a 37 x 37 grid returns the table unchanged (both paths).
jax.image.resize matches neither (Keys A = -0.5 everywhere). The matrices are NumPy constants
built at trace time for the static grid size, applied with one einsum per axis in float32.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

GRID = 37  # DINOv2 was trained at 518 = 37 * 14


def _cubic(x: np.ndarray, a: float) -> np.ndarray:
  x = np.abs(x)
  near = ((a + 2) * x - (a + 3)) * x * x + 1
  far = (((x - 5) * x + 8) * x - 4) * a
  return np.where(x <= 1, near, np.where(x < 2, far, 0.0))


@functools.cache
def bicubic_scale_factor_matrix(n_in: int, scale: float) -> np.ndarray:
  """[floor(n_in * scale), n_in] weights of torch bicubic (A = -0.75) given scale_factor."""
  n_out = int(np.floor(n_in * scale))
  src = (np.arange(n_out) + 0.5) / scale - 0.5
  base = np.floor(src)
  t = src - base
  m = np.zeros((n_out, n_in))
  for k in range(-1, 3):
    idx = np.clip(base + k, 0, n_in - 1).astype(int)
    np.add.at(m, (np.arange(n_out), idx), _cubic(t - k, -0.75))
  return m


@functools.cache
def bicubic_antialias_matrix(n_in: int, n_out: int) -> np.ndarray:
  """[n_out, n_in] weights of torch bicubic with antialias=True given an output size."""
  scale = n_in / n_out
  support = 2.0 * max(scale, 1.0)
  inv = 1.0 / max(scale, 1.0)
  m = np.zeros((n_out, n_in))
  for o in range(n_out):
    center = scale * (o + 0.5)
    lo = max(int(center - support + 0.5), 0)
    hi = min(int(center + support + 0.5), n_in)
    j = np.arange(lo, hi)
    w = _cubic((j - center + 0.5) * inv, -0.5)
    m[o, lo:hi] = w / w.sum()
  return m


def resample_matrices(grid_hw: tuple[int, int], antialias: bool,
                      offset: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
  """Row and column matrices taking the 37 x 37 table to grid_hw = (h, w)."""
  h, w = grid_hw
  if antialias:
    return bicubic_antialias_matrix(GRID, h), bicubic_antialias_matrix(GRID, w)
  rows = bicubic_scale_factor_matrix(GRID, (h + offset) / GRID)
  cols = bicubic_scale_factor_matrix(GRID, (w + offset) / GRID)
  if rows.shape[0] != h or cols.shape[0] != w:
    raise ValueError(f"scale-factor resampling gives {rows.shape[0]}x{cols.shape[0]}, "
                     f"not the {h}x{w} patch grid")
  return rows, cols


def resample_patch_embedding(table: jax.Array, grid_hw: tuple[int, int],
                             antialias: bool) -> jax.Array:
  """The patch rows [37 * 37, C] of the table resampled to [h * w, C] (row-major)."""
  if tuple(grid_hw) == (GRID, GRID):
    return table
  rows, cols = resample_matrices(grid_hw, antialias)
  grid = table.astype(jnp.float32).reshape(GRID, GRID, -1)
  out = jnp.einsum("hi,wj,ijc->hwc", jnp.asarray(rows, jnp.float32),
                   jnp.asarray(cols, jnp.float32), grid, precision=jax.lax.Precision.HIGHEST)
  return out.reshape(grid_hw[0] * grid_hw[1], -1).astype(table.dtype)
