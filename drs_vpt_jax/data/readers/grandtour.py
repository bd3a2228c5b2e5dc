"""GrandTour (ANYmal + Boxi), its ROS-independent release: a camera image and the LiDAR scan
nearest in time, the scan in the LiDAR's frame.

    ROOT/<mission>/data/                  zarr (v2) root group, one group per topic alias:
        <lidar>/  points [N, P, 3] float32 zero-padded, valid [N, 1] (real points per scan),
                  timestamp [N] (s); attrs frame_id
        <camera>/ timestamp [M]; attrs frame_id and the camera_info (K, D, width, height,
                  distortion_model), at the top level or under "camera_info"
        tf/       attrs["tf"][frame] = {base_frame_id, translation, rotation (x y z w)}; a
                  sensor group's own attrs["transform"] stands in where the table lacks it
                  (some releases have no tf group: their groups' transforms are against
                  box_base, which then stands for the base, T_frame_base)
        anymal_state_odometry/  timestamp, pose_pos [N, 3], pose_orien [N, 4] (x y z w)
    ROOT/<mission>/images/<camera>/<row:06d>.jpeg

The layout is that of leggedrobotics/grand_tour_box's dataset builder (dataset_builder/) and
leggedrobotics/grand_tour_dataset's examples (zarr_transforms.py, project_lidar_on_image.py),
read with the `zarr` package (docs/data.md). Conventions, as those two agree:
  - a tf entry of frame X is tf's lookupTransform(X, reference): it maps points in its
    base_frame_id ("base", or "box_base", itself given against "base") into X's frame:
    T_X_base = M_X, or M_X M_box_base;
  - an odometry pose maps the robot's base frame into the odometry frame (ROS Odometry),
    interpolated (linear, slerp) at the scan and image times;
  - T_cam_lidar = T_cam_base inv(T_odom_base(t_image)) T_odom_base(t_scan) inv(T_lidar_base)
    (`odometry=None`: the static part alone).
Choices: one item per (scan, camera) whose nearest image lies within `max_gap_ms` (50 ms: half
the cameras' 10 Hz period), others counted in `skipped`; a LiDAR is named by its release
aliases ("hesai": hesai_points_undistorted, hesai_undistorted or hesai, the first present);
images are undistorted to pinhole ones (data/readers/undistort.py; the HDR and Alphasense
cameras are equidistant fisheyes).
"""

from __future__ import annotations

import functools
import os
from collections import Counter

import numpy as np

from drs_vpt_jax.data.io import read_image, require
from drs_vpt_jax.data.readers.memo import Memo
from drs_vpt_jax.data.readers.base import Sequence
from drs_vpt_jax.data.sample import BadSample, ImageView, Scan
from drs_vpt_jax.data.transforms import interpolate_pose, nearest, quat_to_matrix
from drs_vpt_jax.data.readers.undistort import Undistortion, undistortion

DATASET = "grandtour"
LIDAR_ALIASES = ("{}_points_undistorted", "{}_undistorted", "{}")


def _T(translation: dict, rotation: dict) -> np.ndarray:
  T = np.eye(4)
  T[:3, :3] = quat_to_matrix([rotation[k] for k in "xyzw"])
  T[:3, 3] = [translation[k] for k in "xyz"]
  return T


def T_frame_base(tf: dict, frame: str) -> np.ndarray:
  """[4, 4] mapping points in the robot's base frame into `frame` (module docstring).

  A release without a tf table (only dlio_tf and cpt7_ie_*_tf at the mission root) gives each
  sensor group's transform against box_base and no box_base entry: box_base then stands for
  the base. That is exact for the static extrinsic (it cancels between camera and LiDAR) and,
  with odometry, applies the robot's motion between the scan and the image in the box frame
  instead (an error of that motion's rotation, under 50 ms of it, times box_base's offset)."""
  if frame == "base" or (frame == "box_base" and frame not in tf):
    return np.eye(4)
  if frame not in tf:
    raise BadSample(f"{DATASET}: frame {frame!r} is not in the tf table ({sorted(tf)})")
  entry = tf[frame]
  M = _T(entry["translation"], entry["rotation"])
  reference = entry.get("base_frame_id", "base")
  return M if reference == "base" else M @ T_frame_base(tf, reference)


