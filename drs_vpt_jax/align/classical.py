"""Classical mode: the Gauss-Newton engine driven by hand-crafted edge features, no weights.

Targetless camera-LiDAR calibration refinement from a nearby initial guess: scan points on
depth discontinuities (occluding contours) should project onto image edges.

  image, per level (map size / image size in `level_scales`): grayscale, area-downsampled,
    Gaussian-smoothed Sobel magnitude thinned by non-maximum suppression; the strongest
    `edge_fraction` of pixels are edges (optionally not texture: `edge_map`'s surround
    suppression, off by default). The one-channel map is a truncated, lightly smoothed
    chamfer distance F_I = min(DT / tau, 1), DT the Euclidean distance (level pixels) to the
    nearest edge: linear near an edge, so a Gauss-Newton step moves a point by its distance,
    and flat beyond tau, so far clutter exerts no pull. Oriented (`orientation_weight`, on
    for fewer than RIG_FRAMES frames): two more channels, the doubled gradient direction of
    the nearest edge weighted by its nearness, so an edge point is drawn only to edges along
    its own contour (Shotton et al., "Multiscale categorical object recognition using contour
    fragments", PAMI 2008; Liu et al., "Fast directional chamfer matching", CVPR 2010).
  scan: for each point, the range jump to its k nearest viewing rays from the scan origin
    (k-NN on unit directions, so any unordered cloud works, not only ring-ordered sweeps), in
    the spirit of Levinson & Thrun (RSS 2013). A jump counts when the point is in front of an
    adjacent neighbour (none nearer in about the same direction) by `min_jump` metres and
    `min_rel_jump` of its range, and the neighbour on the opposite side is not nearer by a
    comparable amount: occluding contours (one point wide) and thin poles pass, surfaces seen
    at grazing angles such as distant ground do not. Weight sqrt(min(jump, cap) / cap); only
    points seen from T_init (plus a margin), the `max_points` strongest; each with its
    contour's normal in the image (the range gradient across the rays, projected at T_init).

Residual per edge point: r = target - F_I(pi(K T P)), the target 0 on the chamfer channel and
the point's doubled normal on the orientation channels (`normalize_features` is off: the
channels are distances and directions, not descriptors). The objective has a narrow basin (about
half a degree) and rotation and translation trade off along a valley, so the search is
  - multi-start: a grid of rotations (`start_steps` x `start_spacing_deg`) crossed with a grid
    of shifts (`start_shift_steps` x `start_shift_m`) about T_init, all refined in one batched
    call, the lowest final cost wins;
  - staged: each stage is (level, free parameters); the others are held by a large damping.
    Depth (t_z) is held in the default stages: a few frames barely observe it. Rigs of
    RIG_FRAMES frames or more search shifts too and free all six (`rig_search`).
The solve, over one frame or many frames of a rig, is `align.calibrate`; whether its result
can be trusted, `align.classical_check`.
Only a nearby initial guess converges (about 2 degrees / 20 cm at KITTI's focal length). One
frame constrains translation weakly, so expect little translation gain: on the shared KITTI
frames (benchmarks/classical_kitti.py) one frame's rotation error falls in 93-98 % of 1-2 deg /
10-20 cm perturbations (77-87 % on the plain chamfer map), to 0.45-0.60 deg at the median,
six frames' together in 100 %, while the median translation error stays about where it was. Rigs of
RIG_FRAMES frames or more (`rig_search`): rendered streets' rotation in 100 %, to 0.025-0.05
deg, and their translation to 3-8 mm.

Conventions: OpenCV camera (+x right, +y down, +z forward), T_cam_scan maps scan points into
the camera, K at the image's resolution, poses perturbed on the left (camera frame).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage, spatial

from drs_vpt_jax.align.gauss_newton import AlignConfig
from drs_vpt_jax.align.robust import RobustKernel
from drs_vpt_jax.data.transforms import in_view
from drs_vpt_jax.viz import project_scan

RIG_FRAMES = 8  # frames from which a rig's translation is solved and checked (by halves)
FROZEN = 1e4  # Marquardt damping that holds a parameter (relative to its Hessian diagonal)
# Free components of the twist (v_x, v_y, v_z, omega_x, omega_y, omega_z) per kind of stage.
FREE = {"rot": (0, 0, 0, 1, 1, 1), "xy": (1, 1, 0, 0, 0, 0), "rot+xy": (1, 1, 0, 1, 1, 1),
        "all": (1, 1, 1, 1, 1, 1)}


@dataclasses.dataclass(frozen=True)
class ClassicalConfig:
  """Settings of the classical mode (hashable: one compilation per config and image size)."""
  level_scales: tuple[float, ...] = (0.5, 1.0)  # map size / image size, each 1 / integer
  edge_sigma: tuple[float, ...] = (1.0, 1.0)  # Gaussian smoothing before Sobel, level px
  edge_fraction: tuple[float, ...] = (0.1, 0.1)  # share of image pixels that are edges
  tau: tuple[float, ...] = (3.0, 3.0)  # chamfer truncation, level px
  # Texture suppression (`edge_map`): an edge must exceed this x its surround's mean gradient
  # (0: off); the surround's outer sigma is `surround_ratio` x edge_sigma. Off by default: 3
  # helped kitti_object (median 0.49 -> 0.33 deg, three frames) and broke the held-out
  # kitti_object_more (0.43 -> 1.27 deg), whose depth edges lie in foliage, which it removes.
  surround_inhibition: float = 0.0
  surround_ratio: float = 5.0
  dt_smoothing: float = 0.7  # Gaussian smoothing of the chamfer map, level px
  # Oriented chamfer (`orientation_map`): an edge point is drawn only to image edges whose
  # gradient runs along its contour's normal; this weight x (cos 2 phi, sin 2 phi) are two more
  # channels of the point's target (0: off, one channel). Every channel is scaled by
  # `channel_scale`, so that a point on an edge along its contour or far from any edge costs
  # what it costs on the chamfer map alone (the self-check's thresholds keep their meaning).
  # 1 (chosen on kitti_object among 0.5-2): single KITTI frames improved rotation in 93-98 %
  # of trials instead of 77-87 %, the worst result 1.36-2.20 deg instead of 2.55-3.27
  # (benchmarks/RESULTS.md, "Classical mode, the oriented chamfer"). Rigs (`rig_search`) turn
  # it off.
  orientation_weight: float = 1.0
  # (level index, free parameters) in order; see FREE. t_z is held: a few frames barely
  # observe it (rigs of RIG_FRAMES frames or more solve it: `rig_search`).
  stages: tuple[tuple[int, str], ...] = ((0, "rot"), (0, "rot+xy"), (1, "rot+xy"))
  num_iters: int = 10  # Gauss-Newton iterations per stage
  robust: RobustKernel = RobustKernel("cauchy", 0.3)  # on r in [0, 1]
  damping: float = 1.0  # Marquardt lambda of the free parameters
  # Starts: rotations by i * spacing about the camera axes (x pitch, y yaw, z roll), |i| <=
  # steps (75: leaving roll to the local iterations lost 10 % of the three-frame KITTI
  # trials), each with every shift by i * start_shift_m along the camera axes, |i| <=
  # start_shift_steps (none by default; `rig_search`: 27).
  start_spacing_deg: float = 0.75
  start_steps: tuple[int, int, int] = (2, 2, 1)
  start_shift_m: float = 0.1
  start_shift_steps: tuple[int, int, int] = (0, 0, 0)
  max_points: int = 3000  # edge-point budget per frame
  neighbours: int = 8  # k of the k-NN on viewing rays
  max_neighbour_deg: float = 1.0  # farther rays are not neighbours
  min_jump: float = 0.5  # metres
  min_rel_jump: float = 0.1  # of the point's range
  max_ramp: float = 0.3  # opposite neighbour nearer by more than this x jump: a slope, no edge
  jump_cap: float = 5.0  # metres
  contour_shift: float = 0.5  # edge points moved this share toward the background ray
  range_limits: tuple[float, float] = (1.0, 80.0)  # metres from the scan origin
  view_margin: float = 0.05  # share of the image size kept around the view at T_init
  min_edge_points: int = 50  # fewer: no refinement, failed
  canvas_multiple: int = 32  # maps are padded to multiples of this (shared shapes)
  border: float = 2.0  # level px

  def __post_init__(self):
    n = len(self.level_scales)
    if n == 0 or not len(self.edge_sigma) == len(self.edge_fraction) == len(self.tau) == n:
      raise ValueError("level_scales, edge_sigma, edge_fraction and tau need one entry per level")
    if not self.stages:
      raise ValueError("stages must not be empty")
    for level, free in self.stages:
      if not 0 <= level < n or free not in FREE:
        raise ValueError(f"stage ({level}, {free!r}): level must index level_scales and free "
                         f"be one of {sorted(FREE)}")

  def rig_search(self) -> ClassicalConfig:
    """This config searching and solving the translation too: for rigs of RIG_FRAMES frames
    or more, whose even and odd halves can vouch for it (`align.classical_check`). All six
    parameters free from the first stage, 9 start rotations x 27 start shifts: holding the
    translation while the rotation converges let the rotation absorb a 10-20 cm offset and
    stop 0.3-0.9 deg off on rendered rigs whose true pose had the lower cost
    (benchmarks/RESULTS.md, "Classical mode, shifted starts"). On the plain chamfer map
    (`orientation_weight` 0): a rig's frames do not share the wrong minima the orientation
    guards a few frames against, and the plain map is the more precise (13 rendered streets:
    0.02 against 0.11 deg median)."""
    return dataclasses.replace(self, stages=tuple((level, "all") for level, _ in self.stages),
                               start_steps=(1, 1, 0), start_shift_steps=(1, 1, 1),
                               orientation_weight=0.0)

  @property
  def channels(self) -> int:
    """D of F_I and the points' targets: the chamfer map, and the orientation's two."""
    return 3 if self.orientation_weight > 0 else 1

  @property
  def channel_scale(self) -> float:
    """1 / sqrt(1 + orientation_weight^2): the factor of every channel of F_I and targets."""
    return float(1.0 / np.sqrt(1.0 + self.orientation_weight ** 2))

  def align_config(self) -> AlignConfig:
    return AlignConfig(num_iters=self.num_iters, robust=self.robust, border=self.border,
                       min_points=10, normalize_features=False)


# ------------------------------------------------------------------------------ validation


def check_inputs(image: np.ndarray, K: np.ndarray, points: np.ndarray, T_init: np.ndarray
                 ) -> None:
  """ValueError naming the input that makes no sense for the classical mode."""
  if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 16:
    raise ValueError(f"image must be an H x W x 3 RGB array (H, W >= 16), got shape {image.shape}")
  if image.dtype != np.uint8:
    raise ValueError(f"image must be uint8 RGB, got dtype {image.dtype}")
  if (K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0
      or not np.allclose(K[2], [0, 0, 1])):
    raise ValueError(f"K must be a finite pinhole 3x3 with fx, fy > 0 and last row 0 0 1, got "
                     f"{np.round(K, 3).tolist()}")
  if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
    raise ValueError(f"points must be a non-empty N x 3 array, got shape {points.shape}")
  if not np.all(np.isfinite(points)):
    raise ValueError(f"points has {int(np.sum(~np.isfinite(points).all(1)))} non-finite rows")
  R = T_init[:3, :3] if T_init.shape == (4, 4) else None
  if (R is None or not np.all(np.isfinite(T_init)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4)
      or np.linalg.det(R) <= 0 or not np.allclose(T_init[3], [0, 0, 0, 1])):
    raise ValueError(f"T_init must be a finite rigid 4x4 pose, got {np.round(T_init, 4).tolist()}")


# ------------------------------------------------------------------------------- image side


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


# -------------------------------------------------------------------------------- scan side


def depth_discontinuity(points: np.ndarray, neighbours: int = 8, max_angle_deg: float = 1.0,
                        max_ramp: float = 0.3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(range jump [N] (m) of each point to its farthest neighbouring viewing ray, 0 if none;
  that neighbour's index [N], the point's own where none; the direction [N, 3] (unit, across
  the rays) in which the range rises (`_range_gradient`): at a contour, its normal toward the
  background, which one neighbour of a ring-sampled scan gives only to 45 degrees).

  Rays are unit directions from the scan origin and neighbours their k nearest within
  `max_angle_deg`. A jump to neighbour j counts only if j is adjacent (no nearer neighbour
  within ~25 degrees of its direction, so a contour is one point wide) and the neighbour most
  opposite to j is not nearer by `max_ramp` x jump or more: occluding contours and thin
  objects (farther on both sides) pass, surfaces seen at grazing angles (range growing
  steadily across the rays, e.g. distant ground) do not.
  """
  n = len(points)
  rng = np.linalg.norm(points, axis=1)
  rays = points / np.maximum(rng, 1e-9)[:, None]
  k = min(neighbours + 1, n)
  chord = 2 * np.sin(np.deg2rad(max_angle_deg) / 2)
  _, idx = spatial.cKDTree(rays).query(rays, k, distance_upper_bound=chord)
  idx = np.asarray(idx).reshape(n, k)[:, 1:]  # drop the point itself
  missing = idx == n
  idx = np.where(missing, np.arange(n)[:, None], idx)
  raw = np.where(missing[..., None], 0.0, rays[idx] - rays[:, None])  # [N, k, 3]
  dist = np.linalg.norm(raw, axis=-1)
  offset = raw / np.maximum(dist, 1e-12)[..., None]
  cos = np.einsum("nid,njd->nij", offset, offset)
  cos = np.where(missing[:, None, :] | missing[:, :, None], 1.0, cos)
  opposite = np.argmin(cos, -1)  # [N, k]
  has_opposite = np.take_along_axis(cos, opposite[..., None], -1)[..., 0] < -0.5
  # A neighbour behind a nearer one in about the same direction is not adjacent to the point.
  shadowed = np.any((cos > 0.9) & (dist[:, None, :] < dist[:, :, None]) & ~missing[:, None, :], -1)
  r_nb = rng[idx]
  jump = r_nb - rng[:, None]
  nearer = rng[:, None] - np.take_along_axis(r_nb, opposite, -1)
  ok = ~missing & ~shadowed & has_opposite & (nearer < max_ramp * jump)
  counted = np.where(ok, jump, 0.0)
  best = np.argmax(counted, 1)
  across = np.where(counted.max(1) > 0, idx[np.arange(n), best], np.arange(n))
  return np.maximum(counted.max(1), 0.0), across, _range_gradient(rays, raw, np.maximum(jump, 0.0))


