"""nuScenes reader on a tiny on-disk fixture in the real v1.0 layout (JSON tables, 5-column
.pcd.bin sweeps, JPEG keyframes) with known geometry: static world points seen from a moving,
turning vehicle whose camera and LiDAR have realistic, non-trivial calibrations."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from drs_vpt_jax.data.readers.nuscenes import NuScenes, nuscenes_pose, quat_wxyz_to_matrix
from drs_vpt_jax.data.sample import BadSample

VERSION = "v1.0-test"
H, W = 90, 160
K = np.array([[126.6, 0.0, 81.6], [0.0, 126.6, 49.2], [0.0, 0.0, 1.0]])  # 1600x900 K / 10
T0 = 1533151603500000  # microseconds
# CAM_FRONT -> ego: camera z (forward) -> ego x, camera x (right) -> ego -y, camera y (down) ->
# ego -z, i.e. w, x, y, z = (0.5, -0.5, 0.5, -0.5), plus a small mounting error.
R_EGO_CAM_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
R_EGO_CAM = R_EGO_CAM_BASE @ Rotation.from_euler("xyz", [0.01, -0.02, 0.015]).as_matrix()
T_EGO_CAM_XYZ = [1.70, 0.016, 1.51]
R_EGO_LIDAR = Rotation.from_euler("ZYX", [-np.pi / 2 + 0.01, 0.005, -0.004]).as_matrix()
T_EGO_LIDAR_XYZ = [0.94, 0.0, 1.84]
EGO_BOX_IN = [(0.3, -1.0, -1.5), (-0.7, 2.5, -1.6), (0.0, 0.0, -1.8)]  # intensity 900
EGO_BOX_OUT = [(0.9, 0.5, -1.5), (0.5, 2.8, -1.5)]  # just outside: intensity 950, 951
N_LIDAR = 9  # scene 1 LIDAR_TOP chain: keyframes at 0, 4, 8, sweeps between


def wxyz(R: np.ndarray) -> list[float]:
  x, y, z, w = Rotation.from_matrix(R).as_quat()  # scipy is scalar-last
  return [float(w), float(x), float(y), float(z)]


def pose(R, t) -> np.ndarray:
  T = np.eye(4)
  T[:3, :3], T[:3, 3] = R, t
  return T


def ego(tau: float) -> np.ndarray:
  """Vehicle -> world at tau seconds: driving ~5 m/s while turning left at 0.2 rad/s."""
  R = Rotation.from_euler("ZYX", [1.2 + 0.2 * tau, 0.01, -0.003]).as_matrix()
  return pose(R, [600.0 + 5.0 * tau, 1600.0 + 1.0 * tau, 0.05 * tau])


def T_world_cam(tau):
  return ego(tau) @ pose(R_EGO_CAM, T_EGO_CAM_XYZ)


def T_world_lidar(tau):
  return ego(tau) @ pose(R_EGO_LIDAR, T_EGO_LIDAR_XYZ)


def apply(T, p):
  return p @ T[:3, :3].T + T[:3, 3]


def project(T_cam_world, p):
  x = apply(T_cam_world, p) @ K.T
  return x[:, :2] / x[:, 2:], x[:, 2]


def lidar_tau(j):
  return 0.125 * j


def cam_tau(k):
  return 0.5 * k + 0.03  # the camera fires a little after the LiDAR keyframe


def world_points(n: int = 24) -> np.ndarray:
  """Static points 12-40 m ahead that project inside all three keyframe images."""
  rng = np.random.default_rng(0)
  z = rng.uniform(12, 40, 400)
  cam = np.stack([rng.uniform(-0.4, 0.4, 400) * z, rng.uniform(-0.2, 0.25, 400) * z, z], 1)
  pw = apply(T_world_cam(cam_tau(0)), cam)
  ok = np.ones(len(pw), bool)
  for k in range(3):
    uv, depth = project(np.linalg.inv(T_world_cam(cam_tau(k))), pw)
    ok &= (depth > 1) & (uv[:, 0] > 3) & (uv[:, 0] < W - 4) & (uv[:, 1] > 3) & (uv[:, 1] < H - 4)
  assert ok.sum() >= n
  return pw[ok][:n]


def write_bin(path, xyz, intensity):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  ring = np.full(len(xyz), 31.0)  # 5th column, must not be read as intensity
  np.column_stack([xyz, intensity, ring]).astype(np.float32).tofile(path)


def write_jpeg(path, uv):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  img = np.zeros((H, W, 3), np.uint8)
  for u, v in np.rint(uv).astype(int):
    img[v - 1:v + 2, u - 1:u + 2] = 255
  Image.fromarray(img).save(path, quality=95)


def sd_record(token, sample, cal, tau, filename, key, prev="", next_="", hw=(0, 0)):
  fmt = "jpg" if filename.endswith(".jpg") else "pcd"
  return dict(token=token, sample_token=sample, ego_pose_token="ep_" + token,
              calibrated_sensor_token=cal, timestamp=int(T0 + tau * 1e6), fileformat=fmt,
              is_key_frame=key, height=hw[0], width=hw[1], filename=filename, prev=prev,
              next=next_)


def build(root) -> dict:
  """Write the fixture under root; returns what the tests compare against."""
  root = str(root)
  pw = world_points()
  ego_in, ego_out = np.array(EGO_BOX_IN), np.array(EGO_BOX_OUT)
  sds, poses = [], {}
  # Scene 1, LIDAR_TOP chain: every sweep holds the world points in its own LiDAR frame
  # (intensity 1000 j + point index), ego-box points and two points just outside the box.
  for j in range(N_LIDAR):
    key = j % 4 == 0
    name = f"{'samples' if key else 'sweeps'}/LIDAR_TOP/n008_LIDAR_TOP_{j}.pcd.bin"
    xyz = np.concatenate([apply(np.linalg.inv(T_world_lidar(lidar_tau(j))), pw), ego_in, ego_out])
    inten = 1000 * j + np.concatenate([np.arange(len(pw)), [900] * 3, [950, 951]])
    write_bin(os.path.join(root, name), xyz, inten)
    sds.append(sd_record(f"lid{j}", f"s{min(2, (j + 2) // 4)}", "cal_lidar", lidar_tau(j), name,
                         key, f"lid{j - 1}" if j else "", f"lid{j + 1}" if j < N_LIDAR - 1 else ""))
    poses["lid" + str(j)] = (ego(lidar_tau(j)), lidar_tau(j))
  # CAM_FRONT: keyframe images drawn with the points; non-key frames and a CAM_BACK keyframe
  # have no files, so reading them by mistake fails.
  uvs = []
  for k in range(3):
    uv, _ = project(np.linalg.inv(T_world_cam(cam_tau(k))), pw)
    uvs.append(uv)
    name = f"samples/CAM_FRONT/n008_CAM_FRONT_{k}.jpg"
    write_jpeg(os.path.join(root, name), uv)
    sds.append(sd_record(f"cam{k}", f"s{k}", "cal_cam", cam_tau(k), name, True,
                         f"camx{k - 1}" if k else "", f"camx{k}" if k < 2 else "", (H, W)))
    poses[f"cam{k}"] = (ego(cam_tau(k)), cam_tau(k))
    if k < 2:
      sds.append(sd_record(f"camx{k}", f"s{k}", "cal_cam", cam_tau(k) + 0.25,
                           f"sweeps/CAM_FRONT/n008_CAM_FRONT_x{k}.jpg", False, f"cam{k}",
                           f"cam{k + 1}", (H, W)))
      poses[f"camx{k}"] = (ego(cam_tau(k) + 0.25), cam_tau(k) + 0.25)
  sds.append(sd_record("camback0", "s0", "cal_back", cam_tau(0), "samples/CAM_BACK/none.jpg",
                       True, hw=(H, W)))
  poses["camback0"] = (ego(cam_tau(0)), cam_tau(0))
  # Scene 2 (night): one sample, one LiDAR keyframe, one image.
  sds.append(sd_record("nlid", "n0", "cal_lidar", 5.0, "samples/LIDAR_TOP/night.pcd.bin", True))
  write_bin(os.path.join(root, "samples/LIDAR_TOP/night.pcd.bin"),
            apply(np.linalg.inv(T_world_lidar(5.0)), pw), np.arange(len(pw)))
  sds.append(sd_record("ncam", "n0", "cal_cam", 5.01, "samples/CAM_FRONT/night.jpg", True,
                       hw=(H, W)))
  write_jpeg(os.path.join(root, "samples/CAM_FRONT/night.jpg"), np.zeros((0, 2)))
  poses["nlid"], poses["ncam"] = (ego(5.0), 5.0), (ego(5.01), 5.01)

  cal = lambda tok, sensor, R, t, Kc: dict(token=tok, sensor_token=sensor, translation=list(t),
                                           rotation=wxyz(R), camera_intrinsic=Kc)
  samples = [dict(token=f"s{k}", scene_token="sc1", timestamp=int(T0 + 0.5 * k * 1e6),
                  prev=f"s{k - 1}" if k else "", next=f"s{k + 1}" if k < 2 else "")
             for k in range(3)]
  samples.append(dict(token="n0", scene_token="sc2", timestamp=int(T0 + 5e6), prev="", next=""))
  tables = dict(
      scene=[dict(token="sc1", name="scene-0001", description="Turn left, peds, day",
                  log_token="log1", nbr_samples=3, first_sample_token="s0",
                  last_sample_token="s2"),
             dict(token="sc2", name="scene-1077", description="NIGHT, parking lot",
                  log_token="log1", nbr_samples=1, first_sample_token="n0",
                  last_sample_token="n0")],
      sample=samples,
      sample_data=sds,
      calibrated_sensor=[cal("cal_cam", "sen_cam", R_EGO_CAM, T_EGO_CAM_XYZ, K.tolist()),
                         cal("cal_lidar", "sen_lidar", R_EGO_LIDAR, T_EGO_LIDAR_XYZ, []),
                         cal("cal_back", "sen_back", R_EGO_CAM, [-1.0, 0.0, 1.5], K.tolist())],
      ego_pose=[dict(token="ep_" + tok, timestamp=int(T0 + tau * 1e6),
                     translation=T[:3, 3].tolist(), rotation=wxyz(T[:3, :3]))
                for tok, (T, tau) in poses.items()],
      sensor=[dict(token="sen_cam", channel="CAM_FRONT", modality="camera"),
              dict(token="sen_lidar", channel="LIDAR_TOP", modality="lidar"),
              dict(token="sen_back", channel="CAM_BACK", modality="camera")],
      log=[dict(token="log1", logfile="n008-2018-08-01", vehicle="n008",
                date_captured="2018-08-01", location="boston-seaport")])
  os.makedirs(os.path.join(root, VERSION))
  for name, rows in tables.items():
    with open(os.path.join(root, VERSION, f"{name}.json"), "w") as f:
      json.dump(rows, f)
  return dict(root=root, pw=pw, uvs=uvs)


@pytest.fixture
def fx(tmp_path):
  return build(tmp_path / "nuscenes")


def split(s):
  """(sweep index j, point index) of every output point, from the fixture's intensity code."""
  code = np.rint(s.intensity).astype(int)
  return code // 1000, code % 1000


