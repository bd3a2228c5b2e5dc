"""Oxford Spires sequences in the release layout (fisheye JPEGs named <sec>.<nsec>, open3d PCD
clouds, a TUM trajectory, a TLS map, the repository's sensor.yaml). Each image shows a bright
blob where a known scan point lies, drawn through OpenCV's fisheye model: after undistortion it
must sit at the pinhole projection of that point by the sample's own pose and intrinsics."""

import os
import pickle

import numpy as np
import pytest
import yaml
from PIL import Image
from scipy.spatial.transform import Rotation

from drs_vpt_jax.data.readers.oxford_spires import OxfordSpires, _coarsest
from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.sources import make_source
from drs_vpt_jax.utils.o3d import import_open3d
from projection import brightest, pixel

cv2 = pytest.importorskip("cv2")
SEQ = "2024-03-12-keble-college-02"
HW = (108, 144)  # 1080 x 1440 in the release
K = np.array([[100.0, 0, 72.0], [0, 100.0, 54.0], [0, 0, 1]])
D = np.array([-0.04, -0.002, 0.003, -0.002])
T0 = 1710338123_000000000
R_CAM_LIDAR = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])  # lidar x forward, z up
T_CAM_LIDAR = np.eye(4)
T_CAM_LIDAR[:3, :3], T_CAM_LIDAR[:3, 3] = R_CAM_LIDAR, (0.0, -0.08, -0.05)
T_BASE_LIDAR = np.eye(4)
T_BASE_LIDAR[:3, :3], T_BASE_LIDAR[:3, 3] = np.diag([-1.0, -1, 1]), (0, 0, 0.124)  # yaw 180
T_CAM_BASE = T_CAM_LIDAR @ np.linalg.inv(T_BASE_LIDAR)
POINT_CAM = np.array([0.8, -0.4, 5.0])  # off-centre: the fisheye model matters


def _vec(T):
  return [*T[:3, 3].tolist(), *Rotation.from_matrix(T[:3, :3]).as_quat().tolist()]


def _stamp(t):
  return f"{t // 10**9}.{t % 10**9:09d}"


def _apply(T, p):
  return np.asarray(p) @ T[:3, :3].T + T[:3, 3]


def _T_map_base(t_ns):
  """The rig's continuous trajectory (base -> map): 60 deg/s of yaw, 10 m/s along map x."""
  dt = (t_ns - T0) / 1e9
  T = np.eye(4)
  T[:3, :3] = Rotation.from_euler("z", 40 + 60 * dt, degrees=True).as_matrix()
  T[:3, 3] = (520.0 + 10.0 * dt, 310.0, 12.0)
  return T


def _image_time(k):
  return T0 + k * 50_000_000


