"""Classical-mode calibration over one or many frames of a rig: one extrinsic correction for all.

A frame is an image + sweep pair with its guess T_init of T_cam_scan. The frames share one
left correction D (camera frame): T_f = D T_init,f, so a rig whose frames carry one
calibration gets one extrinsic, and frames whose calibration files differ slightly (KITTI's
per-drive files) are corrected together. Every Gauss-Newton step solves the frames' summed
normal equations (`align.gauss_newton.shared_gauss_newton`): a frame weighs by its information
(its edge points and how sharply the image edges pull them), not by a hand-set weight, and a
frame with few depth edges in view simply adds little. Frames with fewer than
`min_edge_points` edge points are left out of the solve (`Calibration.used`).

The search (`calib.starts`, `calib.config`): a grid of start rotations about the guess
(applied to every frame alike), all refined in one batched, jitted call; staged levels and
free parameters; the lowest pooled cost wins. A rig of `RIG_FRAMES` frames or more in the solve also
searches start shifts and solves the translation (`ClassicalConfig.rig_search`): enough frames
pin it, and their halves can check it (`calib.check`). Image features and scan
edges are computed once per frame on the host; the iterations are one compiled program per
(frame count, canvas, config), so a frame costs about what one frame's refinement costs.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align.gauss_newton import shared_gauss_newton
from drs_vpt_jax.align.types import PyramidLevel
from drs_vpt_jax.align.refine import level_intrinsics
from drs_vpt_jax.calib import image_edges, scan_edges
from drs_vpt_jax.calib.config import (FEW_FRAMES, FREE, FROZEN, RIG_FRAMES, ClassicalConfig,
                                      check_inputs)
from drs_vpt_jax.calib.starts import start_poses
from drs_vpt_jax.evaluation.metrics import geodesic_deg


class Frame(NamedTuple):
  """One image + sweep pair of the rig."""
  image: np.ndarray  # uint8 [H, W, 3] RGB
  K: np.ndarray  # [3, 3] at the image's resolution
  points: np.ndarray  # [N, 3] scan frame, ideally the sensor's (`scan_edges.viewpoint`)
  T_init: np.ndarray  # [4, 4] the guess of T_cam_scan


class FrameEdges(NamedTuple):
  """What the solve sees of one frame (`image_edges.image_feature_maps`,
  `scan_edges.edge_points`)."""
  image_features: list[np.ndarray]  # per level [h, w, C] maps (`image_edges.image_feature_maps`)
  pixel_weights: list[np.ndarray]  # per level [h, w], 0 off the image
  points: np.ndarray  # [M, 3] edge points (scan frame), M <= max_points
  point_weights: np.ndarray  # [M]
  normals: np.ndarray  # [M, 2] their contours' normals in the image at T_init
  discontinuity: np.ndarray  # [N] range jump (m) along rays from viewpoint, 0 where none or unseen
  viewpoint: np.ndarray  # [3] where those rays started, 0 at the scan origin (`scan_edges`)


class Calibration(NamedTuple):
  correction: np.ndarray  # [4, 4] the shared left correction D (identity where failed)
  T_stages: np.ndarray  # [S, F, 4, 4] after each stage (of the winning start)
  failed: bool  # no frame with enough edge points, or no start solved without a failure
  cost: float  # pooled mean robust cost at the last stage's level (inf if failed)
  edges: tuple[FrameEdges, ...]  # per frame
  used: np.ndarray  # [F] bool: the frame had min_edge_points and entered the solve
  canvas: tuple[int, int]  # (H', W') every frame's maps are padded to
  config: ClassicalConfig  # the search it ran (`calibrate` picks `rig_search` for rigs)
  # The cheapest other minimum the starts found (`_rival`): (its cost / the winner's, rotation
  # deg and translation m of frame 0 from the winner), None where no start ended apart from it.
  rival: tuple[float, float, float] | None = None

  @property
  def T_cam_scan(self) -> np.ndarray:
    """[F, 4, 4] = correction @ T_init,f after the last stage; the guesses where failed."""
    return self.T_stages[-1]


def _checked(frame: Frame, index: int | None) -> Frame:
  """The frame as float64 arrays (uint8 image), or ValueError naming the input and frame."""
  image, K, points, T_init = (np.asarray(x) for x in frame)
  try:
    check_inputs(image, K, points, T_init)
  except ValueError as e:
    if index is None:
      raise
    raise ValueError(f"frame {index}: {e}") from None
  return Frame(image, *(np.asarray(x, np.float64) for x in (K, points, T_init)))


def frame_edges(frame: Frame, points: tuple[np.ndarray, ...], canvas: tuple[int, int],
                config: ClassicalConfig) -> FrameEdges:
  """The image maps of one checked frame for the search `config` (on `canvas`) with its edge
  points (`scan_edges.edge_points`); `stacked` weighs them (the self-check reads their chamfer
  channel)."""
  feats, pix_w, _ = image_edges.image_feature_maps(frame.image, config, canvas)
  return FrameEdges(feats, pix_w, *points)


def point_targets(normal: np.ndarray, config: ClassicalConfig) -> np.ndarray:
  """[M, D] what each edge point should read on F_I: 0 on the chamfer map (an edge), and with
  `orientation_weight` its contour normal phi doubled, (cos 2 phi, sin 2 phi) x the weight
  (all x `channel_scale`)."""
  zero = np.zeros((len(normal), 1), np.float32)
  if config.orientation_weight <= 0:
    return zero
  phi = 2.0 * np.arctan2(normal[:, 1], normal[:, 0])
  oriented = config.orientation_weight * np.stack([np.cos(phi), np.sin(phi)], -1)
  return (config.channel_scale * np.concatenate([zero, oriented], -1)).astype(np.float32)


def frame_costs(T: jax.Array, points: jax.Array, level: PyramidLevel, K: jax.Array,
                config: ClassicalConfig) -> tuple[jax.Array, jax.Array]:
  """Per frame, the summed robust cost of the weighted edge points and their summed weight
  ([F] each), T [F, 4, 4], level [F, ...], K [F, 3, 3] of the level; points out of view count
  as if far from any edge (F_I = (1, 0, 0) x `channel_scale`: cost robust(1))."""
  def sums(T, P, target, f, w, K):
    uv, valid = geo.project(geo.transform(T, P), K, f.shape[:2], config.border)
    far = jnp.zeros(f.shape[-1]).at[0].set(config.channel_scale)
    r = target - jnp.where(valid[:, None], geo.bilinear_sample(f, uv)[0], far)
    return jnp.sum(w * config.robust(jnp.sum(r * r, -1))[0]), jnp.sum(w)

  return jax.vmap(sums)(T, points, level.point_features, level.image_features,
                        level.point_weights, K)


def pooled(cost: jax.Array, weight: jax.Array) -> jax.Array:
  """The frames' mean cost from `frame_costs`' per-frame sums."""
  return jnp.sum(cost) / jnp.maximum(jnp.sum(weight), 1e-9)


def level_intrinsics_of(K: jax.Array, canvas: tuple[int, int], level: PyramidLevel) -> jax.Array:
  """K [F, 3, 3] of a level whose maps cover the canvas."""
  return level_intrinsics(K, canvas, level.image_features.shape[1:3])


@functools.lru_cache(maxsize=8)
def _solver(config: ClassicalConfig, canvas: tuple[int, int]):
  """jit: (starts [S, F, 4, 4], points [F, N, 3], levels [F, ...] per level, K [F, 3, 3]) ->
  (T_stages [S, stages, F, 4, 4], failed [S], cost [S])."""
  align_config = config.align_config()
  damping = [jnp.asarray(np.where(FREE[free], config.damping, FROZEN), jnp.float32)
             for _, free in config.stages]
  last = config.stages[-1][0]

  def one(T, P, levels, K):
    stages, failed = [], jnp.zeros((), bool)
    for (i, _), lam in zip(config.stages, damping):
      T, failed_i, _ = shared_gauss_newton(T, P, levels[i],
                                           level_intrinsics_of(K, canvas, levels[i]), lam,
                                           align_config)
      stages.append(T)
      failed = failed | failed_i
    cost, weight = frame_costs(T, P, levels[last], level_intrinsics_of(K, canvas, levels[last]),
                               config)
    return jnp.stack(stages), failed, pooled(cost, weight)

  return jax.jit(jax.vmap(one, in_axes=(0, None, None, None)))


def stacked(edges: Sequence[FrameEdges], config: ClassicalConfig
            ) -> tuple[np.ndarray, list[PyramidLevel]]:
  """Points [F, N, 3] (padding: zero weight, in front of the camera) and the levels; N is the
  largest frame's edge-point count rounded up to a power of two (at least 64, at most
  max_points), so the solve does not pay for padding and few shapes compile."""
  most = max([len(e.points) for e in edges] + [1])
  n = min(config.max_points, max(64, 1 << (most - 1).bit_length()))
  P, w = np.zeros((len(edges), n, 3), np.float32), np.zeros((len(edges), n), np.float32)
  targets = np.zeros((len(edges), n, config.channels), np.float32)
  P[..., 2] = 1.0
  for f, e in enumerate(edges):
    m = len(e.points)
    P[f, :m], w[f, :m] = e.points, e.point_weights
    targets[f, :m] = point_targets(e.normals, config)
  targets = jnp.asarray(targets)
  levels = [PyramidLevel(targets, jnp.asarray(w),
                         jnp.asarray(np.stack([image_edges.weighted(e.image_features[i], config)
                                               for e in edges])),
                         jnp.asarray(np.stack([e.pixel_weights[i] for e in edges])))
            for i in range(len(config.level_scales))]
  return P, levels


def _rival(T_last: np.ndarray, cost: np.ndarray, best: int, apart_deg: float, apart_m: float
           ) -> tuple[float, float, float] | None:
  """(cost ratio, rotation deg, translation m) of the cheapest start result [S, F, 4, 4] whose
  frame 0 ends more than apart_deg or apart_m from the winner's (finite costs only)."""
  rot = geodesic_deg(np.swapaxes(T_last[:, 0, :3, :3], -1, -2) @ T_last[best, 0, :3, :3])
  trans = np.linalg.norm(T_last[:, 0, :3, 3] - T_last[best, 0, :3, 3], axis=1)
  apart = np.isfinite(cost) & ((rot > apart_deg) | (trans > apart_m))
  if not apart.any():
    return None
  k = int(np.argmin(np.where(apart, cost, np.inf)))
  return float(cost[k] / max(cost[best], 1e-12)), float(rot[k]), float(trans[k])


