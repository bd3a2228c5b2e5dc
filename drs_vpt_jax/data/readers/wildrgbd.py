"""WildRGB-D: object videos of RGB-D frames; the scan is the depth of the video fused.

    ROOT/<category>/scenes/scene_NNN/rgb/NNNNN.png, depth/NNNNN.png (uint16 mm, 0 invalid),
                                     metadata   JSON {w, h, K: 9 numbers column-major}
                                     cam_poses.txt   per line a frame id, then 16 numbers: the
                                                     camera-to-world 4x4 (OpenCV), row-major
    ROOT/<category>/nvs_list.json   {"train": ["scenes/scene_NNN", ...], "val": [...]}

The layout is that of wildrgbd/wildrgbd (README and its loaders) and of naver/dust3r's
datasets_preprocess/preprocess_wildrgbd.py (docs/data.md); files read with PIL and json.
Choices: the scan is the map fused from every stride-th frame's depth (depth_maps.build_map,
voxel centroids, cached; the paper aggregates several clouds where scenes are small), metric;
`split` picks the category's nvs_list.json entry (all scenes when a category has none);
`num_views` > 1 draws connected covisible sets per scene (covisibility.CovisibleSets, computed
from the depth and cached).
"""

from __future__ import annotations

import json
import os

import numpy as np

from drs_vpt_jax.data.concat import Concat
from drs_vpt_jax.data.covisibility import THRESHOLD, CovisibleSets, scene_cache
from drs_vpt_jax.data.depth_maps import MapConfig, PosedDepthScene
from drs_vpt_jax.data.io import need, read_depth_png, read_image
from drs_vpt_jax.data.sample import BadSample

DATASET = "wildrgbd"


def read_poses(path: str) -> dict[int, np.ndarray]:
  """{frame id: T_world_cam [4, 4]} of a cam_poses.txt."""
  poses = {}
  for n, line in enumerate(open(need(path, DATASET)), 1):
    if not line.strip():
      continue
    values = line.split()
    try:
      T = np.array(values[1:17], np.float64).reshape(4, 4)
      frame = int(float(values[0]))
    except ValueError as e:
      raise BadSample(f"{DATASET}: {path} line {n}: expected an id and 16 numbers: {e}") from e
    if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
      raise BadSample(f"{DATASET}: {path} line {n}: not a rigid 4x4")
    poses[frame] = T
  if not poses:
    raise BadSample(f"{DATASET}: {path} holds no poses")
  return poses


class WildRGBDScene(PosedDepthScene):
  """One object video as a posed-depth scene; every frame is a query of both splits."""

  def __init__(self, folder: str, *, map_config: MapConfig | None = None,
               cache_dir: str | None = None):
    self.root, self.dataset = folder, DATASET
    self.scene = "/".join(os.path.normpath(folder).split(os.sep)[-3:])  # category/scenes/scene
    path = os.path.join(folder, "metadata")
    try:
      meta = json.load(open(need(path, DATASET)))
      self.K = np.asarray(meta["K"], np.float64).reshape(3, 3).T  # stored column-major
      self.hw = (int(meta["h"]), int(meta["w"]))
    except (ValueError, KeyError, TypeError) as e:
      raise BadSample(f"{DATASET}: cannot read {path} (expected {{w, h, K}}): {e!r}") from e
    if self.K[0, 0] <= 0 or self.K[1, 1] <= 0 or not np.allclose(self.K[2], [0, 0, 1]):
      raise BadSample(f"{DATASET}: {path}: K {self.K.tolist()} is not a pinhole matrix "
                      "(read column-major)")
    self.poses = read_poses(os.path.join(folder, "cam_poses.txt"))
    self._frames = sorted(self.poses)
    self._setup("train", map_config, cache_dir)

  def frames(self, split: str) -> list[int]:
    return self._frames

  def frame_id(self, frame: int) -> str:
    return f"{frame:05d}"

  def _image(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
    path = os.path.join(self.root, "rgb", f"{frame:05d}.png")
    image = read_image(path, DATASET)
    if image.shape[:2] != self.hw:
      raise BadSample(f"{DATASET}: {path} is {image.shape[:2]}, metadata says {self.hw}")
    return image, self.K

  def _posed_depth(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    depth = read_depth_png(os.path.join(self.root, "depth", f"{frame:05d}.png"), DATASET)
    return depth, self.K, self.poses[frame]


class WildRGBD(Concat):
  """Random-access source over the scenes of the listed categories (module docstring)."""

  def __init__(self, root: str, categories: tuple[str, ...] | None = None, *,
               split: str = "train", num_views: int = 1, threshold: float = THRESHOLD,
               seed: int = 0, **scene_options):
    if not os.path.isdir(root):
      raise BadSample(f"{DATASET}: no dataset folder {root}")
    cats = sorted(categories or (d for d in os.listdir(root)
                                 if os.path.isdir(os.path.join(root, d, "scenes"))))
    folders = [f for c in cats for f in self._scene_folders(root, c, split)]
    if not folders:
      raise BadSample(f"{DATASET}: no scene of split {split!r} in {root} ({cats})")
    scenes = [WildRGBDScene(f, **scene_options) for f in folders]
    if num_views > 1:
      scenes = [CovisibleSets(s, num_views, seed=seed, threshold=threshold, cache=scene_cache(s))
                for s in scenes]
    super().__init__(scenes)

  @staticmethod
  def _scene_folders(root: str, category: str, split: str) -> list[str]:
    listing = os.path.join(root, category, "nvs_list.json")
    if os.path.isfile(listing):
      try:
        names = json.load(open(listing))[split]
      except (ValueError, KeyError, TypeError) as e:
        raise BadSample(f"{DATASET}: {listing} has no {split!r} list: {e!r}") from e
      return [os.path.join(root, category, n) for n in names]
    scenes = os.path.join(root, category, "scenes")
    return [os.path.join(scenes, d) for d in sorted(os.listdir(scenes))
            if os.path.isfile(os.path.join(scenes, d, "cam_poses.txt"))]
