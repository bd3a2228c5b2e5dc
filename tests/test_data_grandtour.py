"""GrandTour missions written as the ROS-independent release lays them out (zarr v2 groups per
topic, zero-padded scans with `valid`, a tf table with box_base, odometry, <row:06d>.jpeg
images of an equidistant fisheye). The mount is built physically here (camera and LiDAR poses
on the robot, the robot moving) and the stored transforms derived from it, so the test checks
the reader's reading of the release's conventions, not its own algebra."""

import os

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from drs_vpt_jax.data.readers.grandtour import GrandTour, T_frame_base
from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.sources import make_source
from projection import brightest, pixel

zarr = pytest.importorskip("zarr")
cv2 = pytest.importorskip("cv2")
MISSION = "2024-11-04-10-57-34"
HW = (64, 96)  # 1280 x 1920 for the HDR cameras
K = np.array([[60.0, 0, 48.0], [0, 60.0, 32.0], [0, 0, 1]])
D = [-0.02, 0.004, -0.001, 0.0005]
T_SCAN = 1730714300.0  # scans at 10 Hz from here; images 20 ms after each
SPEED = 0.5  # m/s along base x


def _T(R, t):
  T = np.eye(4)
  T[:3, :3], T[:3, 3] = R, t
  return T


# Physical mounts, sensor -> base: the camera 0.4 m ahead, 0.3 m up, looking along base x; the
# LiDAR 0.5 m up, yawed 90 degrees; box_base is base rolled by pi (x forward, y right, z down).
T_BASE_CAM = _T(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), (0.4, 0.0, 0.3))
T_BASE_LIDAR = _T(Rotation.from_euler("z", 90, degrees=True).as_matrix(), (0.1, 0.0, 0.5))
T_BASE_BOXBASE = _T(Rotation.from_euler("x", 180, degrees=True).as_matrix(), (0.0, 0.0, 0.2))


def _entry(M, reference):
  """A tf row as the release stores it: lookupTransform(frame, reference), M = T_frame_ref."""
  x, y, z, w = Rotation.from_matrix(M[:3, :3]).as_quat()
  return {"base_frame_id": reference, "translation": dict(zip("xyz", M[:3, 3].tolist())),
          "rotation": {"x": x, "y": y, "z": z, "w": w}}


def _point_odom(k):
  """Scan k's marked point: 5 m ahead of the camera at the image time, 0.3 m to its right."""
  return np.array([SPEED * (T_SCAN + 0.1 * k + 0.02 - T_SCAN) + 5.4, -0.3, 0.3])


def _write(root, scans=3, info_nested=True):
  data = os.path.join(root, MISSION, "data")
  g = zarr.open_group(data, mode="w", zarr_format=2)
  rng = np.random.default_rng(0)
  tf = {"box_base": _entry(np.linalg.inv(T_BASE_BOXBASE), "base"),
        "hesai_lidar": _entry(np.linalg.inv(np.linalg.inv(T_BASE_BOXBASE) @ T_BASE_LIDAR),
                              "box_base"),
        "hdr_front": _entry(np.linalg.inv(T_BASE_CAM), "base")}
  g.create_group("tf").attrs["tf"] = tf
  t_scan = T_SCAN + 0.1 * np.arange(scans)
  t_img = t_scan + 0.02
  lid = g.create_group("hesai_points_undistorted")
  lid.attrs.update(frame_id="hesai_lidar", topic="/boxi/hesai/points_undistorted")
  points = np.zeros((scans, 64, 3), np.float32)
  valid = np.zeros((scans, 1), np.uint32)
  images = os.path.join(root, MISSION, "images", "hdr_front")
  os.makedirs(images)
  for k in range(scans):
    # At the scan time the robot is at odom x = SPEED (t - T_SCAN); base = odom shifted.
    T_odom_base = _T(np.eye(3), (SPEED * (t_scan[k] - T_SCAN), 0, 0))
    p_lidar = (np.linalg.inv(T_odom_base @ T_BASE_LIDAR) @ np.r_[_point_odom(k), 1])[:3]
    n = 40 + k
    points[k, :n] = np.vstack([p_lidar, rng.uniform(-8, 8, (n - 1, 3))])
    valid[k] = n
    T_odom_cam = _T(np.eye(3), (SPEED * (t_img[k] - T_SCAN), 0, 0)) @ T_BASE_CAM
    p_cam = (np.linalg.inv(T_odom_cam) @ np.r_[_point_odom(k), 1])[:3]
    np.testing.assert_allclose(p_cam, [0.3, 0.0, 5.0], atol=1e-9)  # the geometry as described
    uv = cv2.fisheye.projectPoints(p_cam.reshape(1, 1, 3), np.zeros(3), np.zeros(3), K,
                                   np.array(D))[0].reshape(2)
    u, v = np.round(uv).astype(int)
    image = rng.integers(0, 60, (*HW, 3), np.uint8)
    image[v - 2:v + 3, u - 2:u + 3] = 255
    Image.fromarray(image).save(os.path.join(images, f"{k:06d}.jpeg"), quality=98)
  for name, value in [("points", points), ("valid", valid), ("timestamp", t_scan)]:
    lid.create_array(name, shape=value.shape, dtype=value.dtype)[...] = value
  cam = g.create_group("hdr_front")
  info = {"frame_id": "hdr_front", "distortion_model": "equidistant", "width": HW[1],
          "height": HW[0], "D": D, "K": K.reshape(-1).tolist()}
  cam.attrs.update({"frame_id": "hdr_front", "camera_info": info} if info_nested else info)
  cam.create_array("timestamp", shape=t_img.shape, dtype=np.float64)[...] = t_img
  odo = g.create_group("anymal_state_odometry")
  t_odo = T_SCAN - 1 + 0.05 * np.arange(100)
  pos = np.c_[SPEED * (t_odo - T_SCAN), np.zeros((100, 2))]
  quat = np.tile([0.0, 0, 0, 1], (100, 1))
  for name, value in [("timestamp", t_odo), ("pose_pos", pos), ("pose_orien", quat)]:
    odo.create_array(name, shape=value.shape, dtype=np.float64)[...] = value
  return data