def test_index_night_and_sample_fields(fx):
  ds = NuScenes(fx["root"])
  assert len(ds) == 3 and len(NuScenes(fx["root"], exclude_night=False)) == 4
  s = ds[1]
  assert s.images.shape == (1, H, W, 3) and s.images.dtype == np.uint8
  np.testing.assert_allclose(s.intrinsics[0], K, rtol=1e-6)
  np.testing.assert_array_equal(s.T_cam0_cami, np.eye(4)[None])
  assert (s.dataset, s.scene, s.frames, s.scan_id, s.is_metric) == (
      "nuscenes", "scene-0001", ("cam1",), "lid4", True)
  assert s.points.dtype == np.float32 and s.intensity.shape == (len(s.points),)
  night = NuScenes(fx["root"], exclude_night=False)[3]
  assert (night.scene, night.frames, night.scan_id) == ("scene-1077", ("ncam",), "nlid")


def test_ground_truth_projects_onto_fixture_pixels(fx):
  ds = NuScenes(fx["root"], accumulate=0)
  for k in range(3):
    s = ds[k]
    j, idx = split(s)
    assert set(j) == {4 * k}
    world = idx < 900
    uv, depth = project(s.T_cam0_scan.astype(np.float64), s.points[world].astype(np.float64))
    assert np.all(depth > 0)
    err = np.linalg.norm(uv - fx["uvs"][k][idx[world]], axis=1)
    assert err.max() < 0.5, err.max()
    u, v = np.rint(uv).astype(int).T  # the image is read right way round: dots are there
    assert np.all(s.images[0, v, u].mean(-1) > 128)


