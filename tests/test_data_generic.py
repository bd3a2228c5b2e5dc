"""The generic scan + posed images folder."""

import json
import os

import numpy as np
import pytest
from PIL import Image

from drs_vpt_jax.data.readers import generic
from drs_vpt_jax.data.sample import BadSample


def _rot_y(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _folder(root, scan_format=".npy", with_poses=True):
  """A scan in a 'world' frame offset from the scan frame, two posed cameras looking at it."""
  os.makedirs(root, exist_ok=True)
  rng = np.random.default_rng(0)
  T_world_scan = np.eye(4)
  T_world_scan[:3, :3], T_world_scan[:3, 3] = _rot_y(0.3), [1.0, -0.5, 2.0]
  points = rng.uniform(-1, 1, (500, 3)).astype(np.float32)
  if scan_format == ".npy":
    np.save(os.path.join(root, "scan.npy"), np.c_[points, rng.uniform(0, 1, 500)])
  else:
    from drs_vpt_jax.utils.o3d import import_open3d
    o3d = import_open3d()
    o3d.io.write_point_cloud(os.path.join(root, "scan.ply"), o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(points.astype(np.float64))))
  images = []
  for i, yaw in enumerate((0.0, 0.2)):
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3], T_world_cam[:3, 3] = _rot_y(yaw), [1.0 + 0.3 * i, -0.5, -3.0]
    Image.fromarray(np.full((48, 64, 3), 40 * i, np.uint8)).save(os.path.join(root, f"c{i}.png"))
    entry = {"file": f"c{i}.png", "intrinsics": [60.0, 60.0, 31.5, 23.5]}
    if with_poses:
      entry["T_world_cam"] = T_world_cam.tolist()
    images.append(entry)
  json.dump({"scan": "scan" + scan_format, "T_world_scan": T_world_scan.tolist(),
             "images": images}, open(os.path.join(root, "scene.json"), "w"))
  return points, T_world_scan, images


@pytest.mark.parametrize("fmt", [".npy", ".ply"])
def test_sample_maps_scan_onto_the_cameras(tmp_path, fmt):
  points, T_world_scan, images = _folder(str(tmp_path / "a"), fmt)
  s = generic.GenericFolder([str(tmp_path / "a")])[0]
  assert s.images.shape == (2, 48, 64, 3) and s.points.shape == (500, 3)
  assert (s.intensity is not None) == (fmt == ".npy")
  for v in range(2):
    T_world_cam = np.asarray(images[v]["T_world_cam"])
    world = points @ T_world_scan[:3, :3].T + T_world_scan[:3, 3]
    want = (world - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]  # camera-v coordinates
    T_camv_scan = np.linalg.inv(s.T_cam0_cami[v]) @ s.T_cam0_scan
    got = s.points @ T_camv_scan[:3, :3].T + T_camv_scan[:3, 3]
    K = s.intrinsics[v]
    pix = lambda p: p[:, :2] / p[:, 2:] * K[0, 0] + K[:2, 2]
    assert np.abs(pix(got) - pix(want)).max() < 0.5e-2


def test_inputs_without_poses_and_bad_input(tmp_path):
  _folder(str(tmp_path / "b"), with_poses=False)
  x = generic.read_inputs(str(tmp_path / "b"))
  assert x.T_world_cam is None and x.images.shape[0] == 2
  with pytest.raises(BadSample, match="T_world_cam"):
    generic.GenericFolder([str(tmp_path / "b")])[0]
  spec = json.load(open(tmp_path / "b" / "scene.json"))
  spec["images"][1]["intrinsics"] = [0.0, 60.0, 31.5, 23.5]
  json.dump(spec, open(tmp_path / "b" / "scene.json", "w"))
  with pytest.raises(BadSample, match=r"images\[1\].*make no sense"):
    generic.read_inputs(str(tmp_path / "b"))
  os.remove(tmp_path / "b" / "scan.npy")
  with pytest.raises(BadSample, match="scan.npy"):
    generic.read_inputs(str(tmp_path / "b"))
  with pytest.raises(BadSample, match="scene.json"):
    generic.read_inputs(str(tmp_path / "missing"))


def test_root_like_every_other_source(tmp_path):
  """`--source generic --root DIR`: DIR's own scene.json, or one sample per subfolder that
  has one (sorted); a root with neither, or both arguments, is refused by name."""
  from drs_vpt_jax.data.sources import make_source
  for name in ("b", "a"):
    _folder(str(tmp_path / "scenes" / name))
  os.makedirs(tmp_path / "scenes" / "notes")
  source = make_source({"kind": "generic", "root": str(tmp_path / "scenes")})
  assert [os.path.basename(f) for f in source.folders] == ["a", "b"] and source[1].scene == "b"
  one = make_source({"kind": "generic", "root": str(tmp_path / "scenes" / "a")})
  assert len(one) == 1 and one[0].scene == "a"
  with pytest.raises(ValueError, match="holds no scene.json"):
    generic.GenericFolder(root=str(tmp_path / "scenes" / "notes"))
  with pytest.raises(ValueError, match="either folders"):
    generic.GenericFolder([str(tmp_path / "scenes" / "a")], root=str(tmp_path))
  with pytest.raises(ValueError, match="is not a folder"):
    generic.GenericFolder(root=str(tmp_path / "nowhere"))
