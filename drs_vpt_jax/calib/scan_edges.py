"""Scan side: points on depth discontinuities (occluding contours) and their image normals."""

from __future__ import annotations

import numpy as np
from scipy import spatial

from drs_vpt_jax.calib.config import ClassicalConfig
from drs_vpt_jax.data.transforms import in_view
from drs_vpt_jax.viz import project_scan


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


def hidden_points(points: np.ndarray, viewpoint: np.ndarray, max_angle_deg: float = 0.1,
                  min_ratio: float = 1.2, neighbours: int = 8) -> int:
  """How many of points [N, 3] (beyond 1 m of viewpoint [3]) lie behind a nearer one: among
  their `neighbours` nearest rays from `viewpoint` within `max_angle_deg`, one meets a point
  `min_ratio` times nearer. From the sensor that took a single-return sweep there are few (a
  return is the first surface along its ray); from elsewhere one point hides another. The
  k-NN bounds the cost at N k, however narrow the cone the cloud fills."""
  offsets = points - viewpoint
  rng = np.linalg.norm(offsets, axis=1)
  far = rng > 1.0
  rays, rng = offsets[far] / rng[far, None], rng[far]
  if len(rays) < 2:
    return 0
  k = min(neighbours + 1, len(rays))
  _, idx = spatial.cKDTree(rays).query(rays, k, distance_upper_bound=2 * np.sin(
      np.deg2rad(max_angle_deg) / 2))
  idx = idx.reshape(len(rays), k)
  nearest = np.where(idx < len(rays), rng[np.minimum(idx, len(rays) - 1)], np.inf).min(1)
  return int(np.sum(rng > min_ratio * nearest))


def viewpoint(points: np.ndarray, T_init: np.ndarray, config: ClassicalConfig = ClassicalConfig()
              ) -> np.ndarray:
  """[3] where the rays that find contours start: the scan's origin (the sensor, as most readers
  give a sweep), or the camera's centre at T_init where from the origin `hidden_points` counts
  `viewpoint_ratio` times as many (and more than 1 in 1,000 of up to 40,000 points sampled).
  Then the sweep seems stored in another frame than its sensor's: DGP's LIDAR frame is the
  vehicle's, its origin near the ground, from where the road hides itself and every road point
  looks like an occluding contour (the shared scene: 1,850-1,990 of 20,000 points hidden from
  the origin, 270-330 from its cameras; KITTI's 19-265 from the origin, 50-390 from the
  camera). The camera sees the contours the image shows; the sensor itself is not searched
  for: fewer points hide the higher the viewpoint (the road is seen more steeply), so the
  count has no minimum at the sensor (a rendered street stored 1.73 m below its sensor: none
  hidden from 0.4 m above it, where 119 of the 440 contour points remain)."""
  sample = points[::-(-len(points) // 40000)]
  floor = config.viewpoint_ratio * 1e-3 * len(sample)
  from_origin = hidden_points(sample, np.zeros(3)) if config.viewpoint_ratio > 0 else 0
  if from_origin <= floor:  # as from a sensor: the camera's count cannot be low enough
    return np.zeros(3)
  camera = np.linalg.inv(T_init)[:3, 3]
  if from_origin > config.viewpoint_ratio * hidden_points(sample, camera):
    return camera
  return np.zeros(3)


def edge_points(points: np.ndarray, T_init: np.ndarray, K: np.ndarray, image_hw: tuple[int, int],
                config: ClassicalConfig = ClassicalConfig()
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """(edge points [M, 3], weights [M] in (0, 1], contour normals [M, 2] (unit, image plane at
  T_init: toward the background ray), jump [N] of all points, the `viewpoint` [3]),
  M <= max_points.

  Discontinuities are computed among the points seen from T_init (plus a margin) only, along
  rays from the scan's `viewpoint`. The contour lies between a foreground point and the
  background ray next to it (a LiDAR samples it one beam spacing apart: 0.4 deg between
  KITTI's rows), so each edge point is moved `contour_shift` of the way toward that ray, at
  its own range: else the points sit inside the objects, and the image edges pull the pose by
  up to a beam spacing. (Seen from the camera's centre, that ray may lie across the sensor's
  shadow of the object, farther than a beam spacing: the shift was not re-tuned for it.)
  """
  view = viewpoint(points, T_init, config)
  shift = np.eye(4)
  shift[:3, 3] = view
  points, T_init = points - view, T_init @ shift  # the same poses, the viewpoint at 0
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
  return at_contour + view, weight[order], normal, jump, view
