"""Image side: edge maps and the truncated chamfer (and orientation) maps F_I per level."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from drs_vpt_jax.calib.config import ClassicalConfig


def grayscale(image: np.ndarray) -> np.ndarray:
  """uint8 [H, W, 3] RGB -> float32 [H, W] in [0, 1] (Rec. 601 luma)."""
  return (np.asarray(image, np.float32) @ np.float32([0.299, 0.587, 0.114])) / 255.0


def _thin(mag: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
  """Non-maximum suppression across the gradient direction (4 sectors): thinned magnitude."""
  sector = np.round(np.mod(np.arctan2(gy, gx), np.pi) / (np.pi / 4)).astype(int) % 4
  h, w = mag.shape
  p = np.pad(mag, 1)
  at = lambda dy, dx: p[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
  keep = np.zeros(mag.shape, bool)
  for s, (dy, dx) in enumerate([(0, 1), (1, 1), (1, 0), (1, -1)]):  # across x, diag, y, anti
    keep |= (sector == s) & (mag >= at(dy, dx)) & (mag >= at(-dy, -dx))
  return np.where(keep, mag, 0.0)


def _gradients(gray: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
  smooth = ndimage.gaussian_filter(gray, sigma, mode="nearest") if sigma > 0 else gray
  return ndimage.sobel(smooth, 1, mode="nearest"), ndimage.sobel(smooth, 0, mode="nearest")


def edge_strength(gray: np.ndarray, sigma: float) -> np.ndarray:
  """Thinned Sobel magnitude [h, w] of the gray image smoothed by a Gaussian of `sigma` px."""
  gx, gy = _gradients(gray, sigma)
  return _thin(np.hypot(gx, gy), gx, gy)


def surround_mean(magnitude: np.ndarray, inner: float, outer: float) -> np.ndarray:
  """Mean of `magnitude` [h, w] over a ring about each pixel: the positive part of a difference
  of Gaussians (sigmas `inner` < `outer` px), normalised to sum 1."""
  r = int(np.ceil(3 * outer))
  y, x = np.mgrid[-r:r + 1, -r:r + 1]
  gauss = lambda s: np.exp(-(x * x + y * y) / (2 * s * s)) / s ** 2
  ring = np.maximum(gauss(outer) - gauss(inner), 0.0)
  return ndimage.convolve(magnitude, ring / ring.sum(), mode="nearest")


def edge_map(gray: np.ndarray, valid: np.ndarray, sigma: float, fraction: float,
             inhibition: float = 0.0, surround: float = 5.0, floor: float = 0.3,
             gradients: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
  """Edges [h, w] bool: the strongest `fraction` of the valid pixels by thinned gradient
  magnitude (`edge_strength`) among those that are not texture.

  Texture (checkers, foliage, gravel, a tiled road seen far off) is edges among many edges:
  a pixel is a candidate only if its magnitude exceeds `inhibition` x the mean magnitude on the
  ring about it (`surround_mean`, sigmas `sigma` and `surround` x `sigma`): surround
  suppression after Grigorescu, Petkov and Westenberg (IEEE TIP 2003). An occluding contour
  has mostly flat image about it and survives; 0 turns the suppression off. Where texture
  took most of the budget, the candidates that fill it must still reach `floor` x the
  magnitude that would have been the threshold without suppression, so removing texture
  does not promote noise. `gradients`: the Sobel (gx, gy) of `gray` at `sigma`, if computed.
  """
  gx, gy = gradients or _gradients(gray, sigma)
  magnitude = np.hypot(gx, gy)
  strength = _thin(magnitude, gx, gy)
  if not valid.any():
    return np.zeros(strength.shape, bool)
  plain = max(np.quantile(strength[valid], 1.0 - fraction), 1e-6)
  candidate = valid & (strength >= (floor * plain if inhibition > 0 else plain))
  if inhibition > 0:
    candidate &= strength > inhibition * surround_mean(magnitude, sigma, surround * sigma)
  budget = max(int(fraction * valid.sum()), 1)
  if candidate.sum() > budget:  # the strongest `budget` candidates
    candidate &= strength >= np.partition(strength[candidate], -budget)[-budget]
  return candidate


def chamfer_map(edges: np.ndarray, tau: float, smoothing: float) -> np.ndarray:
  """F_I = smooth(min(DT / tau, 1)) [h, w], DT the distance (px) to the nearest edge [h, w]."""
  if not edges.any():
    return np.ones(edges.shape, np.float32)
  f = np.minimum(ndimage.distance_transform_edt(~edges) / tau, 1.0)
  return (ndimage.gaussian_filter(f, smoothing) if smoothing > 0 else f).astype(np.float32)


def orientation_map(edges: np.ndarray, theta: np.ndarray, tau: float, smoothing: float
                    ) -> np.ndarray:
  """[h, w, 2]: (1 - min(DT / tau, 1)) (cos 2 theta_e, sin 2 theta_e), theta_e the gradient
  direction (rad) of the nearest edge pixel, smoothed as the chamfer map. An edge point whose
  contour normal is phi, target (cos 2 phi, sin 2 phi), then has residual norm DT / tau near an
  edge along its contour (as on the chamfer map), 1 far from edges and up to 2 on one across it
  (angles doubled: an edge has no sign)."""
  if not edges.any():
    return np.zeros(edges.shape + (2,), np.float32)
  dt, (iy, ix) = ndimage.distance_transform_edt(~edges, return_indices=True)
  near, doubled = 1.0 - np.minimum(dt / tau, 1.0), 2.0 * theta[iy, ix]
  channels = [near * np.cos(doubled), near * np.sin(doubled)]
  if smoothing > 0:
    channels = [ndimage.gaussian_filter(c, smoothing) for c in channels]
  return np.stack(channels, -1).astype(np.float32)


def weighted(maps: np.ndarray, config: ClassicalConfig) -> np.ndarray:
  """F_I [..., D] of `image_feature_maps`' maps [..., C] under `config`: the chamfer map alone
  (D = 1) where orientation_weight is 0, else (chamfer, weight x orientation) x channel_scale."""
  if config.channels == 1:
    return maps[..., :1]
  if maps.shape[-1] != config.channels:
    raise ValueError("orientation_weight > 0 needs the maps computed with it (3 channels)")
  return config.channel_scale * np.concatenate([maps[..., :1],
                                                config.orientation_weight * maps[..., 1:]], -1)


def canvas_hw(image_hw: tuple[int, int], multiple: int) -> tuple[int, int]:
  return tuple(-(-s // multiple) * multiple for s in image_hw)


def _downsample(x: np.ndarray, factor: int) -> np.ndarray:
  h, w = x.shape
  return x.reshape(h // factor, factor, w // factor, factor).mean((1, 3))


def image_feature_maps(image: np.ndarray, config: ClassicalConfig = ClassicalConfig(),
                       canvas: tuple[int, int] | None = None
                       ) -> tuple[list[np.ndarray], list[np.ndarray], tuple[int, int]]:
  """Per level: the maps [h, w, C] (the chamfer map, then with `orientation_weight` the
  `orientation_map`: C = 1 or 3; `weighted` makes F_I of them) and pixel weights [h, w] (0 off
  the image); the canvas (H', W').

  The image is edge-padded to `canvas` (default: its size rounded up to `canvas_multiple`;
  frames of one calibration share the largest), so every level is an exact integer
  downsampling (area) and K needs no change at full resolution.
  """
  h, w = image.shape[:2]
  ch, cw = canvas or canvas_hw((h, w), config.canvas_multiple)
  if ch < h or cw < w:
    raise ValueError(f"canvas {ch}x{cw} is smaller than the {h}x{w} image")
  gray = np.pad(grayscale(image), ((0, ch - h), (0, cw - w)), mode="edge")
  inside = np.zeros((ch, cw), np.float32)
  inside[:h, :w] = 1.0
  feats, weights = [], []
  for scale, sigma, frac, tau in zip(config.level_scales, config.edge_sigma,
                                     config.edge_fraction, config.tau):
    factor = round(1 / scale)
    if abs(factor * scale - 1) > 1e-6 or ch % factor or cw % factor:
      raise ValueError(f"level scale {scale} must be 1/n with n dividing the canvas {ch}x{cw}")
    g, valid = _downsample(gray, factor), _downsample(inside, factor) > 0.999
    gx, gy = _gradients(g, sigma)
    edges = edge_map(g, valid, sigma, frac, config.surround_inhibition, config.surround_ratio,
                     gradients=(gx, gy))
    f = chamfer_map(edges, tau, config.dt_smoothing)[..., None]
    if config.channels == 3:
      f = np.concatenate([f, orientation_map(edges, np.arctan2(gy, gx), tau,
                                             config.dt_smoothing)], -1)
    feats.append(f)
    weights.append(valid.astype(np.float32))
  return feats, weights, (ch, cw)
