"""The sample every reader produces and every transform consumes.

A `Sample` is one registration problem: V >= 1 images of a scene and one scan, with the ground
truth. Frames and units (DESIGN.md conventions):

  images        uint8 [V, H, W, 3]  RGB; all views of a sample share H and W
  intrinsics    float32 [V, 3, 3]   pinhole K at the images' resolution (OpenCV, integer pixel
                                    centres)
  T_cam0_cami   float32 [V, 4, 4]   maps camera-i points into camera 0 (view 0: identity)
  points        float32 [K, 3]      the scan in its own frame (LiDAR / map frame), metres if
                                    is_metric
  T_cam0_scan   float32 [4, 4]      maps scan points into camera 0: the registration target
  is_metric     bool                False for up-to-scale data (no scale loss)
  dataset, scene                    names; frames: one id per view (tuple of V strings)
  depth         float32 [V, H, W]   optional ground-truth depth along z in metres, 0 = invalid
  intensity     float32 [K]         optional per-point reflectance
  normals       float32 [K, 3]      optional unit surface normals in the scan frame (known for
                                    rendered scans; otherwise the scan builder estimates them)
  scan_id       str                 id of the scan (a sweep's frame, or the map's name)

`validate` checks shapes, dtypes, finiteness and rigidity and raises `BadSample` naming the
sample; pipelines configured to skip count such samples instead.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import numpy as np


class BadSample(ValueError):
  """A sample (or its files) cannot be used; the message names the dataset and frame."""


@dataclasses.dataclass
class Sample:
  images: np.ndarray
  intrinsics: np.ndarray
  T_cam0_cami: np.ndarray
  points: np.ndarray
  T_cam0_scan: np.ndarray
  is_metric: bool
  dataset: str
  scene: str
  frames: tuple[str, ...]
  scan_id: str = ""
  depth: np.ndarray | None = None
  intensity: np.ndarray | None = None
  normals: np.ndarray | None = None

  @property
  def name(self) -> str:
    return f"{self.dataset}/{self.scene}/{','.join(self.frames)}"

  @property
  def num_views(self) -> int:
    return int(self.images.shape[0])

  @property
  def image_hw(self) -> tuple[int, int]:
    return int(self.images.shape[1]), int(self.images.shape[2])

  def replace(self, **changes) -> Sample:
    return dataclasses.replace(self, **changes)


def _rigid(T: np.ndarray, atol: float = 1e-3) -> bool:
  R = T[..., :3, :3]
  eye = np.broadcast_to(np.eye(3), R.shape)
  bottom = np.broadcast_to([0.0, 0.0, 0.0, 1.0], T.shape[:-2] + (4,))
  return bool(np.all(np.isfinite(T)) and np.allclose(R @ np.swapaxes(R, -1, -2), eye, atol=atol)
              and np.all(np.linalg.det(R) > 0) and np.allclose(T[..., 3, :], bottom))


# A principal point further than this share of the image size from its centre (or outside the
# image) belongs to another image size: a resized or cropped image with the full-size
# calibration (a KITTI frame halved to 621 x 188 with its P2 puts it 300 px, 48 %, off).
MAX_PRINCIPAL_OFFSET = 0.3


def intrinsics_problem(K: np.ndarray, image_hw: tuple[int, int]) -> str | None:
  """What makes pinhole K [3, 3] impossible for an image of image_hw, or None."""
  K = np.asarray(K, np.float64)
  h, w = image_hw
  if K.shape != (3, 3) or not np.all(np.isfinite(K)):
    return f"intrinsics must be a finite 3 x 3 matrix, got {K.shape}"
  fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
  if fx <= 0 or fy <= 0:
    return f"focal lengths must be positive, got fx = {fx:g}, fy = {fy:g}"
  off = max(abs(cx - (w - 1) / 2) / w, abs(cy - (h - 1) / 2) / h)
  if not (0 <= cx <= w - 1 and 0 <= cy <= h - 1) or off > MAX_PRINCIPAL_OFFSET:
    return (f"the principal point ({cx:.1f}, {cy:.1f}) is {'outside' if off > 0.5 else 'far from the centre of'} "
            f"an image of {w} x {h} ({100 * off:.0f} % of its size off centre, at most "
            f"{100 * MAX_PRINCIPAL_OFFSET:.0f} %): the calibration is for another image size "
            "(resized or cropped?)")
  return None


def validate(s: Sample) -> Sample:
  """The sample itself, or BadSample saying what is wrong with it."""
  def bad(what):
    raise BadSample(f"{s.name}: {what}")

  if s.images.dtype != np.uint8 or s.images.ndim != 4 or s.images.shape[-1] != 3:
    bad(f"images must be uint8 [V, H, W, 3], got {s.images.dtype} {s.images.shape}")
  v, h, w = s.images.shape[:3]
  if v < 1 or h < 1 or w < 1:
    bad(f"empty images {s.images.shape}")
  if len(s.frames) != v:
    bad(f"{len(s.frames)} frame ids for {v} views")
  if s.intrinsics.shape != (v, 3, 3) or not np.all(np.isfinite(s.intrinsics)):
    bad(f"intrinsics must be finite [V, 3, 3], got {s.intrinsics.shape}")
  if np.any(s.intrinsics[:, 0, 0] <= 0) or np.any(s.intrinsics[:, 1, 1] <= 0):
    bad("non-positive focal length")
  for k, K in enumerate(s.intrinsics):
    if problem := intrinsics_problem(K, (h, w)):
      bad(f"view {k}: {problem}")
  if s.T_cam0_cami.shape != (v, 4, 4) or not _rigid(s.T_cam0_cami):
    bad("T_cam0_cami must be rigid [V, 4, 4]")
  if not np.allclose(s.T_cam0_cami[0], np.eye(4), atol=1e-5):
    bad("T_cam0_cami[0] must be the identity (view 0 defines the frame)")
  if s.T_cam0_scan.shape != (4, 4) or not _rigid(s.T_cam0_scan):
    bad("T_cam0_scan must be a rigid [4, 4]")
  if s.points.ndim != 2 or s.points.shape[1] != 3 or len(s.points) == 0:
    bad(f"points must be a non-empty [K, 3], got {s.points.shape}")
  if not np.all(np.isfinite(s.points)):
    bad(f"{int(np.sum(~np.isfinite(s.points).all(1)))} non-finite points")
  if s.depth is not None and (s.depth.shape != (v, h, w) or not np.all(np.isfinite(s.depth))):
    bad(f"depth must be finite [V, H, W], got {s.depth.shape}")
  if s.intensity is not None and s.intensity.shape != (len(s.points),):
    bad(f"intensity must be [K], got {s.intensity.shape}")
  if s.normals is not None and (s.normals.shape != s.points.shape or
                                not np.all(np.isfinite(s.normals))):
    bad(f"normals must be finite [K, 3], got {s.normals.shape}")
  return s


def make_sample(*, images, intrinsics, T_cam0_cami, points, T_cam0_scan, is_metric, dataset,
                scene, frames, scan_id="", depth=None, intensity=None, normals=None) -> Sample:
  """A validated Sample with the schema's dtypes."""
  f32 = lambda x: None if x is None else np.asarray(x, np.float32)
  return validate(Sample(
      np.asarray(images, np.uint8), f32(intrinsics), f32(T_cam0_cami), f32(points),
      f32(T_cam0_scan), bool(is_metric), dataset, scene, tuple(str(f) for f in frames),
      scan_id, f32(depth), f32(intensity), f32(normals)))


