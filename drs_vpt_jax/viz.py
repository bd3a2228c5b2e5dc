"""Pictures: scan overlays coloured by depth or any per-point value, feature PCA images,
side-by-side panels, PNG output.

NumPy and Pillow only (host side); inputs may be JAX or NumPy arrays.
"""

from __future__ import annotations

import os

import numpy as np
from PIL import Image, ImageDraw

# Anchor colours of a perceptually ordered near-to-far map (blue, cyan, green, yellow, red).
_ANCHORS = np.array([[48, 18, 160], [30, 150, 230], [60, 210, 110], [240, 220, 40],
                     [200, 30, 20]], np.float64)


def colormap(x: np.ndarray) -> np.ndarray:
  """Values in [0, 1] [...] -> uint8 RGB [..., 3], piecewise linear through _ANCHORS."""
  x = np.clip(np.asarray(x, np.float64), 0.0, 1.0) * (len(_ANCHORS) - 1)
  i = np.minimum(np.floor(x).astype(int), len(_ANCHORS) - 2)
  a = (x - i)[..., None]
  return ((1 - a) * _ANCHORS[i] + a * _ANCHORS[i + 1]).astype(np.uint8)


def normalize_robust(x: np.ndarray, lo_pct: float = 2.0, hi_pct: float = 98.0) -> np.ndarray:
  """Scale to [0, 1] between two percentiles of the finite values."""
  x = np.asarray(x, np.float64)
  finite = x[np.isfinite(x)]
  if finite.size == 0:
    return np.zeros_like(x)
  lo, hi = np.percentile(finite, [lo_pct, hi_pct])
  return np.clip((x - lo) / max(hi - lo, 1e-12), 0.0, 1.0)