def _blob_and_projection(sample):
  p = sample.T_cam0_scan[:3, :3].astype(np.float64) @ sample.points[0] + sample.T_cam0_scan[:3, 3]
  return p, brightest(sample), pixel(sample, sample.points[0])


@pytest.mark.parametrize("info_nested", [True, False])
def test_marked_point_lands_on_its_blob(tmp_path, info_nested):
  _write(tmp_path, info_nested=info_nested)
  ds = GrandTour(str(tmp_path))
  assert len(ds) == 3 and not ds.skipped
  for k, s in enumerate(ds):
    assert s.images.shape == (1, *HW, 3) and len(s.points) == 40 + k  # the padding is cut
    p, blob, projected = _blob_and_projection(s)
    np.testing.assert_allclose(p, [0.3, 0.0, 5.0], atol=1e-5)  # odometry motion included
    assert np.abs(blob - projected).max() <= 1.5, (blob, projected)
  assert ds[2].scan_id == f"{MISSION}/hesai_points_undistorted/2"


def test_static_extrinsic_without_odometry_and_gaps(tmp_path):
  _write(tmp_path)
  s = make_source({"kind": "grandtour", "root": str(tmp_path), "odometry": None})[1]
  p = s.T_cam0_scan[:3, :3].astype(np.float64) @ s.points[0] + s.T_cam0_scan[:3, 3]
  np.testing.assert_allclose(p, [0.3, 0.0, 5.0 + SPEED * 0.02], atol=1e-5)  # 1 cm travelled
  with pytest.raises(BadSample, match="no synchronised .*skipped.*within 10 ms"):
    GrandTour(str(tmp_path), max_gap_ms=10.0)


def test_per_group_transforms_stand_in_for_a_missing_tf_table(tmp_path):
  data = _write(tmp_path)
  g = zarr.open_group(data, mode="r+")
  tf = g["tf"].attrs["tf"]
  g["hdr_front"].attrs["transform"] = tf["hdr_front"] | {"child_frame_id": "hdr_front"}
  lidar = dict(tf["hesai_lidar"])
  lidar["base_frame_id"] = "base"  # referenced to base directly: box_base folded in
  M = T_frame_base(tf, "hesai_lidar")  # base -> lidar, as a base-referenced entry holds
  x, y, z, w = Rotation.from_matrix(M[:3, :3]).as_quat()
  lidar.update(translation=dict(zip("xyz", M[:3, 3].tolist())), rotation=dict(x=x, y=y, z=z, w=w))
  g["hesai_points_undistorted"].attrs["transform"] = lidar
  del g["tf"]
  p, blob, projected = _blob_and_projection(GrandTour(str(tmp_path))[0])
  np.testing.assert_allclose(p, [0.3, 0.0, 5.0], atol=1e-5)
  assert np.abs(blob - projected).max() <= 1.5


def test_bad_input_names_the_problem(tmp_path):
  _write(tmp_path)
  with pytest.raises(BadSample, match="no group alphasense_left in .*hdr_front"):
    GrandTour(str(tmp_path), cameras=("alphasense_left",))
  with pytest.raises(BadSample, match="no group livox_points_undistorted or livox_undistorted"):
    GrandTour(str(tmp_path), lidar="livox")
  os.remove(os.path.join(tmp_path, MISSION, "images", "hdr_front", "000001.jpeg"))
  with pytest.raises(BadSample, match="missing file .*000001.jpeg"):
    GrandTour(str(tmp_path))[1]


def test_release_without_a_tf_group_uses_each_groups_transform_against_box_base(tmp_path):
  """The layout of the maintainers' exploration notebook (missions 2024-10-01-11-29-55 and
  2024-11-02-17-18-32): no tf group at the mission root, only dlio_tf and cpt7_ie_*_tf; each
  sensor group carries `transform` with base_frame_id box_base and w, x, y, z quaternion keys."""
  data = _write(tmp_path)
  g = zarr.open_group(data, mode="r+")
  for name, T_base_sensor in (("hdr_front", T_BASE_CAM),
                              ("hesai_points_undistorted", T_BASE_LIDAR)):
    M = np.linalg.inv(np.linalg.inv(T_BASE_BOXBASE) @ T_base_sensor)  # T_sensor_boxbase
    x, y, z, w = Rotation.from_matrix(M[:3, :3]).as_quat()
    g[name].attrs["transform"] = {"base_frame_id": "box_base",
                                  "child_frame_id": g[name].attrs["frame_id"],
                                  "translation": dict(zip("xyz", M[:3, 3].tolist())),
                                  "rotation": {"w": w, "x": x, "y": y, "z": z}}
  del g["tf"]
  for name in ("dlio_tf", "cpt7_ie_tc_tf"):
    g.create_group(name)
  for odometry in (None, "anymal_state_odometry"):
    s = GrandTour(str(tmp_path), odometry=odometry)[0]
    p, blob, projected = _blob_and_projection(s)
    # The fixture's robot only translates along x (box_base is base rolled about x): the
    # motion is the same in either frame, so the point lands where the tf table put it.
    np.testing.assert_allclose(p, [0.3, 0.0, 5.0 + (SPEED * 0.02 if odometry is None else 0)],
                               atol=1e-5)
    assert np.abs(blob - projected).max() <= 1.5
