"""Pinhole camera: projection with validity, its Jacobian, unprojection, rays, level scaling.

OpenCV frame (+x right, +y down, +z forward); pixel centres at integer coordinates, so a
W-pixel-wide image spans u in [-0.5, W - 0.5] and sampling is valid on [0, W - 1].
Intrinsics are K [..., 3, 3] = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def focal_center(K: Array) -> tuple[Array, Array]:
  """(fx, fy) [..., 2] and (cx, cy) [..., 2] of K [..., 3, 3]."""
  return (jnp.stack([K[..., 0, 0], K[..., 1, 1]], -1),
          jnp.stack([K[..., 0, 2], K[..., 1, 2]], -1))


def intrinsics(fx, fy, cx, cy, dtype=jnp.float32) -> Array:
  """K [..., 3, 3] from broadcastable focal lengths and principal points."""
  fx, fy, cx, cy = (jnp.asarray(a, dtype) for a in (fx, fy, cx, cy))
  fx, fy, cx, cy = jnp.broadcast_arrays(fx, fy, cx, cy)
  o, i = jnp.zeros_like(fx), jnp.ones_like(fx)
  return jnp.stack([jnp.stack([fx, o, cx], -1), jnp.stack([o, fy, cy], -1),
                    jnp.stack([o, o, i], -1)], -2)


def scale_intrinsics(K: Array, scale_xy) -> Array:
  """K for an image resized by (sx, sy): f' = f s, c' = (c + 0.5) s - 0.5 (pixel centres)."""
  s = jnp.broadcast_to(jnp.asarray(scale_xy, K.dtype), K.shape[:-2] + (2,))
  f, c = focal_center(K)
  f, c = f * s, (c + 0.5) * s - 0.5
  return intrinsics(f[..., 0], f[..., 1], c[..., 0], c[..., 1], K.dtype)


def map_intrinsics(K: Array, scale_xy, offset_xy) -> Array:
  """K of a feature map whose cell d sits at image pixel x = a d + b (per axis, pixel centres):
  f' = f / a, c' = (c - b) / a. scale_intrinsics(K, s) is a = 1 / s, b = (1 / s - 1) / 2."""
  a = jnp.broadcast_to(jnp.asarray(scale_xy, K.dtype), K.shape[:-2] + (2,))
  b = jnp.broadcast_to(jnp.asarray(offset_xy, K.dtype), K.shape[:-2] + (2,))
  f, c = focal_center(K)
  f, c = f / a, (c - b) / a
  return intrinsics(f[..., 0], f[..., 1], c[..., 0], c[..., 1], K.dtype)


def in_image(uv: Array, image_hw: tuple[int, int], border: float = 0.0) -> Array:
  """Whether uv [..., 2] lies in [border, size - 1 - border] on both axes."""
  h, w = image_hw
  return ((uv[..., 0] >= border) & (uv[..., 0] <= w - 1 - border)
          & (uv[..., 1] >= border) & (uv[..., 1] <= h - 1 - border))


def project(p_cam: Array, K: Array, image_hw: tuple[int, int], border: float = 0.0,
            min_depth: float = 1e-3) -> tuple[Array, Array]:
  """Pixels uv [..., N, 2] of camera-frame points [..., N, 3] and a validity mask [..., N].

  Valid means depth > min_depth and inside the image minus `border` pixels. Depth is clamped
  to min_depth before dividing, so invalid points still give finite coordinates.
  """
  f, c = focal_center(K)
  z = p_cam[..., 2:3]
  zc = jnp.maximum(z, min_depth)
  uv = p_cam[..., :2] / zc * f[..., None, :] + c[..., None, :]
  valid = (z[..., 0] > min_depth) & in_image(uv, image_hw, border)
  return uv, valid


def project_jacobian(p_cam: Array, K: Array, min_depth: float = 1e-3) -> Array:
  """d uv / d p_cam [..., N, 2, 3] at the same clamped depth as `project`."""
  f, _ = focal_center(K)
  fx, fy = f[..., 0:1], f[..., 1:2]
  x, y = p_cam[..., 0], p_cam[..., 1]
  inv_z = 1.0 / jnp.maximum(p_cam[..., 2], min_depth)
  o = jnp.zeros_like(x)
  return jnp.stack([
      jnp.stack([fx * inv_z, o, -fx * x * inv_z**2], -1),
      jnp.stack([o, fy * inv_z, -fy * y * inv_z**2], -1),
  ], -2)


def unproject(uv: Array, depth: Array, K: Array) -> Array:
  """Camera-frame points [..., N, 3] at z = depth [..., N] behind pixels uv [..., N, 2]."""
  f, c = focal_center(K)
  xy = (uv - c[..., None, :]) / f[..., None, :]
  return jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], -1) * depth[..., None]


def rays(uv: Array, K: Array) -> Array:
  """Unit ray directions [..., N, 3] through pixels uv [..., N, 2]."""
  d = unproject(uv, jnp.ones(uv.shape[:-1], uv.dtype), K)
  return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def pixel_grid(h: int, w: int, dtype=jnp.float32) -> Array:
  """Pixel centres [h * w, 2] as (u, v), row-major."""
  v, u = jnp.meshgrid(jnp.arange(h, dtype=dtype), jnp.arange(w, dtype=dtype), indexing="ij")
  return jnp.stack([u.ravel(), v.ravel()], -1)
