"""ScanNet++ scenes in the release layout: the DSLR COLMAP model (OPENCV_FISHEYE, text), fisheye
JPEGs with a mark drawn through OpenCV's fisheye model, nerfstudio/transforms.json with an
is_bad frame, the laser point cloud and the mesh (PLY, open3d), a split file."""

import json
import os

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from colmap_text import write_model
from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.readers.scannetpp import ScanNetPP
from drs_vpt_jax.data.sources import make_source
from drs_vpt_jax.utils.o3d import import_open3d
from projection import brightest, pixel

cv2 = pytest.importorskip("cv2")
pytest.importorskip("pycolmap")
SCENE = "0a5c013435"
HW = (80, 120)
PARAMS = [70.0, 70.0, 60.0, 40.0, -0.03, 0.004, -0.002, 0.001]  # fx fy cx cy k1..k4
MARK = np.array([0.5, 0.3, 3.0])  # on the wall z = 3 of the mesh


def _pose(i):
  R = Rotation.from_euler("y", 4.0 * i, degrees=True).as_matrix()
  return R, -R @ np.array([0.2 * i, 0.0, 0.0])


def write_scene(root, images=4, bad=("DSC00002.JPG",)):
  dslr = os.path.join(root, "data", SCENE, "dslr")
  names = [f"DSC{i:05d}.JPG" for i in range(images)]
  x, y = np.meshgrid(np.linspace(-2, 2, 9), np.linspace(-1.5, 1.5, 7))
  wall = np.c_[x.ravel(), y.ravel(), np.full(x.size, 3.0)]
  write_model(os.path.join(dslr, "colmap"), HW, PARAMS, [_pose(i) for i in range(images)], names,
              wall, model="OPENCV_FISHEYE")
  os.makedirs(os.path.join(dslr, "resized_images"))
  K, D = np.array([[70.0, 0, 60.0], [0, 70.0, 40.0], [0, 0, 1]]), np.array(PARAMS[4:])
  for i, name in enumerate(names):
    R, t = _pose(i)
    uv = cv2.fisheye.projectPoints((R @ MARK + t).reshape(1, 1, 3), np.zeros(3), np.zeros(3), K,
                                   D)[0].reshape(2)
    u, v = np.round(uv).astype(int)
    image = np.full((*HW, 3), 40, np.uint8)
    image[v - 2:v + 3, u - 2:u + 3] = 255
    Image.fromarray(image).save(os.path.join(dslr, "resized_images", name), quality=98)
  os.makedirs(os.path.join(dslr, "nerfstudio"))
  json.dump({"camera_model": "OPENCV_FISHEYE", "frames": [
      {"file_path": n, "transform_matrix": np.eye(4).tolist(), "is_bad": n in bad} for n in names],
      "test_frames": []}, open(os.path.join(dslr, "nerfstudio", "transforms.json"), "w"))
  o3d = import_open3d()
  scans = os.path.join(root, "data", SCENE, "scans")
  os.makedirs(scans)
  o3d.io.write_point_cloud(os.path.join(scans, "pc_aligned.ply"), o3d.geometry.PointCloud(
      o3d.utility.Vector3dVector(np.vstack([MARK, wall]))))
  box = o3d.geometry.TriangleMesh.create_box(10.0, 10.0, 0.1).translate((-5.0, -5.0, 3.0))
  o3d.io.write_triangle_mesh(os.path.join(scans, "mesh_aligned_0.05.ply"), box)
  os.makedirs(os.path.join(root, "splits"))
  open(os.path.join(root, "splits", "nvs_sem_train.txt"), "w").write(f"{SCENE}\n")
  return root


def test_mark_lands_on_its_blob_and_the_mesh_depth(tmp_path):
  write_scene(tmp_path)
  ds = ScanNetPP(str(tmp_path), split="nvs_sem_train", voxel=0.01, cache_dir=str(tmp_path / "c"))
  assert len(ds) == 3 and ds.skipped == {"frames flagged is_bad": 1}
  for s in ds:
    assert s.is_metric and s.images.shape == (1, *HW, 3)
    mark = s.points[np.argmin(np.linalg.norm(s.points - MARK, axis=1))]
    np.testing.assert_allclose(mark, MARK, atol=1e-5)
    blob, projected = brightest(s), pixel(s, mark)
    assert np.abs(blob - projected).max() <= 1.5, (s.frames, blob, projected)
    u, v = np.round(projected).astype(int)
    z = (s.T_cam0_scan[:3, :3].astype(np.float64) @ MARK + s.T_cam0_scan[:3, 3])[2]
    assert abs(s.depth[0, v, u] - z) < 0.02  # rendered from the mesh at the pinhole camera
  assert "DSC00002.JPG" not in {s.frames[0] for s in ds}


def test_views_and_bad_input(tmp_path):
  write_scene(tmp_path)
  s = make_source({"kind": "scannetpp", "root": str(tmp_path), "num_views": 2, "depth": False,
                   "cache_dir": str(tmp_path / "c")})[0]
  assert s.num_views == 2 and s.depth is None
  os.remove(os.path.join(tmp_path, "data", SCENE, "scans", "mesh_aligned_0.05.ply"))
  with pytest.raises(BadSample, match="missing file .*mesh_aligned_0.05.ply"):
    ScanNetPP(str(tmp_path), cache_dir=str(tmp_path / "c"))[0]
  with pytest.raises(BadSample, match="missing file .*splits/nvs_test.txt"):
    ScanNetPP(str(tmp_path), split="nvs_test")
