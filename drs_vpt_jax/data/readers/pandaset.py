"""PandaSet: one camera image and the LiDAR frame of the same index, the scan in the LiDAR's frame.

    ROOT/<seq>/lidar/NN.pkl.gz        pandas DataFrame x y z (world, m) i (0-255) t (s) d (0: the
                                      360 Pandar64, 1: the front-facing PandarGT); .pkl accepted
               lidar/poses.json       per frame {"position": {x, y, z}, "heading": {w, x, y, z}}:
                                      the LiDAR (ego) frame -> world
               lidar/timestamps.json  per frame, Unix seconds
               camera/<camera>/NN.jpg, poses.json (camera -> world, OpenCV axes), timestamps.json,
                                      intrinsics.json {fx, fy, cx, cy}

The layout and conventions are those of scaleapi/pandaset-devkit (sensors.py, geometry.py), which
is not on the package registry: the files are read with pandas and json, as the devkit reads
them (docs/data.md). Choices:
  - items: one per (sequence, frame, camera); LiDAR frame i is paired with camera frame i, as the
    devkit and its users do, when their timestamps lie within `max_gap_ms`, else counted in
    `skipped`;
  - the scan: the points of `lidar` ("pandar64", "pandargt" or "both") moved from world into
    the frame of lidar/poses.json (x right, y forward, z up), so that the target is the rig's
    extrinsic at that frame: T_cam_scan = inv(T_world_cam) T_world_lidar, each pose its own
    sensor's (the two are taken at their own times; their offset is not constant);
  - the released images are pinhole (intrinsics.json has no distortion; the devkit projects
    with K alone).
"""

from __future__ import annotations

import os
import pickle
import zlib
from collections import Counter

import numpy as np

from drs_vpt_jax.data.io import need, read_image, read_image_hw, read_json, require
from drs_vpt_jax.data.readers.base import Sequence
from drs_vpt_jax.data.sample import BadSample, ImageView, Scan
from drs_vpt_jax.data.transforms import quat_to_matrix

DATASET = "pandaset"
CAMERAS = ("front_camera", "front_left_camera", "front_right_camera", "left_camera",
           "right_camera", "back_camera")
LIDARS = {"pandar64": (0,), "pandargt": (1,), "both": (0, 1)}


def read_poses(path: str) -> np.ndarray:
  """[F, 4, 4] sensor -> world of a poses.json (heading w x y z named, position x y z)."""
  try:
    return np.stack([_pose(p) for p in read_json(path, DATASET)])
  except (KeyError, TypeError, ValueError) as e:
    raise BadSample(f"{DATASET}: {path}: expected a list of {{position, heading}}: {e!r}") from e


def read_intrinsics(path: str) -> np.ndarray:
  """K [3, 3] of an intrinsics.json {fx, fy, cx, cy}."""
  k = read_json(path, DATASET)
  try:
    K = np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1]], np.float64)
  except (KeyError, TypeError, ValueError) as e:
    raise BadSample(f"{DATASET}: {path}: expected {{fx, fy, cx, cy}}: {e!r}") from e
  if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
    raise BadSample(f"{DATASET}: {path}: focal lengths must be finite and positive, got {k}")
  return K


def _pose(entry: dict) -> np.ndarray:
  q, t = entry["heading"], entry["position"]
  T = np.eye(4)
  T[:3, :3] = quat_to_matrix([q["x"], q["y"], q["z"], q["w"]])
  T[:3, 3] = [t["x"], t["y"], t["z"]]
  if not np.all(np.isfinite(T)):
    raise ValueError(f"non-finite pose {entry}")
  return T


def _lidar_file(folder: str, frame: int) -> str:
  """lidar/NN.pkl.gz, or NN.pkl as some copies ship it."""
  gz = os.path.join(folder, "lidar", f"{frame:02d}.pkl.gz")
  plain = gz[:-3]
  return plain if not os.path.isfile(gz) and os.path.isfile(plain) else gz


