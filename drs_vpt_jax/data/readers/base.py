"""What a LiDAR-and-camera sequence reader provides beyond `Sample`s: an item's image alone and
its scan alone, so N-view sampling reads one scan per sample and covisibility reads no pixels.

Items are (camera image, sweep) pairs of one sequence; `Sequence.__getitem__` builds the
single-view Sample from the two accessors, and `covisibility.CovisibleItems` builds N-view
samples from N `image_view`s and view 0's `scan`.
"""

from __future__ import annotations

import abc

import numpy as np

from drs_vpt_jax.data.sample import ImageView, Sample, Scan, views_sample


class Sequence(abc.ABC):
  """Base of the single-view LiDAR-and-camera readers (KITTI odometry, nuScenes, Argoverse 2,
  PandaSet, Oxford Spires, GrandTour). A subclass sets `dataset` and provides `__len__`,
  `image_view(i)`, `scan(i)`, `group(i)` (its sequence and camera: multi-view samples stay in
  one) and `world_pose(i)` (T_world_cam [4, 4] of item i's camera), each raising BadSample
  for an item it cannot read."""

  dataset: str

  @abc.abstractmethod
  def image_view(self, i: int) -> ImageView:
    """Item i's image and K."""

  @abc.abstractmethod
  def scan(self, i: int) -> Scan:
    """Item i's scan, T_cam_scan and its camera's K and image size."""

  def __getitem__(self, i: int) -> Sample:
    """Sample: images [1, H, W, 3], intrinsics [1, 3, 3], T_cam0_cami identity, the item's
    scan, T_cam0_scan, intensity where the sensor gives it."""
    return views_sample([self.image_view(i)], self.scan(i), np.eye(4)[None], self.dataset)
