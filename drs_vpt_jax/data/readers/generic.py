"""A user's own data: one scan and posed images described by a small JSON file.

    FOLDER/scene.json
    {
      "scan": "scan.ply",                   # .ply / .pcd / .bin (x y z i float32) / .npy [N, >=3]
      "scan_columns": 5,                    # optional: float32 columns of a .bin (io.bin_columns)
      "is_metric": true,                    # optional, default true
      "T_world_scan": [[...4x4...]],        # optional, default identity
      "images": [
        {"file": "cam0.png",
         "intrinsics": [fx, fy, cx, cy],    # or "K": 3x3
         "T_world_cam": [[...4x4...]]},     # camera-to-world (OpenCV camera); optional
        ...
      ]
    }

Paths are relative to FOLDER. `read_inputs` returns what inference needs (images, K, scan) and
works without any pose; `GenericFolder[i]` is a training/evaluation Sample and needs every
image's T_world_cam (the ground truth T_cam0_scan = inv(T_world_cam0) T_world_scan).
All images of one folder must share their size.
"""

from __future__ import annotations

import json
import os
from typing import NamedTuple

import numpy as np

from drs_vpt_jax.data.io import need, read_image, read_scan
from drs_vpt_jax.data.sample import BadSample, Sample, make_sample, relative_to_view0

DATASET = "generic"


class Inputs(NamedTuple):
  images: np.ndarray  # uint8 [V, H, W, 3]
  intrinsics: np.ndarray  # float32 [V, 3, 3]
  points: np.ndarray  # float32 [K, 3] scan frame
  intensity: np.ndarray | None
  T_world_cam: np.ndarray | None  # [V, 4, 4] if every image has a pose
  T_world_scan: np.ndarray  # [4, 4]
  is_metric: bool


def intrinsics_matrix(entry: dict, where: str) -> np.ndarray:
  """3x3 K from {"K": 3x3} or {"intrinsics": [fx, fy, cx, cy]}."""
  if "K" in entry:
    K = np.asarray(entry["K"], np.float64)
  elif "intrinsics" in entry and len(entry["intrinsics"]) == 4:
    fx, fy, cx, cy = entry["intrinsics"]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
  else:
    raise BadSample(f"{where}: needs 'K' (3x3) or 'intrinsics' [fx, fy, cx, cy]")
  if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
    raise BadSample(f"{where}: intrinsics {K.tolist()} make no sense (need finite, fx, fy > 0)")
  return K


def _pose(value, where: str) -> np.ndarray:
  T = np.asarray(value, np.float64)
  if T.shape != (4, 4) or not np.all(np.isfinite(T)):
    raise BadSample(f"{where}: expected a finite 4x4 pose")
  return T


def read_inputs(folder: str) -> Inputs:
  """Everything scene.json describes, poses optional."""
  path = need(os.path.join(folder, "scene.json"), DATASET)
  try:
    spec = json.load(open(path))
  except json.JSONDecodeError as e:
    raise BadSample(f"{DATASET}: {path} is not valid JSON: {e}") from e
  if "scan" not in spec or not spec.get("images"):
    raise BadSample(f"{DATASET}: {path} needs 'scan' and a non-empty 'images' list")
  points, intensity = read_scan(os.path.join(folder, spec["scan"]), DATASET,
                                spec.get("scan_columns"))
  images, Ks, poses = [], [], []
  for i, entry in enumerate(spec["images"]):
    where = f"{path}: images[{i}]"
    images.append(read_image(os.path.join(folder, entry["file"]), DATASET))
    Ks.append(intrinsics_matrix(entry, where))
    if "T_world_cam" in entry:
      poses.append(_pose(entry["T_world_cam"], where))
  if len({im.shape for im in images}) > 1:
    raise BadSample(f"{DATASET}: {path}: images differ in size {[im.shape for im in images]}")
  T_world_scan = _pose(spec.get("T_world_scan", np.eye(4)), f"{path}: T_world_scan")
  return Inputs(np.stack(images), np.stack(Ks).astype(np.float32), points, intensity,
                np.stack(poses) if len(poses) == len(images) else None, T_world_scan,
                bool(spec.get("is_metric", True)))


class GenericFolder:
  """Random-access source over folders of scene.json (one sample each): `folders` named one by
  one, or `root`, a folder of scene.json itself or one whose subfolders hold one each (sorted),
  as the other readers take their dataset's root."""

  def __init__(self, folders: list[str] | None = None, root: str | None = None):
    if (folders is None) == (root is None):
      raise ValueError(f"{DATASET}: give either folders (a list of scene.json folders) or root "
                       "(a folder of them, or one scene.json folder)")
    if root is not None:
      if not os.path.isdir(root):
        raise ValueError(f"{DATASET}: root {root} is not a folder")
      if os.path.isfile(os.path.join(root, "scene.json")):
        folders = [root]
      else:
        folders = sorted(os.path.join(root, d) for d in os.listdir(root)
                         if os.path.isfile(os.path.join(root, d, "scene.json")))
      if not folders:
        raise ValueError(f"{DATASET}: root {root} holds no scene.json, nor do its subfolders")
    self.folders = list(folders)

  def __len__(self) -> int:
    return len(self.folders)

  def __getitem__(self, i: int) -> Sample:
    folder = self.folders[i]
    x = read_inputs(folder)
    if x.T_world_cam is None:
      raise BadSample(f"{DATASET}: {folder}: every image needs T_world_cam for a ground truth")
    frames = tuple(str(k) for k in range(len(x.images)))
    return make_sample(images=x.images, intrinsics=x.intrinsics,
                       T_cam0_cami=relative_to_view0(x.T_world_cam), points=x.points,
                       T_cam0_scan=np.linalg.inv(x.T_world_cam[0]) @ x.T_world_scan,
                       is_metric=x.is_metric, dataset=DATASET,
                       scene=os.path.basename(os.path.normpath(folder)), frames=frames,
                       scan_id=os.path.basename(os.path.normpath(folder)), intensity=x.intensity)
