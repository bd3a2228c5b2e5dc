"""MapAnything's WAI scene folders: posed images with depth, the scan a map fused from the depth.

    ROOT/<scene>/scene_meta.json   frames [{frame_name, <modality keys>, transform_matrix (4x4
                                   camera-to-world, OpenCV), optional fl_x fl_y cx cy w h
                                   camera_model}], frame_modalities {name: {frame_key, format}},
                                   scene-level camera_model fl_x fl_y cx cy w h, scale_type
                 images/..., depth/<frame>.exr (or rendered_depth/: ScanNet++), single-channel
                                   z in metres (0 invalid, negative "ambiguous")
                 covisibility/v0/pairwise_covisibility--NxN.npy   float32, rows and columns in
                                   frames order (MapAnything's precompute)

The format is that of facebookresearch/map-anything (mapanything/utils/wai/core.py, io.py,
camera.py; data_processing/README.md; the ETH3D, ScanNet++ and MegaDepth dataset classes in
mapanything/datasets/wai/). Choices:
  - intrinsics: the frame's keys over the scene's; only PINHOLE is read (MapAnything's
    processing undistorts every dataset it trains on; an OPENCV or OPENCV_FISHEYE scene is
    refused, naming MapAnything's undistortion stage);
  - depth: `depth_key` (default the first of "depth", "rendered_depth" in frame_modalities),
    read with OpenEXR (MapAnything writes it with OpenCV; this OpenCV wheel has no EXR codec);
    negative and non-finite values count as invalid, as MapAnything's loaders treat them;
  - the scan: the map fused from every stride-th frame's depth (depth_maps.build_map, cached),
    in the scene's world frame: the paper's "depth-derived point clouds" of ETH3D, ScanNet++,
    WildRGBD; metric unless scale_type says otherwise (MegaDepth's "colmap"), or `is_metric`;
  - views: `num_views` > 1 draws connected sets (covisibility.CovisibleSets) from the scene's
    precomputed matrix when it has one (MapAnything's, read as it is), else from one computed
    here from the depth and cached; `threshold` is MapAnything's covisibility_thres (0.25;
    ETH3D 0.025).
A scene has no train / test split of its own: `frames(split)` lists every frame.
"""

from __future__ import annotations

import glob
import json
import os

import numpy as np

from drs_vpt_jax.data.concat import Concat
from drs_vpt_jax.data.covisibility import THRESHOLD, CovisibleSets, scene_cache
from drs_vpt_jax.data.depth_maps import MapConfig, PosedDepthScene
from drs_vpt_jax.data.io import need, read_depth_exr, read_image
from drs_vpt_jax.data.sample import BadSample

DATASET = "wai"
DEPTH_KEYS = ("depth", "rendered_depth")
_INTRINSICS = ("fl_x", "fl_y", "cx", "cy")


def read_scene_meta(folder: str) -> dict:
  path = need(os.path.join(folder, "scene_meta.json"), DATASET)
  try:
    with open(path) as f:
      meta = json.load(f)
    if not isinstance(meta.get("frames"), list) or not meta["frames"]:
      raise ValueError("no frames")
    return meta
  except ValueError as e:
    raise BadSample(f"{DATASET}: cannot read {path}: {e}") from e


