"""PandaSet sequences written as the release lays them out: pandas pickles (.pkl.gz) of world
points with both LiDARs, poses.json (heading w-first), intrinsics.json, timestamps.json."""

import gzip
import json
import os

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from drs_vpt_jax.data.readers.pandaset import PandaSet
from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.sources import make_source
from projection import pixel

HW = (36, 64)  # 1080 x 1920 in the release
K = {"fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 18.0}
# The LiDAR-pose frame: x right, y forward, z up; the front camera 1.5 m ahead, 1.8 m up.
R_EGO_CAM = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # columns: cam x, y, z in ego
EGO_POINT = np.array([0.5, 11.5, 1.8])  # 10 m ahead of the camera, 0.5 m right


def _pose(T):
  x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
  return {"position": dict(zip("xyz", T[:3, 3])), "heading": {"w": w, "x": x, "y": y, "z": z}}


def _T(R, t):
  T = np.eye(4)
  T[:3, :3], T[:3, 3] = R, t
  return T


def _write_sequence(root, seq="002", frames=3, camera_lag_s=0.004, lag_frame=None):
  """Frames 10 Hz apart, the vehicle turning and driving; in every frame EGO_POINT (d=0) and a
  PandarGT point (d=1), plus a static wall of WALL points 15 m ahead of frame 0 (the same
  world points in every frame), in world coordinates."""
  folder = os.path.join(root, seq)
  cam = os.path.join(folder, "camera", "front_camera")
  os.makedirs(os.path.join(folder, "lidar"))
  os.makedirs(cam)
  rng = np.random.default_rng(0)
  T_world_lidar = [_T(Rotation.from_euler("z", 30 + 2 * i, degrees=True).as_matrix(),
                      (100.0 + i, 200.0 + 0.5 * i, 3.0)) for i in range(frames)]
  T_world_cam = [T @ _T(R_EGO_CAM, (0.0, 1.5, 1.8)) for T in T_world_lidar]
  t = 1557539924.49981 + 0.1 * np.arange(frames)
  t_cam = t + camera_lag_s
  if lag_frame is not None:
    t_cam[lag_frame] += 0.2
  x, z = np.meshgrid(np.linspace(-12, 12, 40), np.linspace(-1, 6, 20))
  wall = np.c_[x.ravel(), np.full(x.size, 16.5), z.ravel()] @ T_world_lidar[0][:3, :3].T \
      + T_world_lidar[0][:3, 3]
  n = 2 + len(wall)
  for i, T in enumerate(T_world_lidar):
    marks = np.vstack([EGO_POINT, [0.0, 5.0, 0.5]]) @ T[:3, :3].T + T[:3, 3]
    world = np.vstack([marks, wall])
    pd.DataFrame({"x": world[:, 0], "y": world[:, 1], "z": world[:, 2],
                  "i": rng.uniform(0, 255, n), "t": t[i] + rng.uniform(0, 0.1, n),
                  "d": np.r_[0, 1, rng.integers(0, 2, n - 2)]}).to_pickle(
        os.path.join(folder, "lidar", f"{i:02d}.pkl.gz"))
    Image.fromarray(rng.integers(0, 255, (*HW, 3), np.uint8)).save(os.path.join(cam, f"{i:02d}.jpg"))
  for path, value in [(os.path.join(folder, "lidar", "poses.json"), [_pose(T) for T in T_world_lidar]),
                      (os.path.join(folder, "lidar", "timestamps.json"), t.tolist()),
                      (os.path.join(cam, "poses.json"), [_pose(T) for T in T_world_cam]),
                      (os.path.join(cam, "timestamps.json"), t_cam.tolist()),
                      (os.path.join(cam, "intrinsics.json"), K)]:
    json.dump(value, open(path, "w"))
  return folder


def test_known_point_projects_to_its_pixel_in_the_lidar_frame(tmp_path):
  _write_sequence(tmp_path)
  ds = PandaSet(str(tmp_path))
  assert len(ds) == 3 and not ds.skipped
  for s in (ds[0], ds[2]):
    assert s.images.shape == (1, *HW, 3) and s.is_metric and len(s.points) == 802
    np.testing.assert_allclose(s.points[0], EGO_POINT, atol=1e-4)  # world -> LiDAR frame
    np.testing.assert_allclose(pixel(s, s.points[0].astype(np.float64)),
                               [32.0 + 50.0 * 0.5 / 10.0, 18.0], atol=1e-4)
  assert (ds[2].scene, ds[2].frames, ds[2].scan_id) == ("002", ("front_camera/02",), "002/02")


def test_lidar_choice_and_pkl_copies(tmp_path):
  folder = _write_sequence(tmp_path)
  gt = make_source({"kind": "pandaset", "root": str(tmp_path), "lidar": "pandargt"})[0]
  np.testing.assert_allclose(gt.points[0], [0.0, 5.0, 0.5], atol=1e-4)
  d = pd.read_pickle(os.path.join(folder, "lidar", "00.pkl.gz"))["d"].to_numpy()
  assert len(gt.points) == int((d == 1).sum())
  assert len(PandaSet(str(tmp_path), lidar="pandar64")[0].points) == int((d == 0).sum())
  with gzip.open(os.path.join(folder, "lidar", "00.pkl.gz")) as f:  # a Kaggle-style .pkl copy
    open(os.path.join(folder, "lidar", "00.pkl"), "wb").write(f.read())
  os.remove(os.path.join(folder, "lidar", "00.pkl.gz"))
  np.testing.assert_allclose(PandaSet(str(tmp_path))[0].points[0], EGO_POINT, atol=1e-4)


def test_frames_apart_in_time_are_skipped_and_counted(tmp_path):
  _write_sequence(tmp_path, lag_frame=1)
  ds = PandaSet(str(tmp_path))
  assert len(ds) == 2 and ds.skipped == {"LiDAR and front_camera more than 50 ms apart": 1}
  assert [s.frames for s in (ds[0], ds[1])] == [("front_camera/00",), ("front_camera/02",)]


def test_bad_input_names_the_file(tmp_path):
  folder = _write_sequence(tmp_path)
  with pytest.raises(BadSample, match=r"unknown camera\(s\) \['front'\]"):
    PandaSet(str(tmp_path), cameras=("front",))
  with pytest.raises(BadSample, match="missing file .*left_camera/intrinsics.json"):
    PandaSet(str(tmp_path), cameras=("left_camera",))
  sweep = os.path.join(folder, "lidar", "01.pkl.gz")
  open(sweep, "r+b").truncate(100)
  with pytest.raises(BadSample, match=f"cannot read {sweep}"):
    PandaSet(str(tmp_path))[1]
  json.dump([{"position": {"x": 0}}], open(os.path.join(folder, "lidar", "poses.json"), "w"))
  with pytest.raises(BadSample, match="poses.json: expected a list of"):
    PandaSet(str(tmp_path))
  with pytest.raises(BadSample, match="no dataset folder"):
    PandaSet(str(tmp_path / "nowhere"))