def feature_pca_rgb(features: np.ndarray) -> np.ndarray:
  """[H, W, D] (or [N, D]) features -> uint8 RGB of the first three principal components."""
  f = np.asarray(features, np.float64)
  flat = f.reshape(-1, f.shape[-1])
  flat = np.where(np.isfinite(flat), flat, 0.0)
  centred = flat - flat.mean(0)
  _, _, vt = np.linalg.svd(centred[::max(1, len(centred) // 20000)], full_matrices=False)
  comps = centred @ vt[:3].T
  if comps.shape[1] < 3:
    comps = np.pad(comps, ((0, 0), (0, 3 - comps.shape[1])))
  rgb = np.stack([normalize_robust(comps[:, k]) for k in range(3)], -1)
  return (rgb * 255).astype(np.uint8).reshape(f.shape[:-1] + (3,))


def overlay_points(image: np.ndarray, uv: np.ndarray, values: np.ndarray, valid: np.ndarray,
                   radius: int = 1, value_range: tuple[float, float] | None = None,
                   depth: np.ndarray | None = None) -> np.ndarray:
  """Draw points uv [N, 2] coloured by values [N] (e.g. depth) on a uint8 RGB image copy.

  Only `valid` [N] points are drawn, farthest first when `depth` [N] is given (else by value).
  """
  uv, values, valid = np.asarray(uv), np.asarray(values), np.asarray(valid, bool)
  if value_range is None:
    v = values[valid]
    value_range = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
  lo, hi = value_range
  colours = colormap((values - lo) / max(hi - lo, 1e-12))
  img = Image.fromarray(np.asarray(image, np.uint8).copy())
  draw = ImageDraw.Draw(img)
  far_first = np.argsort(-(values if depth is None else np.asarray(depth)))
  for n in far_first[valid[far_first]]:
    u, v = uv[n]
    draw.ellipse([u - radius, v - radius, u + radius, v + radius], fill=tuple(colours[n]))
  return np.asarray(img)


def panel(images: list[np.ndarray], titles: list[str] | None = None, gap: int = 6) -> np.ndarray:
  """Images side by side on a white background, each optionally titled."""
  title_h = 16 if titles else 0
  h = max(im.shape[0] for im in images) + title_h
  w = sum(im.shape[1] for im in images) + gap * (len(images) - 1)
  canvas = Image.new("RGB", (w, h), (255, 255, 255))
  draw = ImageDraw.Draw(canvas)
  x = 0
  for k, im in enumerate(images):
    canvas.paste(Image.fromarray(np.asarray(im, np.uint8)), (x, title_h))
    if titles:
      draw.text((x + 4, 2), titles[k], fill=(0, 0, 0))
    x += im.shape[1] + gap
  return np.asarray(canvas)


def save_png(path: str, image: np.ndarray) -> str:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  Image.fromarray(np.asarray(image, np.uint8)).save(path)
  return path


def similarity_map(image_features: np.ndarray, query: np.ndarray) -> np.ndarray:
  """Cosine similarity [h, w] in [-1, 1] of a point feature query [D] with every pixel of
  image_features [h, w, D] (the paper's Fig. 3 heatmaps). For D = 1 (scalar features, e.g.
  the classical mode's chamfer map), where a cosine is only a sign: 1 - |f - q|, clipped."""
  f = np.asarray(image_features, np.float64)
  q = np.asarray(query, np.float64)
  if f.shape[-1] == 1:
    return np.clip(1.0 - np.abs(f[..., 0] - q[0]), -1.0, 1.0)
  f = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
  return f @ (q / max(float(np.linalg.norm(q)), 1e-12))


def heatmap_rgb(values: np.ndarray, size_hw: tuple[int, int] | None = None,
                value_range: tuple[float, float] | None = None) -> np.ndarray:
  """uint8 RGB of a [h, w] map through `colormap` (robust range unless given), resized to
  size_hw (nearest, so map cells stay visible)."""
  if value_range is None:
    x = normalize_robust(values)
  else:
    lo, hi = value_range
    x = np.clip((np.asarray(values, np.float64) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
  rgb = colormap(x)
  if size_hw is not None and tuple(rgb.shape[:2]) != tuple(size_hw):
    rgb = np.asarray(Image.fromarray(rgb).resize((size_hw[1], size_hw[0]), Image.NEAREST))
  return rgb


def mark(image: np.ndarray, uv: tuple[float, float], radius: int = 5,
         colour: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
  """A copy of image with a ring at uv (e.g. a query point's true location)."""
  img = Image.fromarray(np.asarray(image, np.uint8).copy())
  u, v = uv
  ImageDraw.Draw(img).ellipse([u - radius, v - radius, u + radius, v + radius], outline=colour,
                              width=2)
  return np.asarray(img)


def project_scan(points: np.ndarray, T_cam_scan: np.ndarray, K: np.ndarray,
                 image_hw: tuple[int, int], min_depth: float = 0.1
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(uv [N, 2], depth [N], inside [N]) of scan points [N, 3] under T_cam_scan and K."""
  T = np.asarray(T_cam_scan, np.float64)
  cam = np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]
  z = cam[:, 2]
  uv = cam[:, :2] / np.maximum(z, 1e-9)[:, None] * np.diag(K)[:2] + np.asarray(K)[:2, 2]
  h, w = image_hw
  inside = (z > min_depth) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
  return uv, z, inside


def scan_tiles(image: np.ndarray, points: np.ndarray, K: np.ndarray,
               poses: dict[str, np.ndarray], scale: int = 1
               ) -> tuple[list[np.ndarray], tuple[float, float]]:
  """The scan on the image at each pose, coloured by depth on one range (the first pose's 2-98
  percentiles), the image upscaled by `scale`: (tiles, depth range)."""
  big = image if scale == 1 else np.asarray(Image.fromarray(np.asarray(image, np.uint8)).resize(
      (image.shape[1] * scale, image.shape[0] * scale), Image.BILINEAR))
  K_big = np.asarray(K, np.float64).copy()
  K_big[:2] *= scale
  K_big[:2, 2] += (scale - 1) / 2  # pixel centres: (c + 0.5) s - 0.5
  first = next(iter(poses.values()))
  _, z, inside = project_scan(points, first, K_big, big.shape[:2])
  value_range = (float(np.percentile(z[inside], 2)), float(np.percentile(z[inside], 98))) \
      if inside.any() else (0.0, 1.0)
  tiles = []
  for T in poses.values():
    uv, z, inside = project_scan(points, T, K_big, big.shape[:2])
    tiles.append(overlay_points(big, uv, z, inside, value_range=value_range, depth=z))
  return tiles, value_range


def registration_row(image: np.ndarray, points: np.ndarray, K: np.ndarray,
                     poses: dict[str, np.ndarray], scale: int = 2) -> np.ndarray:
  """`scan_tiles` at each named pose (e.g. truth, head, each level), upscaled by `scale`, side
  by side with the names."""
  return panel(scan_tiles(image, points, K, poses, scale)[0], list(poses))


def stack(images: list[np.ndarray], gap: int = 6) -> np.ndarray:
  """Images one above the other on a white background, left-aligned."""
  w = max(im.shape[1] for im in images)
  canvas = Image.new("RGB", (w, sum(im.shape[0] for im in images) + gap * (len(images) - 1)),
                     (255, 255, 255))
  y = 0
  for im in images:
    canvas.paste(Image.fromarray(np.asarray(im, np.uint8)), (0, y))
    y += im.shape[0] + gap
  return np.asarray(canvas)


def colour_bar(height: int, value_range: tuple[float, float], label: str, width: int = 18,
               ticks: int = 5) -> np.ndarray:
  """A vertical bar of `colormap` (near = bottom) with `ticks` values and a label, uint8 RGB."""
  lo, hi = value_range
  ramp = colormap(np.linspace(1.0, 0.0, height))[:, None].repeat(width, 1)
  canvas = Image.new("RGB", (width + 56, height + 16), (255, 255, 255))
  canvas.paste(Image.fromarray(ramp), (0, 16))
  draw = ImageDraw.Draw(canvas)
  draw.text((0, 2), label, fill=(0, 0, 0))
  for k in range(ticks):
    y = 16 + round(k * (height - 1) / (ticks - 1))
    draw.line([(width, y), (width + 4, y)], fill=(0, 0, 0))
    draw.text((width + 7, min(y - 5, height + 4)), f"{hi - k * (hi - lo) / (ticks - 1):.1f}",
              fill=(0, 0, 0))
  return np.asarray(canvas)
