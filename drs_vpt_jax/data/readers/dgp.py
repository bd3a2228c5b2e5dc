"""TRI's DGP format (the format of DDAD): one camera image and the LiDAR sweep of each sample.

    SCENE/scene_<sha1>.json           samples (one per sweep): datum_keys, calibration_key; data:
                                      the datums (key, id.name = the sensor, datum.image or
                                      datum.point_cloud: filename, pose = the sensor in the world
                                      frame, image width and height, point_format)
    SCENE/calibration/<key>.json      names[i], intrinsics[i] (fx, fy, cx, cy, skew),
                                      extrinsics[i] (the sensor in the vehicle frame: rotation
                                      qw qx qy qz, translation x y z)
    SCENE/point_cloud/<lidar>/<t>.npz "data": float64 [N, C] in the LiDAR's frame, columns as
                                      the datum's point_format (X, Y, Z, INTENSITY)
    SCENE/rgb/<camera>/<t>.jpg

`root` is one scene folder (holding its scene_*.json) or a folder of them (DDAD's layout, each
scene in its own folder; `scenes` picks some). Items: one per sample holding both the `lidar`
and the `camera` datum; the target is the sample's calibration, T_cam_scan = inv(T_vehicle_cam)
T_vehicle_lidar (equal, in the shared scene, to the datums' world poses composed:
inv(T_world_cam) T_world_lidar), the scan in the LiDAR's own frame as stored. That frame need
not be the sensor's: the shared scene's LIDAR extrinsic is the identity, its sweeps in the
vehicle frame (origin near the ground: seen from there a tenth of its points hide behind others,
from its cameras' centres 1.4 m up 1.5 %), which the classical mode detects
(calib/scan_edges.py, `viewpoint`). The world pose of a view is its image datum's pose. The
files are read with json and NumPy as TRI's toolkit reads them (github.com/TRI-ML/dgp, read for
the layout; not on the package registry, and it pulls protobuf schemas that a reader of three
JSON files does not need). Only undistorted pinhole cameras (DDAD's) are read: a non-zero skew
or distortion coefficient is refused, naming the camera.
"""

from __future__ import annotations

import glob
import os

import numpy as np

from drs_vpt_jax.data.io import need, read_image, read_image_hw, read_json
from drs_vpt_jax.data.readers.base import Sequence
from drs_vpt_jax.data.sample import BadSample, ImageView, Scan
from drs_vpt_jax.data.transforms import quat_to_matrix

DATASET = "dgp"
DISTORTION = ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2", "xi", "alpha", "beta")


def pose(entry: dict, where: str) -> np.ndarray:
  """4x4 of a DGP pose {rotation: {qw, qx, qy, qz}, translation: {x, y, z}}."""
  try:
    q, t = entry["rotation"], entry["translation"]
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix([q["qx"], q["qy"], q["qz"], q["qw"]])
    T[:3, 3] = [t["x"], t["y"], t["z"]]
  except (KeyError, TypeError, ValueError) as e:
    raise BadSample(f"{DATASET}: {where}: expected a pose {{rotation, translation}}: {e!r}") from e
  if not np.all(np.isfinite(T)):
    raise BadSample(f"{DATASET}: {where}: non-finite pose {entry}")
  return T


def pinhole(intrinsics: dict, where: str) -> np.ndarray:
  """K [3, 3] of a DGP intrinsics record; BadSample for skew, distortion or bad focal lengths."""
  try:
    K = np.array([[intrinsics["fx"], 0.0, intrinsics["cx"]], [0.0, intrinsics["fy"],
                  intrinsics["cy"]], [0.0, 0.0, 1.0]], np.float64)
  except (KeyError, TypeError, ValueError) as e:
    raise BadSample(f"{DATASET}: {where}: expected intrinsics {{fx, fy, cx, cy}}: {e!r}") from e
  distorted = {k: intrinsics[k] for k in DISTORTION if intrinsics.get(k)}
  if intrinsics.get("skew") or distorted or intrinsics.get("fisheye"):
    raise BadSample(f"{DATASET}: {where}: only undistorted pinhole cameras are read, got skew "
                    f"{intrinsics.get('skew', 0)} and distortion {distorted}")
  if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
    raise BadSample(f"{DATASET}: {where}: focal lengths must be finite and positive, got "
                    f"fx = {K[0, 0]:g}, fy = {K[1, 1]:g}")
  return K


def scene_files(root: str, scenes: tuple[str, ...] | None = None) -> list[str]:
  """The scene JSON files under root: its own, else one per listed (or every) sub-folder."""
  if not os.path.isdir(root):
    raise BadSample(f"{DATASET}: no dataset folder {root}")
  own = sorted(glob.glob(os.path.join(root, "scene_*.json")))
  if own and not scenes:
    return own[:1]
  folders = scenes or sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)))
  found = [sorted(glob.glob(os.path.join(root, d, "scene_*.json")))[:1] for d in folders]
  if missing := [d for d, f in zip(folders, found) if not f]:
    if scenes:
      raise BadSample(f"{DATASET}: no scene_*.json in {[os.path.join(root, d) for d in missing]}")
  files = [f[0] for f in found if f]
  if not files:
    raise BadSample(f"{DATASET}: no scene_*.json in {root} or its sub-folders")
  return files


