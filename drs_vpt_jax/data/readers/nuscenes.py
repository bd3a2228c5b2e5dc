"""nuScenes v1.0 reader: CAM_FRONT keyframe image + aggregated LIDAR_TOP sweeps (protocol 2.2).

Reads the JSON tables of ROOT/v1.0-<split>/ directly (no nuscenes-devkit). One item per
keyframe sample that has a keyframe of both channels. Choices:
  - quaternions: nuScenes stores rotations scalar-first (w, x, y, z); the project convention is
    (x, y, z, w). `nuscenes_pose` reads them w-first and nowhere else are they reordered;
  - ground truth: T_cam_lidar = inv(cam_calib) . inv(cam_ego) . lidar_ego . lidar_calib, each a
    4x4 "sensor -> ego" (calib) or "ego -> global" (ego_pose) transform at its own timestamp;
  - sweeps: the keyframe plus up to `accumulate` LIDAR_TOP sample_data each way along the
    prev/next links, every `skip`-th (keyframes of other samples count like any sweep); a
    shorter chain gives fewer sweeps, not an error. Each sweep loses its ego-box points in its
    own LIDAR frame, then moves into the keyframe LIDAR frame through its own ego pose and calib;
  - night scenes (description contains "night", any case) are dropped unless asked; the
    protocol's 18 extra hard-coded night tokens are not known here;
  - the image is returned at full resolution (1600x900), crops and resizes are transforms'.
All tables are resolved in __init__ into small per-item records (the tables are then dropped,
so the source pickles cheaply to loader workers); files are read in __getitem__.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections import defaultdict

import numpy as np

from drs_vpt_jax.data.io import need, read_bin_scan, read_image, read_image_hw
from drs_vpt_jax.data.readers.base import Sequence
from drs_vpt_jax.data.sample import BadSample, ImageView, Scan
from drs_vpt_jax.data.transforms import quat_to_matrix

DATASET = "nuscenes"
TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")


def quat_wxyz_to_matrix(q) -> np.ndarray:
  """Rotation [3, 3] of a nuScenes quaternion [4] stored (w, x, y, z); normalised here."""
  return quat_to_matrix(np.roll(np.asarray(q, np.float64), -1))


def nuscenes_pose(record: dict) -> np.ndarray:
  """float64 [4, 4] of a calibrated_sensor / ego_pose record (translation [3], rotation wxyz)."""
  T = np.eye(4)
  T[:3, :3] = quat_wxyz_to_matrix(record["rotation"])
  T[:3, 3] = record["translation"]
  return T


@dataclasses.dataclass(frozen=True)
class _Sweep:
  path: str
  T_key_sweep: np.ndarray  # [4, 4] this sweep's LIDAR frame -> the keyframe LIDAR frame


@dataclasses.dataclass(frozen=True)
class _Item:
  scene: str
  cam_token: str
  image_path: str
  image_hw: tuple[int, int]  # sample_data height, width (0 = unknown, not checked)
  K: np.ndarray  # [3, 3]
  T_cam_lidar: np.ndarray  # [4, 4]
  T_global_cam: np.ndarray  # [4, 4] at the image time
  lidar_token: str
  sweeps: tuple[_Sweep, ...]  # the keyframe first


def _load_tables(folder: str) -> dict[str, dict[str, dict]]:
  """{table: {token: record}}; BadSample naming the path for a missing or unparsable table."""
  tables = {}
  for name in TABLES:
    path = need(os.path.join(folder, f"{name}.json"), DATASET)
    try:
      with open(path) as f:
        tables[name] = {r["token"]: r for r in json.load(f)}
    except (ValueError, KeyError, TypeError) as e:
      raise BadSample(f"{DATASET}: cannot parse table {path}: {e!r}") from e
  return tables


class NuScenes(Sequence):
  """Random-access source of `Sample`s, one per keyframe (see the module docstring).

  root: the folder holding v1.0-<split>/, samples/ and sweeps/. version: e.g. "v1.0-test".
  accumulate, skip: sweeps each way and link stride (protocol: 3, 4). ego_box: (x, y) half
  sizes in metres of the LIDAR-frame box whose points are dropped, None keeps all.
  """

  dataset = DATASET

  def __init__(self, root: str, version: str = "v1.0-test", *, camera: str = "CAM_FRONT",
               lidar: str = "LIDAR_TOP", exclude_night: bool = True, accumulate: int = 3,
               skip: int = 4, ego_box: tuple[float, float] | None = (0.8, 2.7)):
    self.root, self.camera, self.lidar = root, camera, lidar
    self.accumulate, self.skip, self.ego_box = accumulate, max(1, skip), ego_box
    t = _load_tables(os.path.join(root, version))
    key = {}  # (sample token, channel) -> keyframe sample_data
    for sd in t["sample_data"].values():
      if sd["is_key_frame"]:
        try:
          key[sd["sample_token"], self._channel(t, sd)] = sd
        except KeyError as e:
          raise BadSample(f"{DATASET}: sample_data {sd['token']} in {root}/{version}: "
                          f"dangling token {e}") from e
    by_scene = defaultdict(list)
    for s in t["sample"].values():
      by_scene[s["scene_token"]].append(s)
    self._items: list[_Item | BadSample] = []
    for scene in t["scene"].values():
      if exclude_night and "night" in scene["description"].lower():
        continue
      for s in sorted(by_scene[scene["token"]], key=lambda s: s["timestamp"]):
        cam, lid = key.get((s["token"], camera)), key.get((s["token"], lidar))
        if cam is not None and lid is not None:
          try:
            self._items.append(self._resolve(t, scene["name"], cam, lid))
          except (KeyError, ValueError) as e:  # a dangling token or a malformed record
            self._items.append(BadSample(f"{DATASET}: sample {s['token']}: bad record {e!r}"))

  @staticmethod
  def _channel(t: dict, sd: dict) -> str:
    return t["sensor"][t["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"]][
        "channel"]

  @staticmethod
  def _T_global_sensor(t: dict, sd: dict) -> np.ndarray:
    """Sensor frame -> global frame at sd's timestamp: ego_pose . calibrated_sensor."""
    return (nuscenes_pose(t["ego_pose"][sd["ego_pose_token"]])
            @ nuscenes_pose(t["calibrated_sensor"][sd["calibrated_sensor_token"]]))

  def _walk(self, t: dict, sd: dict, link: str) -> list[dict]:
    """Every `skip`-th sample_data along `link` ("prev" / "next"), at most `accumulate`."""
    out, steps = [], 0
    while sd[link] and len(out) < self.accumulate:  # "" ends the chain
      sd, steps = t["sample_data"][sd[link]], steps + 1
      if steps % self.skip == 0:
        out.append(sd)
    return out

  def _resolve(self, t: dict, scene: str, cam: dict, lid: dict) -> _Item:
    K = np.asarray(t["calibrated_sensor"][cam["calibrated_sensor_token"]]["camera_intrinsic"],
                   np.float64)
    if K.shape != (3, 3):
      raise ValueError(f"camera_intrinsic of {cam['token']} has shape {K.shape}")
    T_global_key, T_global_cam = self._T_global_sensor(t, lid), self._T_global_sensor(t, cam)
    T_cam_lidar = np.linalg.inv(T_global_cam) @ T_global_key
    chain = [lid] + self._walk(t, lid, "prev") + self._walk(t, lid, "next")
    sweeps = tuple(_Sweep(os.path.join(self.root, sd["filename"]),
                          np.linalg.inv(T_global_key) @ self._T_global_sensor(t, sd))
                   for sd in chain)
    return _Item(scene, cam["token"], os.path.join(self.root, cam["filename"]),
                 (int(cam.get("height") or 0), int(cam.get("width") or 0)), K, T_cam_lidar,
                 T_global_cam, lid["token"], sweeps)

  def __len__(self) -> int:
    return len(self._items)

  def group(self, i: int) -> str:
    """Item i's group, "<scene>/<camera>" (multi-view samples stay in one); a bad record is
    a group of its own."""
    item = self._items[i]
    return f"bad/{i}" if isinstance(item, BadSample) else f"{item.scene}/{self.camera}"

  def world_pose(self, i: int) -> np.ndarray:
    """T_global_cam [4, 4] of item i (its ego pose and calibration at the image time)."""
    return self._item(i).T_global_cam

  def _item(self, i: int) -> _Item:
    item = self._items[i]
    if isinstance(item, BadSample):
      raise item
    return item

  def image_view(self, i: int) -> ImageView:
    item = self._item(i)
    image = read_image(item.image_path, DATASET)
    if item.image_hw[0] and item.image_hw != image.shape[:2]:
      raise BadSample(f"{DATASET}: image {item.image_path} is {image.shape[:2]}, sample_data "
                      f"says {item.image_hw}")
    return ImageView(image, item.K, item.cam_token)

  def scan(self, i: int) -> Scan:
    """The keyframe LIDAR sweep aggregated with its neighbours (keyframe LIDAR frame),
    T_cam_scan = T_cam_lidar; the image size from sample_data, else the image's header."""
    item = self._item(i)
    points, intensity = [], []
    for sweep in item.sweeps:
      p, s = read_bin_scan(sweep.path, DATASET, columns=5)  # x y z intensity ring
      if self.ego_box is not None:
        keep = ~((np.abs(p[:, 0]) < self.ego_box[0]) & (np.abs(p[:, 1]) < self.ego_box[1]))
        p, s = p[keep], s[keep]
      points.append(p.astype(np.float64) @ sweep.T_key_sweep[:3, :3].T + sweep.T_key_sweep[:3, 3])
      intensity.append(s)
    points, intensity = np.concatenate(points), np.concatenate(intensity)
    if len(points) == 0:
      raise BadSample(f"{DATASET}: scan {item.sweeps[0].path} ({len(item.sweeps)} sweeps) is "
                      "empty after ego-box removal")
    hw = item.image_hw if item.image_hw[0] else read_image_hw(item.image_path, DATASET)
    return Scan(points.astype(np.float32), item.T_cam_lidar, item.K, hw, item.scene,
                item.lidar_token, intensity)