def _solve(frames: Sequence[Frame], edges: Sequence[FrameEdges], canvas: tuple[int, int],
           config: ClassicalConfig) -> tuple[np.ndarray, float, tuple | None] | None:
  """All starts through the batched engine: (T_stages [S, F, 4, 4], cost, `_rival`) of the
  best, or None."""
  P, levels = stacked(edges, config)
  T_init = np.stack([f.T_init for f in frames])
  starts = start_poses(config)[:, None] @ T_init
  K = np.stack([f.K for f in frames])
  out = _solver(config, canvas)(jnp.asarray(starts, jnp.float32), jnp.asarray(P), levels,
                                jnp.asarray(K, jnp.float32))
  T_all, failed, cost = (np.asarray(x) for x in out)
  ok = ~failed & np.isfinite(cost) & np.all(np.isfinite(T_all), (1, 2, 3, 4))
  if not ok.any():
    return None
  cost = np.where(ok, cost, np.inf)
  best = int(np.argmin(cost))
  rival = _rival(T_all[:, -1].astype(np.float64), cost, best, config.rival_apart_deg,
                 config.rival_apart_m)
  return T_all[best].astype(np.float64), float(cost[best]), rival


def correction_of(T: np.ndarray, T_init: np.ndarray) -> np.ndarray:
  """The left correction D [4, 4] with T = D T_init (of frame 0; all frames share it)."""
  return np.asarray(T[0], np.float64) @ np.linalg.inv(np.asarray(T_init[0], np.float64))