class DGP(Sequence):
  """Random-access source of `Sample`s, one per sample of each scene with both sensors.

  root: a scene folder or a folder of scene folders; camera, lidar: datum names (e.g.
  "CAMERA_01", "LIDAR"); scenes: sub-folders of root to read (default all).
  """

  dataset = DATASET

  def __init__(self, root: str, camera: str = "CAMERA_01", lidar: str = "LIDAR",
               scenes: tuple[str, ...] | None = None):
    self.root, self.camera, self.lidar = root, camera, lidar
    # (scene name, folder, image datum, point-cloud datum, T_cam_lidar, K)
    self._items: list[tuple[str, str, dict, dict, np.ndarray, np.ndarray]] = []
    for path in scene_files(root, scenes):
      self._add_scene(path)
    if not self._items:
      raise BadSample(f"{DATASET}: no sample of {root} holds both {camera!r} and {lidar!r}")

  def _add_scene(self, path: str) -> None:
    scene, folder, calibrations = read_json(path, DATASET), os.path.dirname(path), {}
    try:
      data = {d["key"]: d for d in scene["data"]}
      for sample in scene["samples"]:
        named = {data[k]["id"]["name"]: data[k]["datum"] for k in sample["datum_keys"]}
        if self.camera not in named or self.lidar not in named:
          continue
        key = sample["calibration_key"]
        if key not in calibrations:
          calibrations[key] = self._calibration(os.path.join(folder, "calibration", f"{key}.json"))
        self._items.append((os.path.basename(folder), folder, named[self.camera]["image"],
                            named[self.lidar]["point_cloud"], *calibrations[key]))
    except (KeyError, TypeError) as e:
      raise BadSample(f"{DATASET}: {path}: not a DGP scene (samples, data, datums of "
                      f"{self.camera!r} and {self.lidar!r}): {e!r}") from e

  def _calibration(self, path: str) -> tuple[np.ndarray, np.ndarray]:
    """(T_cam_lidar [4, 4], the camera's K [3, 3]) of a calibration file."""
    calib = read_json(path, DATASET)
    try:
      index = {name: k for k, name in enumerate(calib["names"])}
      ext = {n: pose(calib["extrinsics"][index[n]], f"{path} {n}")
             for n in (self.camera, self.lidar)}
      K = pinhole(calib["intrinsics"][index[self.camera]], f"{path} {self.camera}")
    except (KeyError, TypeError, IndexError) as e:
      raise BadSample(f"{DATASET}: {path} has no calibration of {self.camera!r} and "
                      f"{self.lidar!r} (names: {calib.get('names')}): {e!r}") from e
    return np.linalg.inv(ext[self.camera]) @ ext[self.lidar], K

  def __len__(self) -> int:
    return len(self._items)

  def group(self, i: int) -> str:
    """Item i's group, "<scene>/<camera>"."""
    return f"{self._items[i][0]}/{self.camera}"

  def world_pose(self, i: int) -> np.ndarray:
    """T_world_cam [4, 4]: the image datum's pose."""
    return pose(self._items[i][2].get("pose"), f"{self.group(i)} image pose")

  def _image_hw(self, i: int) -> tuple[int, int]:
    image = self._items[i][2]
    return int(image.get("height", 0)), int(image.get("width", 0))

  def image_view(self, i: int) -> ImageView:
    _, folder, image, _, _, K = self._items[i]
    path = os.path.join(folder, image["filename"])
    pixels, hw = read_image(path, DATASET), self._image_hw(i)
    if hw[0] and pixels.shape[:2] != hw:
      raise BadSample(f"{DATASET}: image {path} is {pixels.shape[:2]}, its datum says {hw}")
    return ImageView(pixels, K, f"{self.camera}/{os.path.basename(path).rsplit('.', 1)[0]}")

  def scan(self, i: int) -> Scan:
    """The sweep in the LiDAR's frame, intensity where the point_format has it; the image size
    from the datum (else the image's header)."""
    scene, folder, image, cloud, T_cam_lidar, K = self._items[i]
    path = os.path.join(folder, cloud["filename"])
    try:
      with np.load(need(path, DATASET)) as f:
        data = np.asarray(f["data"], np.float64)
    except (OSError, KeyError, ValueError) as e:
      raise BadSample(f"{DATASET}: cannot read {path} (an .npz with 'data'): {e!r}") from e
    columns = [c.upper() for c in cloud.get("point_format") or ["X", "Y", "Z"]]
    if data.ndim != 2 or data.shape[1] < len(columns) or columns[:3] != ["X", "Y", "Z"]:
      raise BadSample(f"{DATASET}: {path} holds {data.shape}, point_format {columns}: expected "
                      "N x (X, Y, Z, ...)")
    if len(data) == 0:
      raise BadSample(f"{DATASET}: sweep {path} holds no points")
    intensity = (data[:, columns.index("INTENSITY")].astype(np.float32)
                 if "INTENSITY" in columns else None)
    hw = self._image_hw(i)
    if not hw[0]:
      hw = read_image_hw(os.path.join(folder, image["filename"]), DATASET)
    return Scan(data[:, :3].astype(np.float32), T_cam_lidar, K, hw, scene,
                f"{scene}/{os.path.basename(path).rsplit('.', 1)[0]}", intensity)
