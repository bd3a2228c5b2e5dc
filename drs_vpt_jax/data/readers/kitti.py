"""KITTI camera-LiDAR pairs, in the odometry layout (the wide-baseline benchmark), the object
layout (the shared real frames) and the raw release's drives (what a calibration runs on).

Odometry: ROOT/sequences/NN/{image_2,image_3,velodyne}/NNNNNN.{png,bin}, ROOT/sequences/NN/
calib.txt with P0..P3 (3x4) and Tr (3x4: Velodyne -> rectified cam0), ROOT/poses/NN.txt (one
3x4 cam0-to-world per line, only for training sequences). Every frame gives one pair per camera
(P2 with image_2, P3 with image_3), as the benchmark uses both (eval_protocols.md 2.1).
Object: ROOT/training/{image_2,velodyne,calib}/NNNNNN.*, calib with P0..P3, R0_rect (3x3),
Tr_velo_to_cam (3x4); the pair is P2 with image_2.
Raw: DATE/calib_cam_to_cam.txt (P_rect_0c 3x4, R_rect_00 3x3), DATE/calib_velo_to_cam.txt (R 3x3,
T 3), DATE/DATE_drive_NNNN_sync/{image_0c,velodyne_points}/data/NNNNNNNNNN.{png,bin}: the
object layout's P2, R0_rect and Tr_velo_to_cam under other names, one calibration per day.

A rectified projection P_c = K_c [I | b_c] (K_c = P_c[:, :3]) says camera c sits at -b_c in the
rectified cam0 frame: T_camc_cam0 = [I | b_c], b_c = K_c^-1 P_c[:, 3]. So
  odometry: T_cam_scan = T_camc_cam0 @ Tr;  object and raw: T_cam_scan = T_camc_cam0 @ R0_rect @
  Tr_velo_to_cam.
The scan is the full 360-degree sweep in the Velodyne frame (no frustum or range crop).
"""

from __future__ import annotations

import os

import numpy as np

from drs_vpt_jax.data.io import read_bin_scan, read_image, read_image_hw, read_key_values
from drs_vpt_jax.data.readers.base import Sequence
from drs_vpt_jax.data.readers.memo import Memo
from drs_vpt_jax.data.sample import BadSample, ImageView, Sample, Scan, make_sample

DATASET = "kitti"


def rectified_camera(P: np.ndarray, name: str = "P") -> tuple[np.ndarray, np.ndarray]:
  """(K [3, 3], T_camc_cam0 [4, 4]) of a rectified 3x4 projection matrix (`name` in errors)."""
  K = P[:, :3]
  if not (np.all(np.isfinite(P)) and K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1):
    raise BadSample(f"{DATASET}: {name}: a projection matrix needs a finite K with fx, fy > 0 "
                    f"and K[2, 2] = 1, got fx = {K[0, 0]:g}, fy = {K[1, 1]:g}, "
                    f"K[2, 2] = {K[2, 2]:g}")
  T = np.eye(4)
  T[:3, 3] = np.linalg.solve(K, P[:, 3])
  return K, T


def _homogeneous(m: np.ndarray) -> np.ndarray:
  T = np.eye(4)
  T[:m.shape[0], :m.shape[1]] = m
  return T


def _calib(path: str, keys: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
  """The matrices `keys` (name -> shape) of a calib file, or BadSample naming the missing one."""
  values = read_key_values(path, DATASET, text_keys=("calib_time",))
  out = {}
  for key, shape in keys.items():
    if key not in values or values[key].size != shape[0] * shape[1]:
      raise BadSample(f"{DATASET}: {path} lacks a {shape[0]}x{shape[1]} {key}")
    out[key] = values[key].reshape(shape)
  return out


def _object_calibration(P: np.ndarray, R0_rect: np.ndarray, Tr_velo_to_cam: np.ndarray,
                        name: str = "P") -> tuple[np.ndarray, np.ndarray]:
  """(K, T_cam_scan) of camera P from the object (and raw) layout's three matrices."""
  K, T_camc_cam0 = rectified_camera(P, name)
  return K, T_camc_cam0 @ _homogeneous(R0_rect) @ _homogeneous(Tr_velo_to_cam)


def read_calibration(path: str, camera: int = 2) -> tuple[np.ndarray, np.ndarray]:
  """(K [3, 3], T_cam_scan [4, 4]) of camera `camera` from a calib file of either layout
  (object: P0..P3, R0_rect, Tr_velo_to_cam; odometry: P0..P3, Tr)."""
  values = read_key_values(path, DATASET)
  if "Tr_velo_to_cam" in values:
    c = _calib(path, {f"P{camera}": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)})
    return _object_calibration(c[f"P{camera}"], c["R0_rect"], c["Tr_velo_to_cam"],
                               f"{path} P{camera}")
  c = _calib(path, {f"P{camera}": (3, 4), "Tr": (3, 4)})
  K, T_camc_cam0 = rectified_camera(c[f"P{camera}"], f"{path} P{camera}")
  return K, T_camc_cam0 @ _homogeneous(c["Tr"])