class WaiScene(PosedDepthScene):
  """One WAI scene folder as a posed-depth scene (module docstring)."""

  def __init__(self, folder: str, *, depth_key: str | None = None, is_metric: bool | None = None,
               map_config: MapConfig | None = None, cache_dir: str | None = None,
               split: str = "train"):
    self.root, self.scene = folder, os.path.basename(os.path.normpath(folder))
    self.meta = read_scene_meta(folder)
    self.dataset = str(self.meta.get("dataset_name", DATASET))
    modalities = self.meta.get("frame_modalities", {})
    self.image_key = modalities.get("image", {}).get("frame_key", "image")
    depth_key = depth_key or next((k for k in DEPTH_KEYS if k in modalities), None)
    if depth_key not in modalities:
      raise BadSample(f"{DATASET}: {folder}/scene_meta.json has no depth modality "
                      f"({DEPTH_KEYS}); it has {sorted(modalities)}")
    self.depth_key = modalities[depth_key].get("frame_key", depth_key)
    scale = self.meta.get("scale_type", "metric")
    self.is_metric = scale == "metric" if is_metric is None else is_metric
    self.K = [self._intrinsics(f) for f in self.meta["frames"]]
    self._setup(split, map_config, cache_dir)

  def _intrinsics(self, frame: dict) -> np.ndarray:
    """K [3, 3] of a frame (its keys over the scene's); BadSample unless PINHOLE."""
    value = lambda key: frame.get(key, self.meta.get(key))
    model = value("camera_model")
    if model != "PINHOLE":
      raise BadSample(f"{DATASET}: {self.root}: frame {frame.get('frame_name')} has camera model "
                      f"{model!r}; only undistorted PINHOLE scenes are read (run MapAnything's "
                      "wai_processing undistortion stage first)")
    if any(value(k) is None for k in _INTRINSICS):
      raise BadSample(f"{DATASET}: {self.root}: frame {frame.get('frame_name')} lacks one of "
                      f"{_INTRINSICS}")
    fx, fy, cx, cy = (float(value(k)) for k in _INTRINSICS)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

  def frames(self, split: str) -> list[int]:
    return list(range(len(self.meta["frames"])))

  def frame_id(self, frame: int) -> str:
    return str(self.meta["frames"][frame].get("frame_name", frame))

  def _path(self, frame: int, key: str) -> str:
    entry = self.meta["frames"][frame]
    if key not in entry:
      raise BadSample(f"{DATASET}: {self.root}: frame {self.frame_id(frame)} has no {key!r}")
    return os.path.join(self.root, entry[key])

  def _image(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
    image = read_image(self._path(frame, self.image_key), DATASET)
    entry, K = self.meta["frames"][frame], self.K[frame]
    w, h = entry.get("w", self.meta.get("w")), entry.get("h", self.meta.get("h"))
    if w is not None and h is not None and image.shape[:2] != (int(h), int(w)):
      raise BadSample(f"{DATASET}: {self._path(frame, self.image_key)} is {image.shape[:2]}, "
                      f"scene_meta.json says {int(h)} x {int(w)}")
    return image, K

  def _posed_depth(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T = np.asarray(self.meta["frames"][frame].get("transform_matrix"), np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
      raise BadSample(f"{DATASET}: {self.root}: frame {self.frame_id(frame)} has no finite 4x4 "
                      "transform_matrix")
    return read_depth_exr(self._path(frame, self.depth_key), DATASET), self.K[frame], T

  def covisibility_file(self) -> str | None:
    """MapAnything's precomputed matrix of this scene, if it has one."""
    found = sorted(glob.glob(os.path.join(self.root, "covisibility", "v0", "*.npy")))
    return found[0] if found else None


class Wai(Concat):
  """Random-access source over the scenes of a WAI dataset folder: one sample per frame (one
  view), or with num_views > 1 a connected covisible set per frame slot of each scene."""

  def __init__(self, root: str, scenes: tuple[str, ...] | None = None, *, num_views: int = 1,
               threshold: float = THRESHOLD, seed: int = 0, **scene_options):
    if not os.path.isdir(root):
      raise BadSample(f"{DATASET}: no dataset folder {root}")
    names = sorted(scenes or (d for d in os.listdir(root)
                              if os.path.isfile(os.path.join(root, d, "scene_meta.json"))))
    if not names:
      raise BadSample(f"{DATASET}: no <scene>/scene_meta.json in {root}")
    scenes = [WaiScene(os.path.join(root, n), **scene_options) for n in names]
    if num_views > 1:
      scenes = [CovisibleSets(s, num_views, seed=seed, threshold=threshold,
                              cache=s.covisibility_file() or scene_cache(s)) for s in scenes]
    super().__init__(scenes)