def _with_own(tf: dict, group) -> dict:
  """The tf table, with the group's own `transform` attribute (the builder writes one per
  sensor group) for its frame when the table lacks it."""
  own, frame = group.attrs.get("transform"), group.attrs.get("frame_id")
  return tf if own is None or frame in tf else tf | {frame: dict(own)}


def _poses(pos: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
  """[N, 4, 4] of positions [N, 3] and quaternions [N, 4] (x y z w)."""
  from scipy.spatial.transform import Rotation  # noqa: PLC0415
  T = np.tile(np.eye(4), (len(pos), 1, 1))
  T[:, :3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
  T[:, :3, 3] = pos
  return T


class GrandTour(Memo, Sequence):
  """Random-access source of `Sample`s, one per synchronised (scan, camera) pair.

  root: the folder of mission folders. missions: their names (default all with data/).
  lidar: "hesai", "livox", "velodyne" or an exact group name. cameras: image group names
  ("hdr_front", "alphasense_front_center", "zed2i_left_images", ...).
  """

  dataset = DATASET

  def __init__(self, root: str, missions: tuple[str, ...] | None = None, *, lidar: str = "hesai",
               cameras: tuple[str, ...] = ("hdr_front",), max_gap_ms: float = 50.0,
               odometry: str | None = "anymal_state_odometry", balance: float = 0.0):
    if not os.path.isdir(root):
      raise BadSample(f"{DATASET}: no dataset folder {root}")
    self.root, self.balance, self.skipped = root, balance, Counter()
    # mission, lidar group, scan row, camera, image row, T_cam_lidar, T_odom_cam (or None)
    self._items: list[tuple[str, str, int, str, int, np.ndarray, np.ndarray | None]] = []
    self._cameras: dict[tuple[str, str], dict] = {}
    for mission in sorted(missions or (d for d in os.listdir(root)
                                       if os.path.isdir(os.path.join(root, d, "data")))):
      self._add_mission(mission, lidar, cameras, max_gap_ms / 1e3, odometry)
    if not self._items:
      raise BadSample(f"{DATASET}: no synchronised (scan, image) pair in {root} for {lidar} "
                      f"and {list(cameras)} (skipped: {dict(self.skipped)})")

  def _root(self, mission: str):
    return self.memo(("root", mission), lambda: self._open(mission))

  def _open(self, mission: str):
    path = os.path.join(self.root, mission, "data")
    try:
      return require("zarr", DATASET).open_group(path, mode="r")
    except (FileNotFoundError, ValueError, KeyError) as e:
      raise BadSample(f"{DATASET}: cannot open the zarr group {path}: {e!r}") from e

  def _group(self, mission: str, names: tuple[str, ...]):
    root = self._root(mission)
    for name in names:
      if name in root:
        return name, root[name]
    raise BadSample(f"{DATASET}: no group {' or '.join(names)} in {self.root}/{mission}/data "
                    f"(it has {sorted(root.group_keys())})")

  def _add_mission(self, mission: str, lidar: str, cameras, max_gap_s: float, odometry):
    root = self._root(mission)
    tf = dict(root["tf"].attrs.get("tf", {})) if "tf" in root else {}
    lidar_name, scans = self._group(mission, tuple(a.format(lidar) for a in LIDAR_ALIASES))
    t_scans = np.asarray(scans["timestamp"][:], np.float64)
    T_base_lidar = np.linalg.inv(T_frame_base(_with_own(tf, scans), scans.attrs["frame_id"]))
    pose = None
    if odometry is not None:
      odo = self._group(mission, (odometry,))[1]
      stamps = np.asarray(odo["timestamp"][:], np.float64)
      order = np.argsort(stamps, kind="stable")
      pose = functools.partial(interpolate_pose, stamps[order],
                               _poses(odo["pose_pos"][:], odo["pose_orien"][:])[order])
    for cam in cameras:
      group = self._group(mission, (cam,))[1]
      info = dict(group.attrs.get("camera_info", group.attrs))
      self._cameras[mission, cam] = info
      T_cam_base = T_frame_base(_with_own(tf, group),
                                group.attrs.get("frame_id", info.get("frame_id")))
      t_images = np.asarray(group["timestamp"][:], np.float64)
      rows = np.argsort(t_images, kind="stable")  # image rows by time
      for i, t in enumerate(t_scans.tolist()):
        j = int(rows[nearest(t_images[rows], t)]) if len(t_images) else -1
        if j < 0 or abs(t_images[j] - t) > max_gap_s:
          self.skipped[f"no {cam} image within {max_gap_s * 1e3:g} ms"] += 1
          continue
        try:
          odom_base = None if pose is None else pose(t_images[j])
          motion = np.eye(4) if pose is None else np.linalg.inv(odom_base) @ pose(t)
        except ValueError:
          self.skipped["scan or image outside the odometry"] += 1
          continue
        world = None if odom_base is None else odom_base @ np.linalg.inv(T_cam_base)
        self._items.append((mission, lidar_name, i, cam, j, T_cam_base @ motion @ T_base_lidar,
                            world))

  def __len__(self) -> int:
    return len(self._items)

  def group(self, i: int) -> str:
    """Item i's group, "<mission>/<camera>" (multi-view samples stay in one)."""
    return f"{self._items[i][0]}/{self._items[i][3]}"

  def world_pose(self, i: int) -> np.ndarray:
    """T_odom_cam [4, 4] of item i at its image time."""
    if self._items[i][6] is None:
      raise ValueError(f"{DATASET}: camera poses need the odometry (odometry=None was given)")
    return self._items[i][6]

  def _undistortion(self, mission: str, cam: str) -> Undistortion:
    return self.memo(("undistortion", mission, cam), lambda: self._camera_model(mission, cam))

  def _camera_model(self, mission: str, cam: str) -> Undistortion:
    info = self._cameras[mission, cam]
    try:
      return undistortion(info.get("distortion_model", "pinhole"),
                          np.asarray(info["K"], np.float64).reshape(3, 3), info.get("D", []),
                          (int(info["height"]), int(info["width"])), self.balance)
    except (KeyError, ValueError) as e:
      raise BadSample(f"{DATASET}: {mission}/{cam}: bad camera_info {e!r}") from e

  def image_view(self, i: int) -> ImageView:
    mission, _, _, cam, image_row, _, _ = self._items[i]
    path = os.path.join(self.root, mission, "images", cam, f"{image_row:06d}.jpeg")
    image = read_image(path, DATASET)
    pinhole, info = self._undistortion(mission, cam), self._cameras[mission, cam]
    if image.shape[:2] != (int(info["height"]), int(info["width"])):
      raise BadSample(f"{DATASET}: {path} is {image.shape[:2]}, its camera_info says "
                      f"{info['height']} x {info['width']}")
    return ImageView(pinhole(image), pinhole.K, f"{cam}/{image_row:06d}")

  def scan(self, i: int) -> Scan:
    """The LiDAR scan (its frame) of the zarr row; the image size from camera_info."""
    mission, lidar, row, cam, _, T_cam_lidar, _ = self._items[i]
    scans = self._root(mission)[lidar]
    valid = int(scans["valid"][row, 0])
    points = np.asarray(scans["points"][row, :valid], np.float32)
    if len(points) == 0:
      raise BadSample(f"{DATASET}: {mission}/{lidar} scan {row} holds no points")
    info = self._cameras[mission, cam]
    return Scan(points, T_cam_lidar, self._undistortion(mission, cam).K,
                (int(info["height"]), int(info["width"])), mission, f"{mission}/{lidar}/{row}")