@pytest.mark.parametrize("accumulate, skip, expected", [
    (2, 2, [{0, 2, 4}, {0, 2, 4, 6, 8}, {4, 6, 8}]),  # chain ends clip the first and last
    (3, 4, [{0, 4, 8}, {0, 4, 8}, {0, 4, 8}]),  # the protocol's defaults
    (1, 1, [{0, 1}, {3, 4, 5}, {7, 8}]),
])
def test_sweeps_aggregate_onto_same_world_points(fx, accumulate, skip, expected):
  ds = NuScenes(fx["root"], accumulate=accumulate, skip=skip)
  for k in range(3):
    s = ds[k]
    j, idx = split(s)
    assert set(j) == expected[k]
    world = idx < 900
    want = apply(np.linalg.inv(T_world_lidar(lidar_tau(4 * k))), fx["pw"][idx[world]])
    assert np.abs(s.points[world] - want).max() < 1e-4
    assert len(s.points) == len(expected[k]) * (len(fx["pw"]) + len(EGO_BOX_OUT))


def test_ego_box_removal(fx):
  _, idx = split(NuScenes(fx["root"], accumulate=1, skip=2)[1])
  assert 900 not in idx and np.sum(idx == 950) == 3 and np.sum(idx == 951) == 3
  _, idx = split(NuScenes(fx["root"], accumulate=0, ego_box=(1.0, 3.0))[0])
  assert not np.any(idx >= 900)
  _, idx = split(NuScenes(fx["root"], accumulate=0, ego_box=None)[0])
  assert np.sum(idx == 900) == 3