def _write(root, images=6):
  """sensor.yaml, cam0 images at 20 Hz (blob at POINT_CAM in images 0, 2, 4, whose clouds
  exist; blob of the map point in 1, 3, 5), clouds at 10 Hz plus one with no image,
  gt-tum poses 20 ms after every image, and a map holding the map point and a far one."""
  o3d = import_open3d()
  seq = os.path.join(root, "sequences", SEQ)
  for d in ("raw/cam0", "processed/vilens-slam/undist-clouds", "processed/trajectory"):
    os.makedirs(os.path.join(seq, d))
  cam = dict(label="cam_front", topic="/alphasense_driver_ros/cam0/debayered/image/compressed",
             T_cam_lidar_t_xyz_q_xyzw=_vec(T_CAM_LIDAR), intrinsics=[100.0, 100.0, 72.0, 54.0],
             extra_params=D.tolist(), image_height=HW[0], image_width=HW[1])
  yaml.safe_dump({"sensor": {"cameras": [cam], "camera_model": "OPENCV_FISHEYE",
                             "camera_fov": 160.0, "max_time_diff_camera_and_pose": 0.025,
                             "T_base_lidar_t_xyz_q_xyzw": _vec(T_BASE_LIDAR)}},
                 open(os.path.join(root, "sensor.yaml"), "w"))
  rng = np.random.default_rng(0)
  map_point = _apply(_T_map_base(_image_time(1)) @ np.linalg.inv(T_CAM_BASE), POINT_CAM)
  tum = ["# timestamp tx ty tz qx qy qz qw"]
  for k in range(images):
    t = _image_time(k)
    p_cam = POINT_CAM if k % 2 == 0 else _apply(T_CAM_BASE @ np.linalg.inv(_T_map_base(t)),
                                                map_point)
    uv = cv2.fisheye.projectPoints(p_cam.reshape(1, 1, 3), np.zeros(3), np.zeros(3), K, D)[0]
    u, v = np.round(uv.reshape(2)).astype(int)
    image = rng.integers(0, 60, (*HW, 3), np.uint8)
    image[v - 2:v + 3, u - 2:u + 3] = 255
    Image.fromarray(image).save(os.path.join(seq, "raw", "cam0", f"{_stamp(t)}.jpg"), quality=98)
    # gt poses 20 ms after each image (1.2 deg, 0.2 m on): the reader interpolates back
    tum.append(" ".join([_stamp(t + 20_000_000), *map(str, _vec(_T_map_base(t + 20_000_000)))]))
  open(os.path.join(seq, "processed", "trajectory", "gt-tum.txt"), "w").write("\n".join(tum))
  for t in [T0 + k * 100_000_000 for k in range(images // 2)] + [T0 + 2 * 10**9]:
    cloud = o3d.geometry.PointCloud()
    base = np.vstack([_apply(np.linalg.inv(T_CAM_BASE), POINT_CAM), rng.uniform(-10, 10, (30, 3))])
    cloud.points = o3d.utility.Vector3dVector(base)
    o3d.io.write_point_cloud(os.path.join(seq, "processed", "vilens-slam", "undist-clouds",
                                          f"cloud_{t // 10**9}_{t % 10**9:09d}.pcd"), cloud)
  os.makedirs(os.path.join(root, "ground_truth_map", "keble-college"))
  tls = o3d.geometry.PointCloud()
  tls.points = o3d.utility.Vector3dVector(np.vstack([map_point, map_point + 200.0,
                                                     map_point + rng.uniform(-5, 5, (40, 3))]))
  o3d.io.write_point_cloud(os.path.join(root, "ground_truth_map", "keble-college",
                                        "merged-cloud-1cm.pcd"), tls)
  return seq


def _blob_and_projection(sample, point):
  """(brightest pixel of the sample's image, pinhole projection of point by the sample)."""
  return brightest(sample), pixel(sample, point)


def test_sweep_point_lands_on_its_blob_after_undistortion(tmp_path):
  _write(tmp_path)
  ds = OxfordSpires(str(tmp_path), str(tmp_path / "sensor.yaml"))
  assert len(ds) == 3 and ds.skipped == {"no cam0 image within 25 ms": 1}
  for s in ds:
    assert s.images.shape == (1, *HW, 3) and s.intrinsics[0, 0, 0] < K[0, 0]  # pinhole, wider
    np.testing.assert_allclose(_apply(s.T_cam0_scan.astype(np.float64), s.points[0]), POINT_CAM,
                               atol=1e-4)
    blob, projected = _blob_and_projection(s, s.points[0].astype(np.float64))
    assert np.abs(blob - projected).max() <= 1.5, (blob, projected)
  assert ds[1].frames == (f"cam0/{T0 + 100_000_000}",)
  cropped = OxfordSpires(str(tmp_path), str(tmp_path / "sensor.yaml"), frustum_margin=0.0)[0]
  want = (ds[0].points @ ds[0].T_cam0_scan[:3, :3].T + ds[0].T_cam0_scan[:3, 3])[:, 2] > 0.1
  assert 1 <= len(cropped.points) < want.sum() < len(ds[0].points)  # in front, in the image
  np.testing.assert_array_equal(cropped.points[0], ds[0].points[0])


def test_map_crop_point_lands_on_its_blob(tmp_path):
  _write(tmp_path)
  spec = {"kind": "oxford_spires", "root": str(tmp_path), "calibration": str(tmp_path / "sensor.yaml"),
          "mode": "map", "stride": 1, "crop_radius": 30.0, "cache_dir": str(tmp_path / "cache")}
  ds = make_source(spec)
  assert len(ds) == 6 and not ds.skipped
  s = ds[1]  # the blob of the map point is in the odd images
  assert len(s.points) == 41 and s.scan_id == f"{SEQ}/map"  # the point 346 m away is cropped
  blob, projected = _blob_and_projection(s, s.points[np.argmin(np.abs(s.points - _apply(
      _T_map_base(_image_time(1)) @ np.linalg.inv(T_CAM_BASE), POINT_CAM)).sum(1))].astype(np.float64))
  assert np.abs(blob - projected).max() <= 1.5, (blob, projected)
  assert os.listdir(tmp_path / "cache") and len(make_source(spec)[3].points) == 41  # cached map
  assert "_memo" in vars(ds) and "_memo" not in vars(pickle.loads(pickle.dumps(ds)))  # workers
  assert _coarsest(["merged-cloud-1cm.pcd", "merged-cloud-5cm.pcd"], 0.05) == "merged-cloud-5cm.pcd"
  assert _coarsest(["merged-cloud-1cm.pcd", "merged-cloud-5cm.pcd"], 0.02) == "merged-cloud-1cm.pcd"


def test_bad_input_names_the_problem(tmp_path):
  seq = _write(tmp_path)
  calib = str(tmp_path / "sensor.yaml")
  with pytest.raises(BadSample, match=r"camera\(s\) \['cam2'\] not in .*sensor.yaml"):
    OxfordSpires(str(tmp_path), calib, cameras=("cam2",))
  cloud = os.path.join(seq, "processed", "vilens-slam", "undist-clouds", f"cloud_{T0 // 10**9}_000000000.pcd")
  for cut, message in [(250, "truncated"), (120, "no complete .pcd header")]:
    open(cloud, "r+b").truncate(cut)  # in the data; inside the header (open3d reads garbage)
    with pytest.raises(BadSample, match=message):
      OxfordSpires(str(tmp_path), calib)[0]
  os.remove(os.path.join(seq, "processed", "trajectory", "gt-tum.txt"))
  with pytest.raises(BadSample, match="missing file .*gt-tum.txt"):
    OxfordSpires(str(tmp_path), calib, mode="map")
  text = open(calib).read().replace("OPENCV_FISHEYE", "OPENCV")
  open(calib, "w").write(text)
  with pytest.raises(BadSample, match="expected OPENCV_FISHEYE"):
    OxfordSpires(str(tmp_path), calib)