def _pair(image_path: str, scan_path: str, K: np.ndarray, T_cam_scan: np.ndarray,
          scene: str, frame: str) -> Sample:
  points, intensity = read_bin_scan(scan_path, DATASET)
  return make_sample(images=read_image(image_path, DATASET)[None], intrinsics=K[None],
                     T_cam0_cami=np.eye(4)[None], points=points,
                     T_cam0_scan=T_cam_scan, is_metric=True,
                     dataset=DATASET, scene=scene, frames=(frame,), scan_id=f"{scene}/{frame[-6:]}",
                     intensity=intensity)


class KittiOdometry(Memo, Sequence):
  """Random-access source of (frame, camera) pairs of the listed sequences."""

  dataset = DATASET

  def __init__(self, root: str, sequences: tuple[str, ...] = ("09", "10"),
               cameras: tuple[int, ...] = (2, 3)):
    self.root = root
    self.index: list[tuple[str, str, int]] = []
    self.calib: dict[str, dict[str, np.ndarray]] = {}
    for seq in sequences:
      base = os.path.join(root, "sequences", seq)
      keys = {f"P{c}": (3, 4) for c in cameras} | {"Tr": (3, 4)}
      self.calib[seq] = _calib(os.path.join(base, "calib.txt"), keys)
      velodyne = os.path.join(base, "velodyne")
      if not os.path.isdir(velodyne):
        raise BadSample(f"{DATASET}: missing folder {velodyne}")
      frames = sorted(f[:-4] for f in os.listdir(velodyne) if f.endswith(".bin"))
      self.index += [(seq, f, c) for f in frames for c in cameras]

  def __len__(self) -> int:
    return len(self.index)

  def _image_path(self, i: int) -> str:
    seq, frame, cam = self.index[i]
    return os.path.join(self.root, "sequences", seq, f"image_{cam}", frame + ".png")

  def image_view(self, i: int) -> ImageView:
    seq, frame, cam = self.index[i]
    K = rectified_camera(self.calib[seq][f"P{cam}"])[0]
    return ImageView(read_image(self._image_path(i), DATASET), K, f"image_{cam}/{frame}")

  def scan(self, i: int) -> Scan:
    """The Velodyne sweep; the image size from the PNG's header."""
    seq, frame, cam = self.index[i]
    calib = self.calib[seq]
    K, T_camc_cam0 = rectified_camera(calib[f"P{cam}"])
    points, intensity = read_bin_scan(
        os.path.join(self.root, "sequences", seq, "velodyne", frame + ".bin"), DATASET)
    return Scan(points, T_camc_cam0 @ _homogeneous(calib["Tr"]), K,
                read_image_hw(self._image_path(i), DATASET), seq, f"{seq}/{frame}", intensity)

  def group(self, i: int) -> str:
    """Item i's group, "<sequence>/image_<camera>" (multi-view samples stay in one)."""
    return f"{self.index[i][0]}/image_{self.index[i][2]}"

  def world_pose(self, i: int) -> np.ndarray:
    """T_world_cam [4, 4] of item i's camera (poses/NN.txt give camera 0's)."""
    seq, frame, cam = self.index[i]
    poses = self.poses(seq)
    if int(frame) >= len(poses):
      raise BadSample(f"{DATASET}: poses/{seq}.txt has {len(poses)} poses, no frame {frame}")
    return poses[int(frame)] @ np.linalg.inv(rectified_camera(self.calib[seq][f"P{cam}"])[1])

  def poses(self, seq: str) -> np.ndarray:
    """[F, 4, 4] cam0-to-world poses of a sequence (poses/NN.txt)."""
    return self.memo(("poses", seq), lambda: self._read_poses(seq))

  def _read_poses(self, seq: str) -> np.ndarray:
    path = os.path.join(self.root, "poses", f"{seq}.txt")
    if not os.path.isfile(path):
      raise BadSample(f"{DATASET}: missing file {path}")
    rows = np.loadtxt(path, dtype=np.float64).reshape(-1, 3, 4)
    return np.concatenate([rows, np.broadcast_to([[[0.0, 0.0, 0.0, 1.0]]], (len(rows), 1, 4))], 1)


