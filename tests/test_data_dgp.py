"""TRI's DGP format (DDAD's): a scene written as the toolkit lays it out (scene JSON, calibration
JSON, .npz sweeps, JPEGs), and the shared real scene of TRI's toolkit tests."""

import json
import os

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from drs_vpt_jax.data import covisibility
from drs_vpt_jax.data.readers.dgp import DGP
from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.sources import make_source
from conftest import require_realdata
from projection import brightest, pixel

HW = (48, 80)  # 1216 x 1936 in DDAD
INTRINSICS = {"fx": 60.0, "fy": 60.0, "cx": 40.0, "cy": 24.0, "skew": 0.0}
# The vehicle frame: x forward, y left, z up; the front camera 1.6 m ahead and 1.4 m up, its
# LiDAR on the roof 1.8 m up (OpenCV camera: x right = -y, y down = -z, z forward = x).
R_VEHICLE_CAM = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
CAMERA_AT, LIDAR_AT = (1.6, 0.0, 1.4), (0.0, 0.0, 1.8)
MARK = np.array([11.6, -0.5, -0.4])  # LiDAR frame: 10 m ahead of the camera, 0.5 m right


def _pose(R, t):
  x, y, z, w = Rotation.from_matrix(R).as_quat()
  return {"rotation": {"qw": w, "qx": x, "qy": y, "qz": z},
          "translation": dict(zip("xyz", map(float, t)))}


def _T(R, t):
  T = np.eye(4)
  T[:3, :3], T[:3, 3] = R, t
  return T


def _write(root, samples=3, intrinsics=None, point_format=("X", "Y", "Z", "INTENSITY")):
  """A scene of `samples` sweeps 1 s apart, the vehicle driving 5 m/s along x; each sweep holds
  MARK and a wall 20 m ahead, its image a bright square where MARK projects."""
  scene = os.path.join(root, "scene_07")
  for d in ("calibration", "point_cloud/LIDAR", "rgb/CAMERA_01"):
    os.makedirs(os.path.join(scene, d))
  calibration = {"names": ["LIDAR", "CAMERA_01"],
                 "intrinsics": [dict.fromkeys(INTRINSICS, 0.0), intrinsics or INTRINSICS],
                 "extrinsics": [_pose(np.eye(3), LIDAR_AT), _pose(R_VEHICLE_CAM, CAMERA_AT)]}
  json.dump(calibration, open(os.path.join(scene, "calibration", "c0ffee.json"), "w"))
  y, z = np.meshgrid(np.linspace(-8, 8, 30), np.linspace(-1.5, 2, 12))
  wall = np.c_[np.full(y.size, 21.6), y.ravel(), z.ravel()]
  data, sample_rows = [], []
  K = np.array([[60.0, 0, 40], [0, 60, 24], [0, 0, 1]])
  T_cam_lidar = np.linalg.inv(_T(R_VEHICLE_CAM, CAMERA_AT)) @ _T(np.eye(3), LIDAR_AT)
  for k in range(samples):
    t_lidar, t_cam = 15569195938203752 + k * 10**7, 15569195938415230 + k * 10**7
    T_world_vehicle = _T(np.eye(3), (400.0 + 5 * k, -260.0, 12.5))
    cloud = np.vstack([MARK, wall])
    np.savez(os.path.join(scene, "point_cloud/LIDAR", f"{t_lidar}.npz"),
             data=np.c_[cloud, np.linspace(0, 1, len(cloud))][:, :len(point_format)])
    image = np.full((*HW, 3), 40, np.uint8)
    p = T_cam_lidar[:3, :3] @ MARK + T_cam_lidar[:3, 3]
    u, v = (K @ p)[:2] / p[2]
    image[int(round(v)) - 1:int(round(v)) + 2, int(round(u)) - 1:int(round(u)) + 2] = 255
    Image.fromarray(image).save(os.path.join(scene, "rgb/CAMERA_01", f"{t_cam}.jpg"), quality=98)
    lidar_key, cam_key = f"l{k}", f"c{k}"
    data += [
        {"key": lidar_key, "id": {"name": "LIDAR"}, "datum": {"point_cloud": {
            "filename": f"point_cloud/LIDAR/{t_lidar}.npz", "point_format": list(point_format),
            "pose": _pose(np.eye(3), (T_world_vehicle @ _T(np.eye(3), LIDAR_AT))[:3, 3])}}},
        {"key": cam_key, "id": {"name": "CAMERA_01"}, "datum": {"image": {
            "filename": f"rgb/CAMERA_01/{t_cam}.jpg", "height": HW[0], "width": HW[1],
            "pose": _pose(R_VEHICLE_CAM, (T_world_vehicle @ _T(np.eye(3), CAMERA_AT))[:3, 3])}}}]
    sample_rows.append({"calibration_key": "c0ffee", "datum_keys": [lidar_key, cam_key]})
  json.dump({"name": "scene_07", "samples": sample_rows, "data": data},
            open(os.path.join(scene, "scene_5ca1ab1e.json"), "w"))
  return scene