def relative_to_view0(T_world_cami: np.ndarray) -> np.ndarray:
  """[V, 4, 4] camera-to-world poses -> T_cam0_cami (view 0 becomes the identity)."""
  T = np.asarray(T_world_cami, np.float64)
  return np.linalg.inv(T[0])[None] @ T


# ------------------------------------------- a sequence reader's parts (readers/base.py)


class ImageView(NamedTuple):
  """One item's camera image; no scan read."""
  image: np.ndarray  # uint8 [H, W, 3] (pinhole: undistorted where the camera is not)
  K: np.ndarray  # [3, 3] at the image's resolution
  frame: str  # the view's id in Sample.frames


class Scan(NamedTuple):
  """One item's scan and the camera it is registered to; no pixels read."""
  points: np.ndarray  # float32 [N, 3] in the scan's frame
  T_cam_scan: np.ndarray  # [4, 4] scan frame -> the item's camera
  K: np.ndarray  # [3, 3] that camera's (as ImageView.K)
  image_hw: tuple[int, int]  # its image size, from the calibration or the image's header
  scene: str
  scan_id: str
  intensity: np.ndarray | None = None  # float32 [N]


def views_sample(views: Sequence[ImageView], scan: Scan, T_cam0_cami: np.ndarray, dataset: str
                 ) -> Sample:
  """The metric Sample of views (view 0 the scan's camera) and a scan."""
  return make_sample(images=np.stack([v.image for v in views]),
                     intrinsics=np.stack([v.K for v in views]), T_cam0_cami=T_cam0_cami,
                     points=scan.points, T_cam0_scan=scan.T_cam_scan, is_metric=True,
                     dataset=dataset, scene=scan.scene, frames=tuple(v.frame for v in views),
                     scan_id=scan.scan_id, intensity=scan.intensity)