def calibrate(frames: Sequence[Frame], config: ClassicalConfig = ClassicalConfig()
              ) -> Calibration:
  """Refine the extrinsic of F >= 1 frames from their nearby guesses (module docstring); with
  `RIG_FRAMES` frames or more in the solve, by `config.rig_search()`, with `FEW_FRAMES` or more
  by `config.few_frame_search()`.

  Raises ValueError naming a bad input (and its frame). Never returns NaN: on failure the
  guesses are returned, failed = True and cost = inf.
  """
  if not len(frames):
    raise ValueError("frames: give at least one image + scan pair")
  frames = [_checked(f, i if len(frames) > 1 else None) for i, f in enumerate(frames)]
  canvas = tuple(int(max(s)) for s in zip(*(image_edges.canvas_hw(f.image.shape[:2],
                                                                 config.canvas_multiple)
                                            for f in frames)))
  # The edge points do not depend on the search (the rig search leaves their settings alone).
  points = [scan_edges.edge_points(f.points, f.T_init, f.K, f.image.shape[:2], config)
            for f in frames]
  solved = sum(len(p[0]) >= config.min_edge_points for p in points)
  if solved >= RIG_FRAMES:
    config = config.rig_search()  # before the maps: its plain map needs no orientation channels
  elif solved >= FEW_FRAMES:
    config = config.few_frame_search()
  edges = tuple(frame_edges(f, p, canvas, config) for f, p in zip(frames, points))
  return solve(frames, edges, canvas, config)


def solve(frames: Sequence[Frame], edges: Sequence[FrameEdges], canvas: tuple[int, int],
          config: ClassicalConfig) -> Calibration:
  """`calibrate` on frames whose edges are computed (on `canvas`): the self-check re-solves
  subsets and other stages with them."""
  used = np.array([len(e.points) >= config.min_edge_points for e in edges])
  T_init = np.stack([np.asarray(f.T_init, np.float64) for f in frames])
  solved = None
  if used.any():
    kept = np.flatnonzero(used)
    solved = _solve([frames[k] for k in kept], [edges[k] for k in kept], canvas, config)
  if solved is None:
    stages = np.broadcast_to(T_init, (len(config.stages),) + T_init.shape).copy()
    return Calibration(np.eye(4), stages, True, float("inf"), tuple(edges), used, canvas, config)
  T_kept, cost, rival = solved
  D = [correction_of(T, T_init[used]) for T in T_kept]  # per stage
  stages = np.stack([d @ T_init for d in D])
  return Calibration(D[-1], stages, False, cost, tuple(edges), used, canvas, config, rival)
