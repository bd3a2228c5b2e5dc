"""Argoverse 2 sensor logs written by pyarrow in the release's exact schema (av2-api's sample log:
float16 x y z, uint8 intensity and laser_number, int32 offset_ns; qw-first poses)."""

import os

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from pyarrow import feather
from scipy.spatial.transform import Rotation

from drs_vpt_jax.data.readers.argoverse2 import Argoverse2
from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.sources import make_source
from projection import pixel

HW = (64, 48)  # ring_front_center is portrait in the release (2048 x 1550)
K = np.array([[40.0, 0, 24.0], [0, 40.0, 32.0], [0, 0, 1]])
T0 = 315_967_376_859_506_000  # a release-like nanosecond timestamp
# ego: x forward, y left, z up; the camera 1 m ahead and 1.5 m up, OpenCV axes (z = ego x).
R_EGO_CAM = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
UP = (Rotation.from_euler("z", 5, degrees=True).as_matrix(), np.array([1.3, 0.0, 1.6]))
POINT = np.array([11.0, 0.5, 1.5])  # ego frame at the sweep time


def _pose_row(R, t, **extra):
  qx, qy, qz, qw = Rotation.from_matrix(R).as_quat()
  return extra | dict(qw=qw, qx=qx, qy=qy, qz=qz, tx_m=t[0], ty_m=t[1], tz_m=t[2])


def _ego_in_city(t, yaw_rate_deg):
  """(R, t) of the ego in the city at time t: far from the city origin, driving 2 m/s along
  its initial heading (30 degrees), turning at yaw_rate_deg/s."""
  dt = (t - T0) / 1e9
  R = Rotation.from_euler("z", 30.0 + yaw_rate_deg * dt, degrees=True).as_matrix()
  h = np.radians(30.0)
  return R, (2500.0 + 2.0 * dt * np.cos(h), -1200.0 + 2.0 * dt * np.sin(h), 10.0)


def _write_log(root, name="log0", sweeps=(0, 100_000_000), image_offset_ms=3.0, far_sweep=True,
               yaw_rate_deg=0.0):
  """One log: sweeps at T0 + sweeps (and one at +1 s whose nearest image is 40 ms off), images
  `image_offset_ms` after each sweep, the ego moving 2 m/s (0.2 m per 100 ms), turning at
  yaw_rate_deg per second."""
  log = os.path.join(root, name)
  os.makedirs(os.path.join(log, "calibration"))
  feather.write_feather(pd.DataFrame([
      _pose_row(R_EGO_CAM, (1.0, 0.0, 1.5), sensor_name="ring_front_center"),
      _pose_row(*UP, sensor_name="up_lidar"),
      _pose_row(Rotation.from_euler("x", 180, degrees=True).as_matrix(), (1.3, 0, 1.5),
                sensor_name="down_lidar")]), os.path.join(log, "calibration",
                                                          "egovehicle_SE3_sensor.feather"))
  intr = pd.DataFrame([dict(sensor_name="ring_front_center", fx_px=K[0, 0], fy_px=K[1, 1],
                            cx_px=K[0, 2], cy_px=K[1, 2], k1=-0.24, k2=-0.21, k3=0.33,
                            height_px=HW[0], width_px=HW[1])])
  feather.write_feather(intr.astype({"height_px": np.uint16, "width_px": np.uint16}),
                        os.path.join(log, "calibration", "intrinsics.feather"))
  lidar_times = [T0 + s for s in sweeps] + ([T0 + 1_000_000_000] if far_sweep else [])
  image_times = [t + int(image_offset_ms * 1e6) for t in lidar_times[:len(sweeps)]]
  image_times += [T0 + 1_040_000_000] if far_sweep else []
  times = sorted(set(lidar_times + image_times))
  feather.write_feather(pd.DataFrame([_pose_row(*_ego_in_city(t, yaw_rate_deg), timestamp_ns=t)
                                      for t in times]),
                        os.path.join(log, "city_SE3_egovehicle.feather"))
  os.makedirs(os.path.join(log, "sensors", "lidar"))
  rng = np.random.default_rng(0)
  for t in lidar_times:
    xyz = np.vstack([POINT, rng.uniform([2, -10, -1], [30, 10, 3], (99, 3))])
    feather.write_feather(pd.DataFrame({
        "x": xyz[:, 0].astype(np.float16), "y": xyz[:, 1].astype(np.float16),
        "z": xyz[:, 2].astype(np.float16), "intensity": rng.integers(0, 256, 100).astype(np.uint8),
        "laser_number": rng.integers(0, 64, 100).astype(np.uint8),
        "offset_ns": rng.integers(0, 100_000_000, 100).astype(np.int32)}),
        os.path.join(log, "sensors", "lidar", f"{t}.feather"))
  cams = os.path.join(log, "sensors", "cameras", "ring_front_center")
  os.makedirs(cams)
  for t in image_times:
    Image.fromarray(rng.integers(0, 255, (*HW, 3), np.uint8)).save(os.path.join(cams, f"{t}.jpg"))
  return log


