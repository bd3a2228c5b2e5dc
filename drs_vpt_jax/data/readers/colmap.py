"""A COLMAP reconstruction (cameras, posed images, points3D with tracks) read through pycolmap
and reduced to NumPy arrays (no pycolmap object is kept, so readers pickle to loader workers):
what the SfM-based readers (MegaDepth, ETH3D) share."""

from __future__ import annotations

import os

import numpy as np

from drs_vpt_jax.data.covisibility import adjacency, walk_from
from drs_vpt_jax.data.io import read_image, require
from drs_vpt_jax.data.sample import BadSample


class SfMModel:
  """Registered images in id order: `names`, `K` [3, 3] (fx fy cx cy), `hw`, `T_cam_world`
  [4, 4] (COLMAP's cam_from_world), `models` and `params` (COLMAP's); `xyz` [P, 3] the points3D,
  `seen[i]` the point rows image i observes. Distorted cameras are refused unless
  `pinhole_only` is False (the reader then undistorts)."""

  def __init__(self, path: str, dataset: str, name: str = "", image_dir: str = "",
               depth_dir: str = "", pinhole_only: bool = True):
    self.dataset, self._adjacency = dataset, None
    pycolmap = require("pycolmap", dataset)
    if not os.path.isdir(path):
      raise BadSample(f"{dataset}: no COLMAP model folder {path}")
    try:
      rec = pycolmap.Reconstruction(path)
    except (ValueError, RuntimeError) as e:
      raise BadSample(f"{dataset}: cannot read the COLMAP model {path}: {e}") from e
    self.name, self.image_dir, self.depth_dir = name, image_dir, depth_dir
    ids = sorted(i for i, im in rec.images.items() if im.has_pose)
    self.names = [rec.images[i].name for i in ids]
    self.K, self.hw, self.T_cam_world, self.models, self.params = [], [], [], [], []
    for i in ids:
      cam = rec.images[i].camera
      self.models.append(cam.model.name)
      # Copies: np.asarray of pycolmap's float64 params is a view into the Reconstruction,
      # which is freed when this returns (a clean-clone run read garbage and NaN from it).
      self.params.append(np.array(cam.params, np.float64, copy=True))
      if pinhole_only and cam.model.name != "PINHOLE":
        raise BadSample(f"{dataset}: {path}: image {rec.images[i].name} has a {cam.model.name} "
                        "camera; the undistorted (PINHOLE) model is expected")
      self.K.append(np.array(cam.calibration_matrix(), np.float64, copy=True))
      self.hw.append((int(cam.height), int(cam.width)))
      T = np.eye(4)
      T[:3] = np.asarray(rec.images[i].cam_from_world().matrix(), np.float64)
      self.T_cam_world.append(T)
    index = {image_id: k for k, image_id in enumerate(ids)}
    self.xyz = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    self.seen: list[set[int]] = [set() for _ in ids]
    for row, p in enumerate(rec.points3D.values()):
      for e in p.track.elements:
        if e.image_id in index:
          self.seen[index[e.image_id]].add(row)

  def read_images(self, views: list[int]) -> np.ndarray:
    """uint8 [V, H, W, 3] of images `views` (image_dir/<name>), each checked against its camera."""
    images = []
    for v in views:
      image = read_image(os.path.join(self.image_dir, self.names[v]), self.dataset)
      if image.shape[:2] != self.hw[v]:
        raise BadSample(f"{self.dataset}: {self.names[v]} is {image.shape[:2]}, its camera "
                        f"{self.hw[v]}")
      images.append(image)
    return np.stack(images)

  def T_world_cam(self, views: list[int]) -> np.ndarray:
    """[V, 4, 4] camera-to-world of images `views`."""
    return np.stack([np.linalg.inv(self.T_cam_world[v]) for v in views])

  def walk(self, start: int, num_views: int, rng: np.random.Generator) -> list[int]:
    """Image `start`, then (num_views > 1) a walk over images that share its SfM points
    (covisibility.walk_from on `covisibility`, MapAnything's 25 % threshold)."""
    if num_views <= 1:
      return [start]
    if self._adjacency is None:
      self._adjacency = adjacency(self.covisibility())
    return walk_from(self._adjacency, start, num_views, rng)

  def covisibility(self) -> np.ndarray:
    """[F, F]: share of image i's points that image j also observes (a sparse product)."""
    from scipy import sparse  # noqa: PLC0415
    rows = np.concatenate([np.full(len(s), i) for i, s in enumerate(self.seen)] + [[]])
    cols = np.concatenate([sorted(s) for s in self.seen] + [[]])
    A = sparse.csr_matrix((np.ones(len(rows), np.float32), (rows.astype(np.int64),
                                                             cols.astype(np.int64))),
                          shape=(len(self.names), max(1, len(self.xyz))))
    shared = (A @ A.T).toarray()
    return (shared / np.maximum(1, np.diagonal(shared))[:, None]).astype(np.float32)