class KittiObject:
  """Random-access source of the object layout's (image_2, velodyne) pairs."""

  def __init__(self, root: str, split: str = "training"):
    self.base = os.path.join(root, split)
    velodyne = os.path.join(self.base, "velodyne")
    if not os.path.isdir(velodyne):
      raise BadSample(f"{DATASET}: missing folder {velodyne}")
    self.frames = sorted(f[:-4] for f in os.listdir(velodyne) if f.endswith(".bin"))

  def __len__(self) -> int:
    return len(self.frames)

  def __getitem__(self, i: int) -> Sample:
    frame = self.frames[i]
    K, T_cam_scan = read_calibration(os.path.join(self.base, "calib", frame + ".txt"), 2)
    return _pair(os.path.join(self.base, "image_2", frame + ".png"),
                 os.path.join(self.base, "velodyne", frame + ".bin"), K, T_cam_scan,
                 "object", f"image_2/{frame}")


class KittiRaw:
  """Random-access source of a raw-release day's (image_0<camera>, velodyne_points) pairs.

  root: the day's folder (holding calib_cam_to_cam.txt and calib_velo_to_cam.txt); drives:
  its `*_drive_*_sync` folders to read (default all). The pairs of one drive share the day's
  calibration: a rig's frames for `register --mode classical --source kitti_raw`.
  """

  def __init__(self, root: str, drives: tuple[str, ...] | None = None, camera: int = 2):
    self.root, self.camera = root, camera
    cam = _calib(os.path.join(root, "calib_cam_to_cam.txt"),
                    {f"P_rect_0{camera}": (3, 4), "R_rect_00": (3, 3)})
    velo = _calib(os.path.join(root, "calib_velo_to_cam.txt"), {"R": (3, 3), "T": (3, 1)})
    self.K, self.T_cam_scan = _object_calibration(cam[f"P_rect_0{camera}"], cam["R_rect_00"],
                                                  np.hstack([velo["R"], velo["T"]]))
    found = sorted(d for d in os.listdir(root) if "_drive_" in d and
                   os.path.isdir(os.path.join(root, d)))
    drives = (tuple(found) if drives is None else (drives,) if isinstance(drives, str)
              else tuple(drives))  # one name (e.g. --option drives=NAME) or several
    if not drives or set(drives) - set(found):
      raise BadSample(f"{DATASET}: no drive folder {sorted(set(drives) - set(found)) or ''} "
                      f"under {root} (found {found})")
    self.index = []
    for drive in drives:
      velodyne = os.path.join(root, drive, "velodyne_points", "data")
      if not os.path.isdir(velodyne):
        raise BadSample(f"{DATASET}: missing folder {velodyne}")
      self.index += [(drive, f[:-4]) for f in sorted(os.listdir(velodyne)) if f.endswith(".bin")]

  def __len__(self) -> int:
    return len(self.index)

  def __getitem__(self, i: int) -> Sample:
    drive, frame = self.index[i]
    base = os.path.join(self.root, drive)
    return _pair(os.path.join(base, f"image_0{self.camera}", "data", frame + ".png"),
                 os.path.join(base, "velodyne_points", "data", frame + ".bin"), self.K,
                 self.T_cam_scan, drive, f"image_0{self.camera}/{frame}")

  def group(self, i: int) -> str:
    """Item i's drive (its frames share one calibration)."""
    return self.index[i][0]

