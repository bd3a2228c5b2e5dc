"""Oxford Spires: fisheye camera images against the LiDAR sweep or a crop of the TLS map.

    ROOT/sequences/<seq>/raw/cam{0,1,2}/<sec>.<nsec>.jpg      fisheye (OPENCV_FISHEYE), 1440 x 1080
                        processed/vilens-slam/undist-clouds/cloud_<sec>_<nsec>.pcd
                                                 motion-undistorted sweeps, base frame, at cam0 times
                        processed/trajectory/gt-tum.txt   t x y z qx qy qz qw: base -> TLS map
    ROOT/ground_truth_map/<site>/merged-cloud-1cm.pcd (or -5cm)   the TLS map
    sensor.yaml (the dataset repository's configs/sensor.yaml): per camera label, topic,
        T_cam_lidar_t_xyz_q_xyzw, intrinsics [fx fy cx cy], extra_params [k1..k4], image size;
        T_base_lidar_t_xyz_q_xyzw

Layout and conventions from ori-drs/oxford_spires_dataset (oxspires_tools/dataset.py,
sensor.py, trajectory/file_interfaces/tum.py) and its Hugging Face calibration README
(docs/data.md). Clouds are read through open3d, images undistorted with OpenCV's fisheye
model. Choices:
  - `mode="sweep"`: one item per undistorted cloud and camera whose image lies within
    `max_gap_ms` (the release stamps them equal); T_cam_scan = T_cam_lidar [inv(T_base_lidar)
    for `cloud_frame="base"`, the released clouds' frame];
  - `mode="map"`: one item per `stride`-th camera image with a gt-tum pose within `max_gap_ms`
    (25 ms: sensor.yaml's max_time_diff_camera_and_pose); the scan is the TLS map (voxel
    centroids at `map_voxel`, cached) within `crop_radius` of the camera, in the map frame;
    T_cam_scan = T_cam_lidar inv(T_base_lidar) inv(T_map_base(t)) (the paper's sparse-scan
    localization);
  - images are undistorted to a pinhole camera of the same size whose K is OpenCV's
    estimateNewCameraMatrixForUndistortRectify at `balance` (0: no black border); a fisheye
    image is never handed over as a pinhole one.
Skipped items are counted in `skipped`.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections import Counter

import numpy as np
from scipy.spatial import cKDTree

from drs_vpt_jax.data.depth_maps import DEFAULT_CACHE_DIR, fuse_cached
from drs_vpt_jax.data.io import need, read_image, read_scan, require
from drs_vpt_jax.data.readers.memo import Memo
from drs_vpt_jax.data.readers.base import Sequence
from drs_vpt_jax.data.sample import BadSample, ImageView, Scan
from drs_vpt_jax.data.transforms import in_view, interpolate_pose, nearest, quat_to_matrix
from drs_vpt_jax.data.readers.undistort import Undistortion, undistortion

DATASET = "oxford_spires"
CAMERAS = {"cam0": "cam_front", "cam1": "cam_left", "cam2": "cam_right"}
_STAMP = re.compile(r"^(\d+)\.(\d{9})\.jpg$")
_CLOUD = re.compile(r"^cloud_(\d+)_(\d{9})\.pcd$")


def _T(t_xyz_q_xyzw) -> np.ndarray:
  """[4, 4] of a sensor.yaml 7-vector (tx ty tz qx qy qz qw)."""
  v = np.asarray(t_xyz_q_xyzw, np.float64)
  if v.shape != (7,) or not np.all(np.isfinite(v)):
    raise ValueError(f"expected 7 finite numbers (t xyz, q xyzw), got {t_xyz_q_xyzw}")
  T = np.eye(4)
  T[:3, :3], T[:3, 3] = quat_to_matrix(v[3:]), v[:3]
  return T


@dataclasses.dataclass(frozen=True)
class Camera:
  K: np.ndarray  # [3, 3] fisheye
  D: np.ndarray  # [4] k1..k4
  hw: tuple[int, int]
  T_cam_lidar: np.ndarray  # [4, 4]


def read_sensor_yaml(path: str) -> tuple[dict[str, Camera], np.ndarray]:
  """({cam0/cam1/cam2: Camera}, T_base_lidar) of a sensor.yaml."""
  yaml = require("yaml", DATASET)
  try:
    with open(need(path, DATASET)) as f:
      sensor = yaml.safe_load(f)["sensor"]
    by_label = {c["label"]: c for c in sensor["cameras"]}
    if sensor.get("camera_model", "OPENCV_FISHEYE") != "OPENCV_FISHEYE":
      raise ValueError(f"camera_model {sensor['camera_model']!r}, expected OPENCV_FISHEYE")
    cameras = {}
    for name, label in CAMERAS.items():
      if label in by_label:
        c = by_label[label]
        fx, fy, cx, cy = c["intrinsics"]
        cameras[name] = Camera(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64),
                               np.asarray(c["extra_params"], np.float64).reshape(4),
                               (int(c["image_height"]), int(c["image_width"])),
                               _T(c["T_cam_lidar_t_xyz_q_xyzw"]))
    return cameras, _T(sensor["T_base_lidar_t_xyz_q_xyzw"])
  except (KeyError, TypeError, ValueError, AttributeError) as e:
    raise BadSample(f"{DATASET}: cannot read the calibration {path}: {e!r}") from e


def read_tum(path: str) -> tuple[np.ndarray, np.ndarray]:
  """(stamps int64 ns [N], T_map_base [N, 4, 4]) of a TUM file ('#' lines are comments)."""
  stamps, poses = [], []
  for n, line in enumerate(open(need(path, DATASET)), 1):
    if not line.strip() or line.lstrip().startswith("#"):
      continue
    fields = line.split()
    try:
      sec, _, frac = fields[0].partition(".")
      stamps.append(int(sec) * 10**9 + int((frac + "000000000")[:9]))
      v = np.array(fields[1:8], np.float64)
      poses.append(_T(v))
    except (ValueError, IndexError) as e:
      raise BadSample(f"{DATASET}: {path} line {n}: expected 't x y z qx qy qz qw': {e}") from e
  if not stamps:
    raise BadSample(f"{DATASET}: {path} holds no poses")
  order = np.argsort(stamps)
  return np.asarray(stamps, np.int64)[order], np.stack(poses)[order]


def _pose_at(stamps: np.ndarray, poses: np.ndarray, j: int, t: int) -> np.ndarray:
  """The pose at time t, interpolated between its neighbours (pose j, the nearest, at the ends
  of the trajectory)."""
  try:
    return interpolate_pose(stamps, poses, t)
  except ValueError:
    return poses[j]


def _site(seq: str) -> str:
  """The map folder of a sequence: its name without the date and the number."""
  return re.sub(r"^\d{4}-\d{2}-\d{2}-|-\d+$", "", seq)


def _coarsest(names: list[str], voxel: float) -> str:
  """The coarsest merged-cloud-<N>cm.pcd no coarser than `voxel` (else the finest)."""
  size = lambda n: float(m.group(1)) / 100 if (m := re.search(r"-(\d+(?:\.\d+)?)cm", n)) else 0.0
  fitting = [n for n in names if size(n) <= voxel + 1e-9]
  return max(fitting, key=size) if fitting else min(names, key=size)


class OxfordSpires(Memo, Sequence):
  """Random-access source of `Sample`s (module docstring).

  root: the dataset folder (sequences/, ground_truth_map/). calibration: a sensor.yaml.
  sequences: names under root/sequences (default all). cameras: of "cam0", "cam1", "cam2".
  """

  dataset = DATASET

  def __init__(self, root: str, calibration: str, sequences: tuple[str, ...] | None = None, *,
               cameras: tuple[str, ...] = ("cam0",), mode: str = "sweep",
               cloud_frame: str = "base", max_gap_ms: float = 25.0, stride: int = 10,
               frustum_margin: float | None = None, map_voxel: float = 0.05,
               crop_radius: float = 40.0, balance: float = 0.0, cache_dir: str | None = None):
    if mode not in ("sweep", "map") or cloud_frame not in ("base", "lidar"):
      raise ValueError(f"{DATASET}: mode must be 'sweep' or 'map' and cloud_frame 'base' or "
                       f"'lidar', got {mode!r}, {cloud_frame!r}")
    calib, T_base_lidar = read_sensor_yaml(calibration)
    if missing := [c for c in cameras if c not in calib]:
      raise BadSample(f"{DATASET}: camera(s) {missing} not in {calibration} (it has "
                      f"{sorted(calib)}: cam0 front, cam1 left, cam2 right)")
    self.root, self.mode, self.balance = root, mode, balance
    self.max_gap_ns = int(max_gap_ms * 1e6)
    self.map_voxel, self.crop_radius, self.frustum_margin = map_voxel, crop_radius, frustum_margin
    self.cache_dir = os.path.expanduser(cache_dir or DEFAULT_CACHE_DIR)
    self.cameras = {c: calib[c] for c in cameras}
    self.T_cam_base = {c: cam.T_cam_lidar @ np.linalg.inv(T_base_lidar)
                       for c, cam in self.cameras.items()}
    self.T_cam_cloud = {c: self.T_cam_base[c] if cloud_frame == "base" else cam.T_cam_lidar
                        for c, cam in self.cameras.items()}
    self.skipped: Counter[str] = Counter()
    self._items: list[tuple[str, str, int, int]] = []  # sequence, camera, image ns, cloud ns
    self._T_map_base: dict[tuple[str, int], np.ndarray] = {}
    seq_root = os.path.join(root, "sequences")
    if not os.path.isdir(seq_root):
      raise BadSample(f"{DATASET}: no folder {seq_root}")
    for seq in sorted(sequences or (d for d in os.listdir(seq_root)
                                    if os.path.isdir(os.path.join(seq_root, d, "raw")))):
      self._add_sequence(seq, max(1, stride))
    if not self._items:
      raise BadSample(f"{DATASET}: no {mode} item in {seq_root} for {list(cameras)} "
                      f"(skipped: {dict(self.skipped)})")

  def _folder(self, seq: str, *parts: str) -> str:
    return os.path.join(self.root, "sequences", seq, *parts)

  def _images(self, seq: str, cam: str) -> np.ndarray:
    folder = self._folder(seq, "raw", cam)
    if not os.path.isdir(folder):
      raise BadSample(f"{DATASET}: no image folder {folder}")
    names = [m.groups() for m in map(_STAMP.match, os.listdir(folder)) if m]
    return np.sort(np.array([int(s) * 10**9 + int(ns) for s, ns in names], np.int64))

  def _clouds(self, seq: str) -> np.ndarray:
    """Sorted int64 stamps of the sequence's undistorted clouds."""
    folder = self._folder(seq, "processed", "vilens-slam", "undist-clouds")
    names = [m.groups() for m in map(_CLOUD.match, os.listdir(folder)) if m
             ] if os.path.isdir(folder) else []
    if not names:
      self.skipped[f"{seq}: no undistorted clouds in {folder}"] += 1
    return np.sort(np.array([int(s) * 10**9 + int(ns) for s, ns in names], np.int64))

  def _add_sequence(self, seq: str, stride: int):
    """Sweep mode: each cloud's nearest image; map mode: each stride-th image's nearest pose."""
    if self.mode == "map":
      stamps, poses = read_tum(self._folder(seq, "processed", "trajectory", "gt-tum.txt"))
    else:
      stamps = self._clouds(seq)
    for cam in self.cameras:
      images = self._images(seq, cam)
      queries, pool = (images[::stride], stamps) if self.mode == "map" else (stamps, images)
      what = "gt-tum pose" if self.mode == "map" else f"{cam} image"
      for t in queries.tolist():
        j = nearest(pool, t) if len(pool) else None
        if j is None or abs(int(pool[j]) - t) > self.max_gap_ns:
          self.skipped[f"no {what} within {self.max_gap_ns / 1e6:g} ms"] += 1
        elif self.mode == "map":
          self._T_map_base[seq, t] = _pose_at(pool, poses, j, t)
          self._items.append((seq, cam, t, t))
        else:
          self._items.append((seq, cam, int(pool[j]), t))

  def __len__(self) -> int:
    return len(self._items)

  def group(self, i: int) -> str:
    """Item i's group, "<sequence>/<camera>" (multi-view samples stay in one)."""
    return f"{self._items[i][0]}/{self._items[i][1]}"

  def _trajectory(self, seq: str) -> tuple[np.ndarray, np.ndarray]:
    path = self._folder(seq, "processed", "trajectory", "gt-tum.txt")
    return self.memo(("trajectory", seq), lambda: read_tum(path))

  def world_pose(self, i: int) -> np.ndarray:
    """T_map_cam [4, 4] of item i: the gt-tum pose at its image (within max_gap_ms)."""
    seq, cam, t_image, t_other = self._items[i]
    if self.mode == "map":
      T_map_base = self._T_map_base[seq, t_other]
    else:
      stamps, poses = self._trajectory(seq)
      j = nearest(stamps, t_image)
      if abs(int(stamps[j]) - t_image) > self.max_gap_ns:
        raise BadSample(f"{DATASET}: no gt-tum pose of {seq} within {self.max_gap_ns / 1e6:g} "
                        f"ms of {t_image}")
      T_map_base = _pose_at(stamps, poses, j, t_image)
    return T_map_base @ np.linalg.inv(self.T_cam_base[cam])

  def _undistortion(self, cam: str) -> Undistortion:
    c = self.cameras[cam]
    return self.memo(("undistortion", cam),
                     lambda: undistortion("OPENCV_FISHEYE", c.K, c.D, c.hw, self.balance))

  def image(self, seq: str, cam: str, t: int) -> tuple[np.ndarray, np.ndarray]:
    """(pinhole image [H, W, 3] uint8, its K [3, 3]) of a fisheye frame."""
    path = self._folder(seq, "raw", cam, f"{t // 10**9}.{t % 10**9:09d}.jpg")
    fisheye = read_image(path, DATASET)
    if fisheye.shape[:2] != self.cameras[cam].hw:
      raise BadSample(f"{DATASET}: {path} is {fisheye.shape[:2]}, the calibration says "
                      f"{self.cameras[cam].hw}")
    pinhole = self._undistortion(cam)
    return pinhole(fisheye), pinhole.K

  def map_points(self, seq: str) -> np.ndarray:
    """float32 [K, 3] TLS map of the sequence's site at `map_voxel` (cached on disk)."""
    site = _site(seq)
    return self.memo(("map", site), lambda: self._load_map(site))

  def _map_crop(self, seq: str, centre: np.ndarray) -> np.ndarray:
    """The map points within crop_radius of centre (a k-d tree built once per site)."""
    points = self.map_points(seq)
    tree = self.memo(("tree", _site(seq)), lambda: cKDTree(points))
    return points[np.sort(tree.query_ball_point(centre, self.crop_radius))]

  def _load_map(self, site: str) -> np.ndarray:
    folder = os.path.join(self.root, "ground_truth_map", site)
    found = sorted(f for f in os.listdir(folder) if re.fullmatch(r"merged-cloud-.*\.pcd", f)
                   ) if os.path.isdir(folder) else []
    if not found:
      raise BadSample(f"{DATASET}: no merged-cloud-*.pcd in {folder}")
    path = os.path.join(folder, _coarsest(found, self.map_voxel))
    cache = os.path.join(self.cache_dir, f"spires-{site}-{os.path.getsize(path)}-"
                                         f"{self.map_voxel:g}.npy")
    return fuse_cached(lambda: [read_scan(path, DATASET)[0]], self.map_voxel, cache)

  def image_view(self, i: int) -> ImageView:
    seq, cam, t_image, _ = self._items[i]
    return ImageView(*self.image(seq, cam, t_image), f"{cam}/{t_image}")

  def scan(self, i: int) -> Scan:
    """The undistorted cloud nearest the image (the cloud's frame) or, in map mode, the TLS
    map's crop around the camera (the map frame)."""
    seq, cam, t_image, t_other = self._items[i]
    K, hw = self._undistortion(cam).K, self.cameras[cam].hw  # the pinhole keeps the size
    if self.mode == "sweep":
      path = self._folder(seq, "processed", "vilens-slam", "undist-clouds",
                          f"cloud_{t_other // 10**9}_{t_other % 10**9:09d}.pcd")
      points, T, scan_id = read_scan(path, DATASET)[0], self.T_cam_cloud[cam], f"{seq}/{t_other}"
      if self.frustum_margin is not None:
        points = points[in_view(points, T, K, hw, self.frustum_margin)]
        if len(points) == 0:
          raise BadSample(f"{DATASET}: no point of {path} in the {cam} frustum")
    else:
      T = self.T_cam_base[cam] @ np.linalg.inv(self._T_map_base[seq, t_other])
      centre = np.linalg.inv(T)[:3, 3]
      points = self._map_crop(seq, centre)
      if len(points) == 0:
        raise BadSample(f"{DATASET}: no map point within {self.crop_radius} m of {seq} "
                        f"{cam} at {t_image}")
      scan_id = f"{seq}/map"
    return Scan(points, T, K, hw, seq, scan_id)
