"""Argoverse 2 Sensor Dataset: one ring-camera image and the LiDAR sweep nearest in time.

    ROOT/<log_id>/sensors/lidar/<t_ns>.feather          x y z (float16, m), intensity, laser_number,
                                                         offset_ns; both LiDARs, egovehicle frame
                  sensors/cameras/<camera>/<t_ns>.jpg   undistorted, 20 fps
                  calibration/egovehicle_SE3_sensor.feather   sensor -> egovehicle, qw-first
                  calibration/intrinsics.feather        fx_px fy_px cx_px cy_px k1-k3 height_px width_px
                  city_SE3_egovehicle.feather           egovehicle -> city at every sweep and image time

ROOT is a split folder (train/, val/ or test/ of the release). Read through the `av2` package
(av2.utils.io, PinholeCamera.from_feather, av2's quaternion convention); the layout and
conventions are those of argoverse/av2-api and its user guide (docs/data.md). Choices:
  - items: one per (sweep, camera) whose nearest image lies within `max_gap_ms` of the sweep
    (25 ms: av2's SynchronizationDB for the ring cameras at 20 fps); other sweeps are counted in
    `skipped`, as are pairs whose time has no ego pose (av2 looks poses up exactly, as here);
  - the scan: the release's sweep, both LiDARs merged and motion-compensated to the sweep time,
    in the egovehicle frame at that time (`scan_frame="ego"`) or moved into the upper LiDAR's
    frame (`"up_lidar"`: a sensor frame, as other rigs hand scans over);
  - the ground truth folds in av2's motion compensation (project_ego_to_img_motion_compensated):
    T_cam_scan = inv(ego_SE3_cam) inv(city_SE3_ego(t_cam)) city_SE3_ego(t_lidar) [ego_SE3_up];
  - the images are undistorted in the release (user guide); k1-k3 are not applied, as in av2.
"""

from __future__ import annotations

import dataclasses
import os
from collections import Counter
from pathlib import Path

import numpy as np

from drs_vpt_jax.data.io import need, read_image, require
from drs_vpt_jax.data.readers.base import Sequence
from drs_vpt_jax.data.sample import BadSample, ImageView, Scan

DATASET = "argoverse2"
RING_CAMERAS = ("ring_front_center", "ring_front_left", "ring_front_right", "ring_side_left",
                "ring_side_right", "ring_rear_left", "ring_rear_right")


def read_table(path: str, columns: tuple[str, ...] | None = None):
  """A release feather table (pandas) through av2; BadSample naming a missing or broken file."""
  try:
    return require("av2.utils.io", DATASET).read_feather(Path(need(path, DATASET)), columns)
  except (OSError, ValueError, KeyError) as e:  # pyarrow.ArrowInvalid is a ValueError
    raise BadSample(f"{DATASET}: cannot read {path}: {e}") from e


def city_poses(log_dir: str) -> dict[int, np.ndarray]:
  """{timestamp_ns: city_SE3_ego [4, 4]} of city_SE3_egovehicle.feather."""
  quat_to_mat = require("av2.geometry.geometry", DATASET).quat_to_mat
  table = read_table(os.path.join(log_dir, "city_SE3_egovehicle.feather"))
  T = np.tile(np.eye(4), (len(table), 1, 1))
  T[:, :3, :3] = quat_to_mat(table[["qw", "qx", "qy", "qz"]].to_numpy(np.float64))
  T[:, :3, 3] = table[["tx_m", "ty_m", "tz_m"]].to_numpy(np.float64)
  return dict(zip(table["timestamp_ns"].to_numpy(np.int64).tolist(), T))


def _stamps(folder: str, suffix: str) -> np.ndarray:
  """Sorted int64 timestamps of the `<t_ns><suffix>` files in folder (none if absent)."""
  if not os.path.isdir(folder):
    return np.zeros(0, np.int64)
  return np.sort(np.array([int(f[:-len(suffix)]) for f in os.listdir(folder)
                           if f.endswith(suffix) and f[:-len(suffix)].isdigit()], np.int64))


@dataclasses.dataclass(frozen=True)
class _Log:
  path: str
  name: str
  K: dict[str, np.ndarray]  # camera -> [3, 3]
  image_hw: dict[str, tuple[int, int]]
  T_up_ego: np.ndarray  # [4, 4] egovehicle -> up_lidar


