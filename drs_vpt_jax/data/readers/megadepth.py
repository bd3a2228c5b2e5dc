"""MegaDepth: undistorted images against the up-to-scale SfM points they see.

    ROOT/Undistorted_SfM/<scene>/sparse/        COLMAP model (bin or txt; d2-net's
                                                image_undistorter output, PINHOLE cameras)
    ROOT/Undistorted_SfM/<scene>/images/<name>  the undistorted images
    ROOT/MegaDepth_v1/<scene>/dense0/depths/<stem>.h5   dataset "depth": z in SfM units, 0 invalid

MegaDepth_v1 ships the dense depth with undistorted images but without their intrinsics; the
PINHOLE model that matches them is the SfM release's model undistorted by COLMAP at the depth
maps' size (mihaidusmanu/d2-net megadepth_utils/undistort_reconstructions.py; glue-factory and
LoFTR train on the same), so that is what this reads, with pycolmap (the model) and h5py (the
depth). Sub-folder names are options. Choices:
  - the scan: the SfM points (points3D) observed by the sample's views, in the model's frame:
    up to scale (is_metric False: no scale loss; the paper's "recovered 3D points as up-to-scale
    supervision"), its grid then from the median nearest-neighbour distance (ScanBuilder);
  - depth: the view's h5 map where it matches the image; d2-net's rule skips files under 100 kB
    (MegaDepth's ordinal / foreground masks, not depth) and those are left at 0 (invalid),
    counted in `skipped`;
  - views: `num_views` > 1 walks from the item's image over views connected by the share of a
    view's SfM points another view also observes (SfMModel.walk, MapAnything's 25 %);
  - images whose camera is not PINHOLE are refused (a distorted model is not this layout).
"""

from __future__ import annotations

import os
from collections import Counter

import numpy as np

from drs_vpt_jax.data.readers.colmap import SfMModel
from drs_vpt_jax.data.io import need, require
from drs_vpt_jax.data.sample import BadSample, Sample, make_sample, relative_to_view0

DATASET = "megadepth"
MASK_BYTES = 100_000  # d2-net: smaller .h5 files are masks, not depth


def _scene(root: str, scene: str, model: str, images: str, depths: str) -> SfMModel:
  return SfMModel(os.path.join(root, model.format(scene=scene)), DATASET, name=scene,
                  image_dir=os.path.join(root, images.format(scene=scene)),
                  depth_dir=os.path.join(root, depths.format(scene=scene)))


class MegaDepth:
  """Random-access source: one sample per registered image of the listed scenes."""

  def __init__(self, root: str, scenes: tuple[str, ...] | None = None, *, num_views: int = 1,
               seed: int = 0, model: str = "Undistorted_SfM/{scene}/sparse",
               images: str = "Undistorted_SfM/{scene}/images",
               depths: str = "MegaDepth_v1/{scene}/dense0/depths"):
    parent = os.path.join(root, model.split("{scene}")[0])
    names = scenes or sorted(d for d in (os.listdir(parent) if os.path.isdir(parent) else [])
                             if os.path.isdir(os.path.join(root, model.format(scene=d))))
    if not names:
      raise BadSample(f"{DATASET}: no scene with a COLMAP model {model} under {parent}")
    self.scenes = [_scene(root, s, model, images, depths) for s in names]
    self.num_views, self.seed, self.skipped = num_views, seed, Counter()
    self._items = [(k, f) for k, s in enumerate(self.scenes) for f in range(len(s.names))]
    if not self._items:
      raise BadSample(f"{DATASET}: no registered image in {list(names)}")

  def __len__(self) -> int:
    return len(self._items)

  def _depth(self, scene: SfMModel, f: int) -> np.ndarray:
    h5py = require("h5py", DATASET)
    path = os.path.join(scene.depth_dir, os.path.splitext(scene.names[f])[0] + ".h5")
    if os.path.getsize(need(path, DATASET)) < MASK_BYTES:
      self.skipped["depth .h5 under 100 kB (a mask, not depth)"] += 1
      return np.zeros(scene.hw[f], np.float32)
    try:
      with h5py.File(path, "r") as h5:
        depth = np.asarray(h5["depth"], np.float32)
    except (OSError, KeyError) as e:
      raise BadSample(f"{DATASET}: cannot read depth {path}: {e!r}") from e
    if depth.shape != scene.hw[f]:
      raise BadSample(f"{DATASET}: depth {path} is {depth.shape}, its image {scene.hw[f]}")
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)

  def __getitem__(self, i: int) -> Sample:
    """Sample of view(s) [V, H, W, 3], K, T_cam0_cami, the SfM points they see, depth."""
    k, f = self._items[i]
    scene = self.scenes[k]
    views = scene.walk(f, self.num_views, np.random.default_rng([self.seed, int(i)]))
    images = scene.read_images(views)
    rows = sorted(set().union(*(scene.seen[v] for v in views)))
    if not rows:
      raise BadSample(f"{DATASET}: {scene.name}: views {[scene.names[v] for v in views]} "
                      "observe no SfM point")
    return make_sample(images=images, intrinsics=np.stack([scene.K[v] for v in views]),
                       T_cam0_cami=relative_to_view0(scene.T_world_cam(views)),
                       points=scene.xyz[rows],
                       T_cam0_scan=scene.T_cam_world[views[0]], is_metric=False,
                       dataset=DATASET, scene=scene.name,
                       frames=tuple(scene.names[v] for v in views), scan_id=f"{scene.name}/sfm",
                       depth=np.stack([self._depth(scene, v) for v in views]))
