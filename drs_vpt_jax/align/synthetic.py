"""Synthetic alignment problems with a known answer, for tests, the demo and benchmarks.

Each level's image feature map is an independent smooth random field, normalised to unit
length per pixel (as `AlignConfig.normalize_features` would make it); its correlation length
is given in pixels of that level, so coarse levels are smooth over a larger part of the image,
as a learned pyramid is. Scan points are placed at random pixels and depths in front of the
ground-truth camera, and each point's feature at each level is the exact bilinear sample of
that level's map at its ground-truth projection, so the ground-truth pose is an exact zero of
every residual. (Use `normalize_features=False` with these problems: renormalising a bilinear
blend of unit vectors would move the zero.) Deterministic given the seed.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align.types import PyramidLevel
from drs_vpt_jax.align.refine import level_intrinsics


class AlignmentProblem(NamedTuple):
  T_gt: jax.Array  # [B, 4, 4] T_cam_scan
  points: jax.Array  # [B, N, 3] scan frame
  K: jax.Array  # [B, 3, 3] full resolution
  levels: tuple[PyramidLevel, ...]  # coarse to fine
  image_hw: tuple[int, int]
  level_strides: tuple[float, ...]


def smooth_field(rng: np.random.Generator, h: int, w: int, d: int, corr_px: float
                 ) -> np.ndarray:
  """White noise low-passed by a Gaussian of std `corr_px` pixels (via FFT): [h, w, d]."""
  noise = rng.standard_normal((d, h, w))
  fy, fx = np.fft.fftfreq(h)[:, None], np.fft.rfftfreq(w)[None, :]
  gain = np.exp(-2 * (np.pi * corr_px)**2 * (fx**2 + fy**2))
  field = np.fft.irfft2(np.fft.rfft2(noise) * gain, s=(h, w))
  return np.moveaxis(field, 0, -1)


def unit_field(rng, h, w, d, corr_px) -> np.ndarray:
  f = smooth_field(rng, h, w, d, corr_px)
  return (f / np.linalg.norm(f, axis=-1, keepdims=True)).astype(np.float32)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
  q = rng.standard_normal(4)
  return np.asarray(geo.quat_to_matrix(jnp.asarray(q / np.linalg.norm(q))), np.float64)


def perturb(T: jax.Array, rot_deg: float, trans: float, rng: np.random.Generator) -> jax.Array:
  """exp(delta) @ T with a rotation of exactly `rot_deg` about a random axis and a translation
  of norm `trans` in a random direction (camera frame), per batch element. T [B, 4, 4]."""
  b = T.shape[0]
  axis = rng.standard_normal((b, 3))
  axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
  direction = rng.standard_normal((b, 3))
  direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
  R = geo.so3_exp(jnp.asarray(axis * np.deg2rad(rot_deg), T.dtype))
  delta = geo.make_pose(R, jnp.asarray(direction * trans, T.dtype))
  return geo.matmul(delta, T)


def make_problem(seed: int = 0, *, batch: int = 1, num_points: int = 2000, dim: int = 24,
                 image_hw: tuple[int, int] = (392, 518),
                 level_scales: tuple[float, ...] = (0.25, 0.5, 1.0),
                 corr_px: tuple[float, ...] = (4.0, 4.0, 4.0),
                 depth_range: tuple[float, float] = (4.0, 12.0),
                 focal: float | None = None) -> AlignmentProblem:
  """A batch of consistent problems; corr_px is per level, in that level's pixels."""
  rng = np.random.default_rng(seed)
  h, w = image_hw
  f = focal if focal is not None else 0.9 * w
  K = np.tile(np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], np.float32),
              (batch, 1, 1))
  T_gt = np.tile(np.eye(4), (batch, 1, 1))
  for i in range(batch):
    T_gt[i, :3, :3] = random_rotation(rng)
    T_gt[i, :3, 3] = rng.normal(scale=5.0, size=3)
  T_gt = jnp.asarray(T_gt, jnp.float32)

  uv = rng.uniform([0, 0], [w - 1, h - 1], (batch, num_points, 2)).astype(np.float32)
  depth = rng.uniform(*depth_range, (batch, num_points)).astype(np.float32)
  p_cam = geo.unproject(jnp.asarray(uv), jnp.asarray(depth), jnp.asarray(K))
  points = geo.transform(geo.inverse(T_gt), p_cam)

  levels = []
  for scale, corr in zip(level_scales, corr_px):
    lh, lw = round(h * scale), round(w * scale)
    maps = np.stack([unit_field(rng, lh, lw, dim, corr) for _ in range(batch)])
    conf = 1 / (1 + np.exp(-2 * np.stack([smooth_field(rng, lh, lw, 1, corr)[..., 0] * 20
                                          for _ in range(batch)])))
    K_level = level_intrinsics(jnp.asarray(K), image_hw, (lh, lw))
    uv_level, _ = geo.project(p_cam, K_level, (lh, lw))
    feats = jax.vmap(lambda m, u: geo.bilinear_sample(m, u)[0])(jnp.asarray(maps), uv_level)
    levels.append(PyramidLevel(
        point_features=feats,
        point_weights=jnp.asarray(rng.uniform(0.5, 1.0, (batch, num_points)), jnp.float32),
        image_features=jnp.asarray(maps),
        image_weights=jnp.asarray(conf, jnp.float32)))
  strides = tuple(w / round(w * s) for s in level_scales)
  return AlignmentProblem(T_gt, points, jnp.asarray(K), tuple(levels), image_hw, strides)