def test_known_point_projects_to_its_pixel_with_motion_compensation(tmp_path):
  _write_log(tmp_path)
  ds = Argoverse2(str(tmp_path))
  assert len(ds) == 2 and ds.skipped == {"no ring_front_center image within 25 ms": 1}
  s = ds[1]  # the second sweep: 0.2 m travelled; its image 3 ms later, 6 mm further
  assert (s.scene, s.frames, s.scan_id) == (
      "log0", (f"ring_front_center/{T0 + 103_000_000}",), f"log0/{T0 + 100_000_000}")
  assert s.images.shape == (1, *HW, 3) and s.is_metric and s.intensity.max() <= 255
  np.testing.assert_allclose(s.points[0], POINT.astype(np.float16), atol=0)  # float16 storage
  # At the image time the ego is 0.006 m further on: the point is 9.994 m ahead of the camera,
  # 0.5 m to its left (camera -x).
  np.testing.assert_allclose(pixel(s, s.points[0].astype(np.float64)),
                             [24.0 - 40.0 * 0.5 / (10.0 - 0.006), 32.0], atol=1e-3)
  still = Argoverse2(str(tmp_path), motion_compensate=False)[1]
  np.testing.assert_allclose(pixel(still, s.points[0].astype(np.float64)),
                             [24.0 - 40.0 * 0.5 / 10.0, 32.0], atol=1e-3)


def test_turning_ego_is_compensated_in_the_right_order(tmp_path):
  """The ego turns 1.8 degrees between sweep and image (90 deg/s, 20 ms): the point's pixel
  follows from where the point is in the city and where the camera is at the image time."""
  _write_log(tmp_path, image_offset_ms=20.0, yaw_rate_deg=90.0)
  s = Argoverse2(str(tmp_path))[1]
  t_lidar, t_cam = T0 + 100_000_000, T0 + 120_000_000
  R_l, c_l = _ego_in_city(t_lidar, 90.0)
  R_c, c_c = _ego_in_city(t_cam, 90.0)
  p_city = R_l @ s.points[0].astype(np.float64) + c_l
  cam_centre, cam_axes = R_c @ [1.0, 0.0, 1.5] + c_c, R_c @ R_EGO_CAM
  p_cam = cam_axes.T @ (p_city - cam_centre)
  want = (K @ p_cam)[:2] / p_cam[2]
  np.testing.assert_allclose(pixel(s, s.points[0].astype(np.float64)), want, atol=1e-3)
  still = (K @ (R_EGO_CAM.T @ (s.points[0] - [1.0, 0.0, 1.5])))
  assert np.abs(want - still[:2] / still[2]).max() > 1.0  # the turn moves it by > 1 pixel


def test_up_lidar_frame_gives_the_same_pixels(tmp_path):
  _write_log(tmp_path)
  ego, up = Argoverse2(str(tmp_path))[0], make_source(
      {"kind": "argoverse2", "root": str(tmp_path), "scan_frame": "up_lidar"})[0]
  np.testing.assert_allclose(up.points[0], UP[0].T @ (ego.points[0] - UP[1]), atol=1e-5)
  for p_ego, p_up in zip(ego.points[:5].astype(np.float64), up.points[:5].astype(np.float64)):
    np.testing.assert_allclose(pixel(up, p_up), pixel(ego, p_ego), atol=1e-3)


def test_bad_input_names_the_file(tmp_path):
  log = _write_log(tmp_path)
  with pytest.raises(BadSample, match=r"camera\(s\) \['ring_side_left'\] not in .*it has "
                                      r"\['ring_front_center'\]"):
    Argoverse2(str(tmp_path), cameras=("ring_side_left",))
  with pytest.raises(BadSample, match="no synchronised .* pair"):
    Argoverse2(str(tmp_path), max_gap_ms=1.0)
  sweep = os.path.join(log, "sensors", "lidar", f"{T0}.feather")
  open(sweep, "r+b").truncate(200)
  with pytest.raises(BadSample, match=f"cannot read {sweep}"):
    Argoverse2(str(tmp_path))[0]
  os.remove(os.path.join(log, "calibration", "intrinsics.feather"))
  with pytest.raises(BadSample, match="missing file .*intrinsics.feather"):
    Argoverse2(str(tmp_path))
