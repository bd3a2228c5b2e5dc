"""ETH3D training scenes in the release layout: the undistorted DSLR calibration (COLMAP text,
PINHOLE, names relative to images/), JPEG images, and laser scans (PLY through open3d) each in
its own scanner frame, placed by a MeshLab project's row-major MLMatrix44."""

import os

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from colmap_text import write_model
from drs_vpt_jax.data.readers.eth3d import ETH3D, read_meshlab_project
from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.sources import make_source
from drs_vpt_jax.utils.o3d import import_open3d

pytest.importorskip("pycolmap")
HW = (40, 60)  # 4032 x 6048 in the release
PARAMS = [50.0, 50.0, 29.5, 19.5]
MARK = np.array([0.3, -0.2, 5.0])  # a lone laser point in the COLMAP frame


def _pose(i):
  R = Rotation.from_euler("y", 5.0 * i, degrees=True).as_matrix()
  return R, -R @ np.array([0.3 * i, 0.0, 0.0])


def _scan_to_global(k):
  """M of scan k (scan -> COLMAP frame): the scanner stood elsewhere and turned."""
  M = np.eye(4)
  M[:3, :3] = Rotation.from_euler("zyx", [20 * k + 10, 5, -3], degrees=True).as_matrix()
  M[:3, 3] = (1.0 + k, -0.5, 2.0 * k)
  return M


def write_scene(root, scene="courtyard", images=3, scans="dslr_scan_eval"):
  folder = os.path.join(root, scene)
  names = [f"dslr_images_undistorted/DSC_{286 + i:04d}.JPG" for i in range(images)]
  x, y = np.meshgrid(np.linspace(-3, 3, 13), np.linspace(-2, 2, 9))
  wall = np.c_[x.ravel(), y.ravel(), np.full(x.size, 7.0)]
  write_model(os.path.join(folder, "dslr_calibration_undistorted"), HW, PARAMS,
              [_pose(i) for i in range(images)], names, wall)
  os.makedirs(os.path.join(folder, "images", "dslr_images_undistorted"))
  for name in names:
    Image.fromarray(np.full((*HW, 3), 90, np.uint8)).save(os.path.join(folder, "images", name))
  o3d = import_open3d()
  meshes = []
  os.makedirs(os.path.join(folder, scans))
  for k, part in enumerate([np.vstack([MARK, wall[::2]]), wall[1::2]]):
    M = _scan_to_global(k)
    local = (part - M[:3, 3]) @ M[:3, :3]  # inv(M) applied: the scanner's own frame
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(local))
    o3d.io.write_point_cloud(os.path.join(folder, scans, f"scan{k + 1}.ply"), cloud)
    rows = "\n".join(" ".join(f"{v:.12g}" for v in row) + " " for row in M)
    meshes.append(f' <MLMesh label="scan{k + 1}.ply" filename="scan{k + 1}.ply">\n'
                  f"  <MLMatrix44>\n{rows}\n</MLMatrix44>\n </MLMesh>")
  open(os.path.join(folder, scans, "scan_alignment.mlp"), "w").write(
      "<!DOCTYPE MeshLabDocument>\n<MeshLabProject>\n <MeshGroup>\n" + "\n".join(meshes)
      + "\n </MeshGroup>\n <RasterGroup/>\n</MeshLabProject>\n")
  return folder


def test_laser_point_projects_by_the_colmap_pose(tmp_path):
  folder = write_scene(tmp_path)
  entries = read_meshlab_project(os.path.join(folder, "dslr_scan_eval", "scan_alignment.mlp"))
  np.testing.assert_allclose(entries[1][1], _scan_to_global(1), atol=1e-9)  # row-major
  ds = ETH3D(str(tmp_path), voxel=0.01, cache_dir=str(tmp_path / "cache"))
  assert len(ds) == 3
  s = ds[2]
  assert s.is_metric and s.depth is None and s.frames == ("dslr_images_undistorted/DSC_0288.JPG",)
  mark = s.points[np.argmin(np.linalg.norm(s.points - MARK, axis=1))].astype(np.float64)
  np.testing.assert_allclose(mark, MARK, atol=1e-5)  # moved by M into the COLMAP frame
  np.testing.assert_allclose(s.points[:, 2][np.abs(s.points[:, 2] - 7.0) < 1.0], 7.0, atol=1e-5)
  R, t = _pose(2)
  cam = R @ MARK + t
  p = s.T_cam0_scan[:3, :3].astype(np.float64) @ mark + s.T_cam0_scan[:3, 3]
  uv = s.intrinsics[0].astype(np.float64) @ p
  np.testing.assert_allclose(uv[:2] / uv[2], cam[:2] / cam[2] * 50.0 + [29.5, 19.5], atol=1e-3)
  assert os.listdir(tmp_path / "cache")  # the merged scans are cached


def test_views_and_bad_input(tmp_path):
  write_scene(tmp_path)
  s = make_source({"kind": "eth3d", "root": str(tmp_path), "num_views": 3,
                   "cache_dir": str(tmp_path / "cache")})[1]
  assert s.num_views == 3 and s.frames[0].endswith("DSC_0287.JPG") and len(set(s.frames)) == 3
  with pytest.raises(BadSample, match="missing file .*scan_clean/scan_alignment.mlp"):
    ETH3D(str(tmp_path), scans="scan_clean", cache_dir=str(tmp_path / "c2"))[0]
  mlp = os.path.join(tmp_path, "courtyard", "dslr_scan_eval", "scan_alignment.mlp")
  open(mlp, "w").write(open(mlp).read().replace("</MLMatrix44>", "", 1))
  with pytest.raises(BadSample, match="cannot parse .*scan_alignment.mlp"):
    ETH3D(str(tmp_path), cache_dir=str(tmp_path / "c3"))[0]
  with pytest.raises(BadSample, match="no <scene>/dslr_calibration_undistorted"):
    ETH3D(str(tmp_path / "nowhere"))