def _range_gradient(rays: np.ndarray, raw: np.ndarray, rise: np.ndarray) -> np.ndarray:
  """Unit direction [N, 3] across each ray in which the range rises: the least-squares g of
  raw_k . g = rise_k over the neighbours (offsets raw [N, k, 3], 0 where none; rises [N, k]
  >= 0), the ray's own direction held at 0 and a ridge of 1e-3 x the offsets' mean square
  (0 where no neighbour or all on one line observes a direction). The normal equations weigh
  the neighbours by how they surround the point, so a lopsided neighbourhood (one of two
  equidistant diagonals of a scan's grid) does not tilt it, as a mean of directions would."""
  scale = np.mean(np.sum(raw * raw, -1), 1)[:, None, None] + 1e-12  # [N, 1, 1]
  A = np.einsum("nki,nkj->nij", raw, raw) + scale * (rays[:, :, None] * rays[:, None, :]
                                                     + 1e-3 * np.eye(3))
  g = np.linalg.solve(A, np.einsum("nki,nk->ni", raw, rise)[..., None])[..., 0]
  return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


def edge_points(points: np.ndarray, T_init: np.ndarray, K: np.ndarray, image_hw: tuple[int, int],
                config: ClassicalConfig = ClassicalConfig()
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """(edge points [M, 3], weights [M] in (0, 1], contour normals [M, 2] (unit, image plane at
  T_init: toward the background ray), jump [N] of all points), M <= max_points.

  Discontinuities are computed among the points seen from T_init (plus a margin) only. The
  contour lies between a foreground point and the background ray next to it (a LiDAR samples
  it one beam spacing apart: 0.4 deg between KITTI's rows), so each edge point is moved
  `contour_shift` of the way toward that ray, at its own range: else the points sit inside
  the objects, and the image edges pull the pose by up to a beam spacing.
  """
  rng = np.linalg.norm(points, axis=1)
  near, far = config.range_limits
  seen = np.flatnonzero(in_view(points, T_init, K, image_hw, config.view_margin)
                        & (rng > near) & (rng < far))
  jump, across, toward = np.zeros(len(points)), np.arange(len(points)), np.zeros((len(points), 3))
  if len(seen) > 1:
    jump[seen], nb, toward[seen] = depth_discontinuity(points[seen], config.neighbours,
                                                       config.max_neighbour_deg, config.max_ramp)
    across[seen] = seen[nb]
  edge = (jump > config.min_jump) & (jump > config.min_rel_jump * rng)
  weight = np.where(edge, np.sqrt(np.minimum(jump, config.jump_cap) / config.jump_cap), 0.0)
  order = np.argsort(-weight, kind="stable")[:min(config.max_points, int(edge.sum()))]
  rays = points / np.maximum(rng, 1e-9)[:, None]
  shifted = rays[order] + config.contour_shift * (rays[across[order]] - rays[order])
  at_contour = shifted / np.linalg.norm(shifted, axis=1, keepdims=True) * rng[order, None]
  step = (rays[order] + 1e-3 * toward[order]) * rng[order, None]  # 0.06 deg toward the background
  pixels = lambda x: project_scan(x, T_init, K, image_hw)[0]
  normal = pixels(step) - pixels(points[order])
  normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
  return at_contour, weight[order], normal, jump


# ---------------------------------------------------------------------------------- solver


def _grid(spacing: float, steps: tuple[int, int, int]) -> np.ndarray:
  """Points [S, 3] i * spacing, |i_axis| <= steps, nearest the origin first (zero first)."""
  axes = [np.arange(-n, n + 1) * spacing for n in steps]
  grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
  return grid[np.argsort(np.linalg.norm(grid, axis=1), kind="stable")]


def start_rotations(spacing_deg: float, steps: tuple[int, int, int]) -> np.ndarray:
  """Rotation vectors [S, 3] (rad, camera frame) i * spacing, |i_axis| <= steps; zero first."""
  return _grid(np.deg2rad(spacing_deg), steps)


def start_poses(config: ClassicalConfig) -> np.ndarray:
  """Left perturbations [S, 4, 4] of T_init the search starts from: every start rotation with
  every start shift (camera frame), the identity first."""
  shifts = _grid(config.start_shift_m, config.start_shift_steps)
  poses = []
  for omega in start_rotations(config.start_spacing_deg, config.start_steps):
    for t in shifts:
      T = rotation(omega)
      T[:3, 3] = t
      poses.append(T)
  return np.stack(poses)


def rotation(omega: np.ndarray) -> np.ndarray:
  """4x4 pose of the rotation vector omega [3] (Rodrigues, float64)."""
  theta = np.linalg.norm(omega)
  T = np.eye(4)
  if theta > 0:
    k = np.cross(np.eye(3), omega / theta)  # [omega / theta]_x
    T[:3, :3] = np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k
  return T


def perturbation(rng: np.random.Generator, rot_deg: tuple[float, float] = (1.0, 2.0),
                 trans_m: tuple[float, float] = (0.1, 0.2)) -> np.ndarray:
  """A random left perturbation [4, 4]: angle ~ U(rot_deg) about a random axis, offset ~
  U(trans_m) along a random direction (camera frame). T_init = perturbation @ T_true."""
  axis, direction = rng.normal(size=3), rng.normal(size=3)
  D = rotation(axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(*rot_deg)))
  D[:3, 3] = direction / np.linalg.norm(direction) * rng.uniform(*trans_m)
  return D