class Argoverse2(Sequence):
  """Random-access source of `Sample`s, one per synchronised (sweep, camera) pair.

  root: a split folder of the release. logs: log ids (default every log folder in root).
  cameras: any of RING_CAMERAS (and the stereo cameras). scan_frame: "ego" or "up_lidar".
  motion_compensate: False takes the image as taken at the sweep time (drops the city poses).
  """

  dataset = DATASET

  def __init__(self, root: str, logs: tuple[str, ...] | None = None, *,
               cameras: tuple[str, ...] = ("ring_front_center",), max_gap_ms: float = 25.0,
               scan_frame: str = "ego", motion_compensate: bool = True):
    if scan_frame not in ("ego", "up_lidar"):
      raise ValueError(f"{DATASET}: scan_frame must be 'ego' or 'up_lidar', got {scan_frame!r}")
    if not os.path.isdir(root):
      raise BadSample(f"{DATASET}: no split folder {root}")
    self.root, self.scan_frame = root, scan_frame
    self.skipped: Counter[str] = Counter()
    self._logs: list[_Log] = []
    # log, t_lidar, camera, t_cam, T_cam_scan, T_city_cam (None without the city poses)
    self._items: list[tuple[int, int, str, int, np.ndarray, np.ndarray | None]] = []
    for name in sorted(logs or (d for d in os.listdir(root)
                                if os.path.isdir(os.path.join(root, d, "sensors")))):
      self._add_log(os.path.join(root, name), name, cameras, int(max_gap_ms * 1e6),
                    motion_compensate)
    if not self._items:
      raise BadSample(f"{DATASET}: no synchronised (sweep, image) pair in {root} for "
                      f"{list(cameras)} (skipped: {dict(self.skipped)})")

  def _add_log(self, log_dir: str, name: str, cameras, max_gap_ns: int, compensate: bool):
    PinholeCamera = require("av2.geometry.camera.pinhole_camera", DATASET).PinholeCamera
    need(os.path.join(log_dir, "calibration", "egovehicle_SE3_sensor.feather"), DATASET)
    intrinsics = read_table(os.path.join(log_dir, "calibration", "intrinsics.feather"))
    known = set(intrinsics["sensor_name"])
    if missing := [c for c in cameras if c not in known]:
      raise BadSample(f"{DATASET}: camera(s) {missing} not in {log_dir}/calibration/"
                      f"intrinsics.feather (it has {sorted(known)})")
    models = {c: PinholeCamera.from_feather(Path(log_dir), c) for c in cameras}
    ego_SE3 = require("av2.utils.io", DATASET).read_ego_SE3_sensor(Path(log_dir))
    if "up_lidar" not in ego_SE3:
      raise BadSample(f"{DATASET}: no up_lidar in "
                      f"{log_dir}/calibration/egovehicle_SE3_sensor.feather")
    log = _Log(log_dir, name, {c: m.intrinsics.K for c, m in models.items()},
               {c: (m.intrinsics.height_px, m.intrinsics.width_px) for c, m in models.items()},
               np.linalg.inv(ego_SE3["up_lidar"].transform_matrix))
    poses = city_poses(log_dir) if compensate else {}
    T_ego_scan = np.linalg.inv(log.T_up_ego) if self.scan_frame == "up_lidar" else np.eye(4)
    lidar = _stamps(os.path.join(log_dir, "sensors", "lidar"), ".feather")
    if len(lidar) == 0:
      self.skipped[f"{name}: no sweeps"] += 1
    for cam, model in models.items():
      images = _stamps(os.path.join(log_dir, "sensors", "cameras", cam), ".jpg")
      T_cam_ego = np.linalg.inv(model.ego_SE3_cam.transform_matrix)
      for t_lidar in lidar.tolist():
        if len(images) == 0 or np.abs(images - t_lidar).min() > max_gap_ns:
          self.skipped[f"no {cam} image within {max_gap_ns / 1e6:g} ms"] += 1
          continue
        t_cam = int(images[np.abs(images - t_lidar).argmin()])
        if compensate and (t_cam not in poses or t_lidar not in poses):
          self.skipped["no ego pose at the sweep or image time"] += 1
          continue
        motion = np.linalg.inv(poses[t_cam]) @ poses[t_lidar] if compensate else np.eye(4)
        world = poses[t_cam] @ np.linalg.inv(T_cam_ego) if compensate else None
        self._items.append((len(self._logs), t_lidar, cam, t_cam,
                            T_cam_ego @ motion @ T_ego_scan, world))
    self._logs.append(log)

  def __len__(self) -> int:
    return len(self._items)

  def group(self, i: int) -> str:
    """Item i's group, "<log>/<camera>" (multi-view samples stay in one)."""
    return f"{self._logs[self._items[i][0]].name}/{self._items[i][2]}"

  def world_pose(self, i: int) -> np.ndarray:
    """T_city_cam [4, 4] of item i at its image time."""
    if self._items[i][5] is None:
      raise ValueError(f"{DATASET}: camera poses need motion_compensate=True (the city poses)")
    return self._items[i][5]

  def image_view(self, i: int) -> ImageView:
    log_index, _, cam, t_cam, _, _ = self._items[i]
    log = self._logs[log_index]
    path = os.path.join(log.path, "sensors", "cameras", cam, f"{t_cam}.jpg")
    image = read_image(path, DATASET)
    if image.shape[:2] != log.image_hw[cam]:
      raise BadSample(f"{DATASET}: image {path} is {image.shape[:2]}, intrinsics.feather says "
                      f"{log.image_hw[cam]}")
    return ImageView(image, log.K[cam], f"{cam}/{t_cam}")

  def scan(self, i: int) -> Scan:
    """The sweep in `scan_frame`, T_cam_scan motion-compensated, intensity 0-255."""
    log_index, t_lidar, cam, _, T_cam_scan, _ = self._items[i]
    log = self._logs[log_index]
    path = os.path.join(log.path, "sensors", "lidar", f"{t_lidar}.feather")
    table = read_table(path, ("x", "y", "z", "intensity"))
    points = table[["x", "y", "z"]].to_numpy(np.float64)
    if len(points) == 0:
      raise BadSample(f"{DATASET}: sweep {path} holds no points")
    if self.scan_frame == "up_lidar":
      points = points @ log.T_up_ego[:3, :3].T + log.T_up_ego[:3, 3]
    return Scan(points.astype(np.float32), T_cam_scan, log.K[cam], log.image_hw[cam], log.name,
                f"{log.name}/{t_lidar}", table["intensity"].to_numpy(np.float32))
