"""MegaDepth scenes as d2-net's undistortion leaves them: a COLMAP text model (cameras, images
with world-to-camera qw qx qy qz tx ty tz and their 2D observations, points3D with tracks),
read through pycolmap, images, and h5 depth maps (dataset "depth") written with h5py."""

import os

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from drs_vpt_jax.data.readers.megadepth import MegaDepth
from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.sources import make_source
from colmap_text import write_model

h5py = pytest.importorskip("h5py")
pytest.importorskip("pycolmap")
SCENE = "0015"
HW = (160, 200)  # float32 depth of this size is 128 kB: above d2-net's 100 kB mask rule
K = np.array([[150.0, 0, 99.5], [0, 150.0, 79.5], [0, 0, 1]])


def _pose(i):
  """world -> camera of image i: cameras along world x, yawed a little, looking along +z."""
  R = Rotation.from_euler("y", -4.0 * i, degrees=True).as_matrix()
  centre = np.array([0.4 * i, 0.0, 0.0])
  return R, -R @ centre


def _points():
  """SfM points on a wall 6 units ahead (SfM scale), and one far to the side nobody sees."""
  x, y = np.meshgrid(np.linspace(-2, 3, 6), np.linspace(-1.5, 1.5, 4))
  return np.vstack([np.c_[x.ravel(), y.ravel(), np.full(x.size, 6.0)], [[80.0, 0.0, 6.0]]])


def write_scene(root, images=3, camera="PINHOLE", mask_image=None):
  sfm = os.path.join(root, "Undistorted_SfM", SCENE)
  os.makedirs(os.path.join(sfm, "images"))
  depths = os.path.join(root, "MegaDepth_v1", SCENE, "dense0", "depths")
  os.makedirs(depths)
  params = [150, 150, 99.5, 79.5] if camera == "PINHOLE" else [150, 99.5, 79.5, 0.01]
  names = [f"{i:04d}_img.jpg" for i in range(images)]
  write_model(os.path.join(sfm, "sparse"), HW, params, [_pose(i) for i in range(images)], names,
              _points(), model=camera)
  rng = np.random.default_rng(0)
  for i, name in enumerate(names):
    image = rng.integers(0, 255, (*HW, 3), np.uint8)
    Image.fromarray(image).save(os.path.join(sfm, "images", name))
    depth = 6.0 * np.ones(HW, np.float32)
    depth[:10] = 0.0
    with h5py.File(os.path.join(depths, f"{i:04d}_img.h5"), "w") as f:
      f["depth"] = depth if i != mask_image else np.ones((40, 50), np.float32)
  return root


def _project(T_cam_scan, K_view, x):
  p = T_cam_scan[:3, :3].astype(np.float64) @ x + T_cam_scan[:3, 3]
  uv = K_view.astype(np.float64) @ p
  return uv[:2] / uv[2]


def test_sfm_points_project_onto_their_observations(tmp_path):
  write_scene(tmp_path)
  ds = MegaDepth(str(tmp_path))
  assert len(ds) == 3
  s = ds[1]
  assert not s.is_metric and s.frames == ("0001_img.jpg",) and s.images.shape == (1, *HW, 3)
  np.testing.assert_allclose(s.intrinsics[0], K)
  X = _points()
  R, t = _pose(1)
  for x in s.points.astype(np.float64):  # every scan point is a point this image observes
    cam = R @ x + t
    assert cam[2] > 0
    np.testing.assert_allclose(_project(s.T_cam0_scan, s.intrinsics[0], x),
                               cam[:2] / cam[2] * 150.0 + [99.5, 79.5], atol=1e-3)
  assert len(s.points) < len(X) and not np.any(np.all(np.isclose(s.points, X[-1]), 1))
  assert s.depth.shape == (1, *HW) and s.depth[0, 0, 0] == 0 and s.depth[0, -1, -1] > 0


def test_views_compose_and_mask_files_are_skipped(tmp_path):
  write_scene(tmp_path, mask_image=2)
  ds = make_source({"kind": "megadepth", "root": str(tmp_path), "num_views": 3})
  s = ds[0]
  assert s.frames[0] == "0000_img.jpg" and len(set(s.frames)) == 3
  for v, name in enumerate(s.frames):
    i = int(name[:4])
    R, t = _pose(i)
    T_cam_scan = np.linalg.inv(s.T_cam0_cami[v].astype(np.float64)) @ s.T_cam0_scan
    x = s.points[0].astype(np.float64)
    cam = R @ x + t
    np.testing.assert_allclose(_project(T_cam_scan, s.intrinsics[v], x),
                               cam[:2] / cam[2] * 150.0 + [99.5, 79.5], atol=1e-3)
  masked = s.frames.index("0002_img.jpg")
  assert not s.depth[masked].any() and ds.skipped  # the small .h5 is a mask: no depth


def test_bad_input_names_the_problem(tmp_path):
  write_scene(tmp_path / "a", camera="SIMPLE_RADIAL")
  with pytest.raises(BadSample, match="SIMPLE_RADIAL camera; the undistorted"):
    MegaDepth(str(tmp_path / "a"))
  write_scene(tmp_path / "b")
  os.remove(os.path.join(tmp_path, "b", "MegaDepth_v1", SCENE, "dense0", "depths", "0001_img.h5"))
  with pytest.raises(BadSample, match="missing file .*0001_img.h5"):
    MegaDepth(str(tmp_path / "b"))[1]
  with pytest.raises(BadSample, match="no scene with a COLMAP model"):
    MegaDepth(str(tmp_path / "c"))


def test_shared_point_covisibility_equals_brute_force():
  from drs_vpt_jax.data.readers.colmap import SfMModel
  rng = np.random.default_rng(0)
  model = SfMModel.__new__(SfMModel)  # the arrays alone, as a reconstruction leaves them
  model.names, model.xyz = [str(i) for i in range(7)], np.zeros((40, 3))
  model.seen = [set(rng.choice(40, rng.integers(0, 15), replace=False).tolist()) for _ in range(7)]
  brute = [[len(a & b) / max(1, len(a)) for b in model.seen] for a in model.seen]
  np.testing.assert_allclose(model.covisibility(), brute, atol=1e-6)
