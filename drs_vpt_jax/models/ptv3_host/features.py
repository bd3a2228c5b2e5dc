"""Sonata's 9 input channels for colourless DRS-VPT scans.

Sonata was pretrained on concat[coord (3), colour (3, in [0, 1]), normal (3)]. DRS-VPT scans
carry no colour, and the paper normalises coordinates by the scene scale. Choices:
  - coord: the scan-frame coordinates divided by the scene scale s = mean distance of the
    points from their centroid; log(s) is returned for the model's zero-initialised scale gate
    (paper, "Encoding Images and Point Clouds"). Sonata's pretraining also applied CenterShift
    (x, y to the bounding-box centre, z minimum to 0); DRS-VPT must not: the scan pose head
    predicts where the scan frame's origin lies in the camera, and a centred input hides that
    origin (the perturbation's translation becomes unobservable, benchmarks/RESULTS.md,
    "Registration learnt");
  - colour: zeros. With the stem kept at 9 inputs this is exactly "dropping the colour columns of
    the stem" (SpatialLM's adaptation) while the pretrained stem stays loadable unchanged;
  - normal: estimated with open3d (k nearest neighbours, default 16) and oriented towards the
    sensor origin, since LiDAR sweeps and depth maps are seen from one viewpoint; map clouds
    built from several views pass their own origin or precomputed normals.
"""

from __future__ import annotations

import numpy as np

from drs_vpt_jax.utils.o3d import import_open3d


def scene_scale(coord: np.ndarray) -> float:
  """Mean distance of the points from their centroid (the paper's 'mean point range')."""
  coord = np.asarray(coord, np.float64)
  scale = float(np.mean(np.linalg.norm(coord - coord.mean(0), axis=1)))
  if not scale > 0:
    raise ValueError("all points coincide: the scene scale is zero")
  return scale


def estimate_normals(coord: np.ndarray, k: int = 16,
                     sensor_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
  """Unit normals [N, 3] from a k-nearest-neighbour plane fit, facing the sensor: open3d's,
  or, where open3d is not installed (an accelerator host's image), the same fit with SciPy's
  k-d tree (`knn_plane_normals`)."""
  try:
    o3d = import_open3d()
  except ImportError:
    return knn_plane_normals(coord, k, sensor_origin)
  cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(coord, np.float64)))
  cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=k))
  cloud.orient_normals_towards_camera_location(np.asarray(sensor_origin, np.float64))
  return np.asarray(cloud.normals, np.float32)


def knn_plane_normals(coord: np.ndarray, k: int = 16,
                      sensor_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
  """Unit normals [N, 3]: the least-variance direction of each point's k nearest neighbours
  (itself included), turned to face the sensor. open3d's estimate without open3d."""
  from scipy.spatial import cKDTree  # noqa: PLC0415
  coord = np.asarray(coord, np.float64)
  k = min(k, len(coord))
  _, neighbours = cKDTree(coord).query(coord, k)
  local = coord[neighbours.reshape(len(coord), k)]
  local = local - local.mean(1, keepdims=True)
  normals = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))[1][:, :, 0]
  towards = np.asarray(sensor_origin, np.float64) - coord
  normals = np.where(np.sum(normals * towards, -1, keepdims=True) < 0, -normals, normals)
  return normals.astype(np.float32)


def sonata_features(coord: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, float]:
  """[N, 9] float32 features (normalised coord, zero colour, normal) and log(scene scale)."""
  coord = np.asarray(coord, np.float64)
  if coord.shape != np.shape(normals):
    raise ValueError(f"coord {coord.shape} and normals {np.shape(normals)} differ in shape")
  scale = scene_scale(coord)
  feat = np.concatenate([coord / scale, np.zeros_like(coord), normals], 1)
  return feat.astype(np.float32), float(np.log(scale))
