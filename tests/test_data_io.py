"""Binary sweeps: the column count comes from the format, and a layout the values contradict is
refused (a nuScenes 5-column sweep read as KITTI's 4 columns once gave garbage points)."""

import glob
import os

import numpy as np
import pytest

from drs_vpt_jax import register
from drs_vpt_jax.data.io import read_scan
from drs_vpt_jax.data.sample import BadSample
from conftest import needs_realdata, realdata  # noqa: E402

REAL = realdata()
KITTI = needs_realdata("kitti_object")
KITTI_SWEEPS = sorted(glob.glob(os.path.join(REAL, "kitti_object*", "training", "velodyne",
                                             "*.bin")))


def _nuscenes_sweep(tmp_path, name: str) -> tuple[str, np.ndarray]:
  """A real KITTI sweep in scan order written as nuScenes writes LIDAR_TOP: x y z intensity
  (0-255) ring, 34,688 points (5 x 34,688 floats also divide by 4, as in the bug)."""
  raw = np.fromfile(KITTI_SWEEPS[0], np.float32).reshape(-1, 4)[:34_688]
  elevation = np.degrees(np.arctan2(raw[:, 2], np.linalg.norm(raw[:, :2], axis=1)))
  ring = np.clip(np.round((elevation + 25.0) / 28.0 * 31.0), 0, 31)
  rows = np.column_stack([raw[:, :3], raw[:, 3] * 255.0, ring]).astype(np.float32)
  path = str(tmp_path / name)
  rows.tofile(path)
  return path, rows


@KITTI
def test_real_kitti_sweeps_read_as_four_columns():
  assert len(KITTI_SWEEPS) == 6, "../shared/realdata is missing"
  for path in KITTI_SWEEPS:
    points, intensity = read_scan(path)
    raw = np.fromfile(path, np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(points, raw[:, :3])
    np.testing.assert_array_equal(intensity, raw[:, 3])


@KITTI
def test_nuscenes_pcd_bin_is_read_as_five_columns_by_its_name(tmp_path):
  path, rows = _nuscenes_sweep(tmp_path, "n015-2018-07-24__LIDAR_TOP__1532402927647951.pcd.bin")
  points, intensity = read_scan(path)
  np.testing.assert_array_equal(points, rows[:, :3])
  np.testing.assert_array_equal(intensity, rows[:, 3])


@KITTI
def test_five_columns_read_as_four_are_refused_and_read_when_told(tmp_path):
  path, rows = _nuscenes_sweep(tmp_path, "sweep.bin")
  with pytest.raises(BadSample, match=r"read as 4 float32 columns \(x y z intensity \(KITTI"
                                      r".*look like 5 columns.*scan-columns"):
    read_scan(path)
  points, _ = read_scan(path, columns=5)
  np.testing.assert_array_equal(points, rows[:, :3])


@KITTI
def test_kitti_sweep_read_as_five_columns_is_refused(tmp_path):
  raw = np.fromfile(KITTI_SWEEPS[0], np.float32)
  path = str(tmp_path / "kitti.bin")
  raw[:raw.size // 20 * 20].tofile(path)  # divisible by both 4 and 5
  with pytest.raises(BadSample, match="read as 5 float32 columns.*look like 4 columns"):
    read_scan(path, columns=5)


@KITTI
def test_register_cli_takes_scan_columns(tmp_path, capsys):
  path, rows = _nuscenes_sweep(tmp_path, "sweep.bin")
  argv = ["--scan", path, "--image", "x.png", "--intrinsics=700,700,600,180", "--out", "o"]
  with pytest.raises(BadSample, match="look like 5 columns"):
    register.load_inputs(register.parser().parse_args(argv))
  assert register.main(argv + ["--mode", "classical"]) == 2
  assert "look like 5 columns" in capsys.readouterr().err
  with pytest.raises(BadSample, match="missing file x.png"):  # the scan was read: the image next
    register.load_inputs(register.parser().parse_args(argv + ["--scan-columns", "5"]))


@pytest.mark.parametrize("ext, cut", [(".pcd", 120), (".pcd", -30), (".ply", 100), (".ply", -30)])
def test_truncated_point_cloud_files_are_refused(tmp_path, ext, cut):
  """open3d reads what a cut file holds (for a PCD cut in its header: garbage) without a word."""
  from drs_vpt_jax.utils.o3d import import_open3d
  o3d = import_open3d()
  cloud = o3d.geometry.PointCloud()
  cloud.points = o3d.utility.Vector3dVector(np.random.default_rng(0).uniform(-5, 5, (40, 3)))
  path = str(tmp_path / f"cloud{ext}")
  o3d.io.write_point_cloud(path, cloud)
  np.testing.assert_allclose(read_scan(path)[0], np.asarray(cloud.points), atol=1e-6)
  open(path, "r+b").truncate(cut if cut > 0 else os.path.getsize(path) + cut)
  with pytest.raises(BadSample, match="truncated|no points"):
    read_scan(path)