def test_the_mark_projects_onto_its_square_and_poses_compose(tmp_path):
  scene = _write(tmp_path)
  for root in (scene, str(tmp_path)):  # one scene folder, or a folder of scenes (DDAD)
    ds = DGP(root)
    assert len(ds) == 3 and ds.group(0) == "scene_07/CAMERA_01"
    s = ds[1]
    assert s.images.shape == (1, *HW, 3) and len(s.points) == 361 and s.is_metric
    np.testing.assert_allclose(s.points[0], MARK, atol=1e-6)
    np.testing.assert_allclose(pixel(s, MARK), brightest(s), atol=0.6)
    assert s.intensity is not None and s.frames[0].startswith("CAMERA_01/")
  # The views' world poses: the vehicle drove 5 m along x between samples.
  step = np.linalg.inv(ds.world_pose(0)) @ ds.world_pose(1)
  np.testing.assert_allclose(step[:3, 3], R_VEHICLE_CAM.T @ [5.0, 0, 0], atol=1e-9)


def test_multi_view_samples_read_one_scan(tmp_path):
  _write(tmp_path)
  source = make_source({"kind": "dgp", "root": str(tmp_path), "num_views": 2,
                        "covisibility_cache": str(tmp_path / "covis")})
  assert isinstance(source, covisibility.CovisibleItems)
  s = source[0]
  assert s.images.shape[0] == 2 and len(s.points) == 361


def test_without_intensity_and_bad_cameras(tmp_path):
  ds = DGP(_write(tmp_path / "a", point_format=("X", "Y", "Z")))
  assert ds[0].intensity is None
  with pytest.raises(BadSample, match="undistorted pinhole"):
    DGP(_write(tmp_path / "b", intrinsics=INTRINSICS | {"k1": -0.2}))
  with pytest.raises(BadSample, match="no sample .* 'CAMERA_09'"):
    DGP(_write(tmp_path / "c"), camera="CAMERA_09")
  with pytest.raises(BadSample, match="no scene_"):
    DGP(str(tmp_path / "a" / "scene_07" / "rgb"))


def test_the_shared_scene_lines_up():
  """TRI's scene: three sweeps, each camera sees 4.8k-10.9k points (the shared README)."""
  root = require_realdata("tri_dgp")
  for camera, low in (("CAMERA_01", 4500), ("CAMERA_05", 10000), ("CAMERA_06", 9900)):
    ds = DGP(os.path.join(root, "scene_01"), camera=camera)
    assert len(ds) == 3
    depth, _ = covisibility.scan_depth(ds.scan(0))
    assert (depth > 0).sum() > 0.1 * low  # z-buffered at the 224 grid, from the scan alone
    s = ds[0]
    assert s.images.shape == (1, 1216, 1936, 3) and 40_000 < len(s.points) < 50_000
    uv = s.points.astype(np.float64) @ s.T_cam0_scan[:3, :3].T.astype(np.float64) \
        + s.T_cam0_scan[:3, 3]
    front = uv[:, 2] > 0.1
    pix = uv[front, :2] / uv[front, 2:] * np.diag(s.intrinsics[0])[:2] + s.intrinsics[0][:2, 2]
    inside = (pix >= 0).all(1) & (pix[:, 0] < 1936) & (pix[:, 1] < 1216)
    assert inside.sum() > low