def test_quaternions_are_read_w_first(fx):
  c = np.sqrt(0.5)
  np.testing.assert_allclose(quat_wxyz_to_matrix([c, 0, 0, c]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
  # Read as x, y, z, w, the same numbers would be a 90 degree turn about x.
  as_xyzw = Rotation.from_quat([c, 0, 0, c]).as_matrix()  # scipy reads scalar-last
  assert not np.allclose(quat_wxyz_to_matrix([c, 0, 0, c]), as_xyzw)
  T = nuscenes_pose(dict(translation=[1.7, 0.0, 1.5], rotation=[0.5, -0.5, 0.5, -0.5]))
  np.testing.assert_allclose(T[:3, :3], R_EGO_CAM_BASE, atol=1e-12)  # camera z -> ego x
  np.testing.assert_allclose(T[:3, 3], [1.7, 0.0, 1.5])
  np.testing.assert_allclose(quat_wxyz_to_matrix([2 * c, 0, 0, 2 * c]),  # normalised
                             quat_wxyz_to_matrix([c, 0, 0, c]))
  # End to end: the fixture's calibrations and ego poses were written w-first.
  s = NuScenes(fx["root"], accumulate=0)[0]
  want = np.linalg.inv(T_world_cam(cam_tau(0))) @ T_world_lidar(0.0)
  np.testing.assert_allclose(s.T_cam0_scan, want, atol=1e-5)


def test_missing_table(fx):
  path = os.path.join(fx["root"], VERSION, "sample_data.json")
  os.remove(path)
  with pytest.raises(BadSample, match=f"nuscenes.*{path}"):
    NuScenes(fx["root"])


def test_missing_sweep_and_image(fx):
  sweep = os.path.join(fx["root"], "sweeps/LIDAR_TOP/n008_LIDAR_TOP_2.pcd.bin")
  os.remove(sweep)
  ds = NuScenes(fx["root"], accumulate=2, skip=2)
  with pytest.raises(BadSample, match=f"nuscenes.*{sweep}"):
    ds[0]
  image = os.path.join(fx["root"], "samples/CAM_FRONT/n008_CAM_FRONT_2.jpg")
  os.remove(image)
  with pytest.raises(BadSample, match=f"nuscenes.*{image}"):
    ds[2]


def test_truncated_bin(fx):
  path = os.path.join(fx["root"], "samples/LIDAR_TOP/n008_LIDAR_TOP_4.pcd.bin")
  with open(path, "ab") as f:
    f.write(np.zeros(2, np.float32).tobytes())
  with pytest.raises(BadSample, match=f"{path}.*multiple of 5"):
    NuScenes(fx["root"], accumulate=0)[1]


def test_empty_after_filter(fx):
  path = os.path.join(fx["root"], "samples/LIDAR_TOP/n008_LIDAR_TOP_0.pcd.bin")
  write_bin(path, np.array(EGO_BOX_IN), np.full(3, 900.0))
  with pytest.raises(BadSample, match=f"{path}.*empty"):
    NuScenes(fx["root"], accumulate=0)[0]


def test_dangling_link_fails_only_its_sample(fx):
  path = os.path.join(fx["root"], VERSION, "sample_data.json")
  rows = json.load(open(path))
  next(r for r in rows if r["token"] == "lid5")["next"] = "no-such-token"
  json.dump(rows, open(path, "w"))
  ds = NuScenes(fx["root"], accumulate=2, skip=1)
  assert len(ds[0].points) and len(ds[2].points)  # lid0 and lid8 never reach the bad link
  with pytest.raises(BadSample, match="no-such-token"):
    ds[1]