class PandaSet(Sequence):
  """Random-access source of `Sample`s, one per (sequence, frame, camera) (module docstring).

  root: the folder of sequence folders. sequences: their names (default all with lidar/).
  cameras: any of CAMERAS. lidar: "pandar64", "pandargt" or "both".
  """

  dataset = DATASET

  def __init__(self, root: str, sequences: tuple[str, ...] | None = None, *,
               cameras: tuple[str, ...] = ("front_camera",), lidar: str = "both",
               max_gap_ms: float = 50.0):
    if lidar not in LIDARS:
      raise ValueError(f"{DATASET}: lidar must be one of {sorted(LIDARS)}, got {lidar!r}")
    if unknown := [c for c in cameras if c not in CAMERAS]:
      raise BadSample(f"{DATASET}: unknown camera(s) {unknown}; PandaSet has {list(CAMERAS)}")
    if not os.path.isdir(root):
      raise BadSample(f"{DATASET}: no dataset folder {root}")
    self.root, self.sensors = root, LIDARS[lidar]
    self.skipped: Counter[str] = Counter()
    self._cameras: dict[tuple[str, str], np.ndarray] = {}  # (sequence, camera) -> K
    # sequence, frame, camera, T_cam_lidar, T_lidar_world, T_world_cam
    self._items: list[tuple[str, int, str, np.ndarray, np.ndarray, np.ndarray]] = []
    for seq in sorted(sequences or (d for d in os.listdir(root)
                                    if os.path.isdir(os.path.join(root, d, "lidar")))):
      self._add_sequence(seq, cameras, max_gap_ms / 1e3)
    if not self._items:
      raise BadSample(f"{DATASET}: no (LiDAR, camera) frame pair in {root} for {list(cameras)} "
                      f"(skipped: {dict(self.skipped)})")

  def _add_sequence(self, seq: str, cameras, max_gap_s: float):
    folder = os.path.join(self.root, seq)
    T_world_lidar = read_poses(os.path.join(folder, "lidar", "poses.json"))
    t_lidar = np.asarray(read_json(os.path.join(folder, "lidar", "timestamps.json"), DATASET),
                         np.float64)
    for cam in cameras:
      cam_dir = os.path.join(folder, "camera", cam)
      self._cameras[seq, cam] = read_intrinsics(os.path.join(cam_dir, "intrinsics.json"))
      T_world_cam = read_poses(os.path.join(cam_dir, "poses.json"))
      t_cam = np.asarray(read_json(os.path.join(cam_dir, "timestamps.json"), DATASET),
                         np.float64)
      frames = min(len(T_world_lidar), len(t_lidar), len(T_world_cam), len(t_cam))
      if len({len(T_world_lidar), len(t_lidar), len(T_world_cam), len(t_cam)}) > 1:
        self.skipped[f"{seq}/{cam}: frames beyond the shortest pose/timestamp list"] += (
            max(len(T_world_lidar), len(T_world_cam)) - frames)
      for i in range(frames):
        if abs(t_cam[i] - t_lidar[i]) > max_gap_s:
          self.skipped[f"LiDAR and {cam} more than {max_gap_s * 1e3:g} ms apart"] += 1
          continue
        self._items.append((seq, i, cam, np.linalg.inv(T_world_cam[i]) @ T_world_lidar[i],
                            np.linalg.inv(T_world_lidar[i]), T_world_cam[i]))

  def __len__(self) -> int:
    return len(self._items)

  def group(self, i: int) -> str:
    """Item i's group, "<sequence>/<camera>" (multi-view samples stay in one)."""
    return f"{self._items[i][0]}/{self._items[i][2]}"

  def world_pose(self, i: int) -> np.ndarray:
    """T_world_cam [4, 4] of item i (camera/<camera>/poses.json)."""
    return self._items[i][5]

  def _image_path(self, i: int) -> str:
    seq, frame, cam = self._items[i][:3]
    return os.path.join(self.root, seq, "camera", cam, f"{frame:02d}.jpg")

  def image_view(self, i: int) -> ImageView:
    seq, frame, cam = self._items[i][:3]
    return ImageView(read_image(self._image_path(i), DATASET), self._cameras[seq, cam],
                     f"{cam}/{frame:02d}")

  def scan(self, i: int) -> Scan:
    """The chosen sensors' points in the LiDAR frame (the release stores them in the world
    frame), intensity 0-255; the image size from the JPEG's header."""
    seq, frame, cam, T_cam_lidar, T_lidar_world, _ = self._items[i]
    pd = require("pandas", DATASET)
    path = need(_lidar_file(os.path.join(self.root, seq), frame), DATASET)
    try:
      table = pd.read_pickle(path)
      xyz, s, d = (table[["x", "y", "z"]].to_numpy(np.float64), table["i"].to_numpy(np.float32),
                   table["d"].to_numpy())
    except (OSError, EOFError, ValueError, KeyError, TypeError, pickle.UnpicklingError,
            zlib.error) as e:
      raise BadSample(f"{DATASET}: cannot read {path}: {e!r}") from e
    keep = np.isin(d, self.sensors)
    if not keep.any():
      raise BadSample(f"{DATASET}: {path} has no points of sensor(s) d in {self.sensors}")
    points = xyz[keep] @ T_lidar_world[:3, :3].T + T_lidar_world[:3, 3]
    return Scan(points.astype(np.float32), T_cam_lidar, self._cameras[seq, cam],
                read_image_hw(self._image_path(i), DATASET), seq, f"{seq}/{frame:02d}", s[keep])
