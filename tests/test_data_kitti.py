"""KITTI readers on the shared real frames (object layout), and on an odometry-layout sequence
and a raw-release day written from them."""

import os
import shutil

import numpy as np
import pytest

from drs_vpt_jax.data.readers import kitti
from drs_vpt_jax.data.sample import BadSample
from conftest import needs_realdata, realdata, require_realdata  # noqa: E402

REAL, MORE = realdata("kitti_object"), realdata("kitti_object_more")
pytestmark = [needs_realdata("kitti_object"), needs_realdata("kitti_object_more")]
DRIVE = "2011_09_26_drive_0001_sync"


def _project(T, K, points):
  cam = points @ T[:3, :3].T + T[:3, 3]
  uv = cam[:, :2] / cam[:, 2:]
  return np.c_[uv[:, 0] * K[0, 0] + K[0, 2], uv[:, 1] * K[1, 1] + K[1, 2]], cam[:, 2]


def _inside(sample):
  uv, z = _project(sample.T_cam0_scan, sample.intrinsics[0], sample.points)
  h, w = sample.image_hw
  return (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)


@pytest.fixture(scope="module")
def object_source():
  return kitti.KittiObject(REAL)


def test_real_frames_project_15_to_18_percent(object_source):
  assert len(object_source) == 3
  for i in range(3):
    s = object_source[i]
    assert s.images.shape[1:] in [(375, 1242, 3), (370, 1224, 3)]
    frac = float(np.mean(_inside(s)))
    assert 0.15 <= frac <= 0.18, (s.name, frac)


def _odometry_fixture(root):
  """Sequence 00 in the odometry layout, from the real frames (Tr = R0_rect Tr_velo_to_cam)."""
  require_realdata("kitti_object")
  base = os.path.join(root, "sequences", "00")
  for d in ("image_2", "image_3", "velodyne"):
    os.makedirs(os.path.join(base, d))
  for i in range(3):
    f = f"00000{i}"
    for cam in (2, 3):  # image_3 is not in the shared set; any image of the right size will do
      shutil.copy(os.path.join(REAL, "training", "image_2", f + ".png"),
                  os.path.join(base, f"image_{cam}", f + ".png"))
    shutil.copy(os.path.join(REAL, "training", "velodyne", f + ".bin"),
                os.path.join(base, "velodyne", f + ".bin"))
  raw = kitti.read_key_values(os.path.join(REAL, "training", "calib", "000000.txt"), "test")
  tr = (kitti._homogeneous(raw["R0_rect"].reshape(3, 3))
        @ kitti._homogeneous(raw["Tr_velo_to_cam"].reshape(3, 4)))[:3]
  with open(os.path.join(base, "calib.txt"), "w") as fh:
    for k in ("P0", "P1", "P2", "P3"):
      fh.write(f"{k}: " + " ".join(f"{v:.12e}" for v in raw[k]) + "\n")
    fh.write("Tr: " + " ".join(f"{v:.12e}" for v in tr.reshape(-1)) + "\n")
  os.makedirs(os.path.join(root, "poses"))
  np.savetxt(os.path.join(root, "poses", "00.txt"), np.tile(np.eye(4)[:3].reshape(1, -1), (3, 1)))
  return raw


def test_odometry_layout_pairs_both_cameras(tmp_path, object_source):
  raw = _odometry_fixture(str(tmp_path))
  odo = kitti.KittiOdometry(str(tmp_path), sequences=("00",))
  assert len(odo) == 6 and [odo.index[i][2] for i in range(2)] == [2, 3]
  obj = object_source[0]
  tr = np.loadtxt(os.path.join(tmp_path, "sequences", "00", "calib.txt"), usecols=range(1, 13),
                  skiprows=4).reshape(3, 4)
  for i, cam in ((0, 2), (1, 3)):
    s = odo[i]
    uv, z = _project(s.T_cam0_scan, s.intrinsics[0], s.points)
    # Where the benchmark's own formula P_c @ Tr @ X puts them.
    X = np.c_[s.points, np.ones(len(s.points))]
    ref = X @ (raw[f"P{cam}"].reshape(3, 4) @ kitti._homogeneous(tr)).T
    front = ref[:, 2] > 0.5
    err = np.abs(uv[front] - ref[front, :2] / ref[front, 2:]).max()
    assert err < 0.5, (cam, err)
  # P2 of the odometry layout equals the object layout's calibration.
  np.testing.assert_allclose(odo[0].T_cam0_scan, obj.T_cam0_scan, atol=1e-6)
  assert odo.poses("00").shape == (3, 4, 4)


def test_bad_files_name_the_path(tmp_path):
  _odometry_fixture(str(tmp_path))
  base = os.path.join(tmp_path, "sequences", "00")
  odo = kitti.KittiOdometry(str(tmp_path), sequences=("00",))
  path = os.path.join(base, "velodyne", "000001.bin")
  data = open(path, "rb").read()
  open(path, "wb").write(data[:len(data) - 6])  # truncated mid-point
  with pytest.raises(BadSample, match="000001.bin"):
    odo[2]
  open(os.path.join(base, "image_2", "000002.png"), "wb").write(b"not a png")
  with pytest.raises(BadSample, match="000002.png"):
    odo[4]
  os.remove(os.path.join(base, "image_3", "000000.png"))
  with pytest.raises(BadSample, match="image_3/000000.png"):
    odo[1]
  with pytest.raises(BadSample, match="calib.txt"):
    kitti.KittiOdometry(str(tmp_path), sequences=("07",))


def test_calibration_of_both_layouts_agrees(tmp_path):
  _odometry_fixture(str(tmp_path))
  for cam in (2, 3):
    K_obj, T_obj = kitti.read_calibration(os.path.join(REAL, "training", "calib", "000000.txt"),
                                          cam)
    K_odo, T_odo = kitti.read_calibration(
        os.path.join(tmp_path, "sequences", "00", "calib.txt"), cam)
    np.testing.assert_allclose(K_odo, K_obj, atol=1e-9)
    np.testing.assert_allclose(T_odo, T_obj, atol=1e-9)  # the file holds 13 digits
  with pytest.raises(kitti.BadSample, match="P5"):
    kitti.read_calibration(os.path.join(REAL, "training", "calib", "000000.txt"), 5)


def write_raw_day(root) -> str:
  """A raw-release day in its layout (calib_cam_to_cam.txt, calib_velo_to_cam.txt with their
  calib_time lines, DRIVE/{image_02,velodyne_points}/data/NNNNNNNNNN.*) from the three
  kitti_object_more frames, which share the day's calibration. Returns the day's folder."""
  require_realdata("kitti_object_more")
  day = os.path.join(root, "2011_09_26")
  for sub in ("image_02", "velodyne_points"):
    os.makedirs(os.path.join(day, DRIVE, sub, "data"))
  for k, frame in enumerate(("000003", "000004", "000005")):
    shutil.copy(os.path.join(MORE, "training", "image_2", frame + ".png"),
                os.path.join(day, DRIVE, "image_02", "data", f"{k:010d}.png"))
    shutil.copy(os.path.join(MORE, "training", "velodyne", frame + ".bin"),
                os.path.join(day, DRIVE, "velodyne_points", "data", f"{k:010d}.bin"))
  raw = kitti.read_key_values(os.path.join(MORE, "training", "calib", "000003.txt"), "test")
  line = lambda key, values: f"{key}: " + " ".join(f"{v:.12e}" for v in np.ravel(values)) + "\n"
  with open(os.path.join(day, "calib_cam_to_cam.txt"), "w") as fh:
    fh.write("calib_time: 09-Jan-2012 13:57:47\n" + line("corner_dist", [9.95e-02]))
    for c in range(4):
      fh.write(line(f"S_0{c}", [1392, 512]) + line(f"R_rect_0{c}", raw["R0_rect"])
               + line(f"P_rect_0{c}", raw[f"P{c}"]))
  Tr = raw["Tr_velo_to_cam"].reshape(3, 4)
  with open(os.path.join(day, "calib_velo_to_cam.txt"), "w") as fh:
    fh.write("calib_time: 15-Mar-2012 11:37:16\n" + line("R", Tr[:, :3]) + line("T", Tr[:, 3])
             + line("delta_f", [0, 0]) + line("delta_c", [0, 0]))
  return day


def test_raw_day_gives_the_object_layouts_pairs(tmp_path):
  raw = kitti.KittiRaw(write_raw_day(tmp_path))
  obj = kitti.KittiObject(MORE)
  assert len(raw) == 3 and {raw.group(i) for i in range(3)} == {DRIVE}
  for i in range(3):
    a, b = raw[i], obj[i]
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_allclose(a.intrinsics, b.intrinsics, rtol=1e-12)
    np.testing.assert_allclose(a.T_cam0_scan, b.T_cam0_scan, atol=1e-12)
    assert a.scene == DRIVE and a.frames == (f"image_02/{i:010d}",)
  # One drive by name (`--option drives=NAME` parses to a string) is that drive, not its letters.
  assert kitti.KittiRaw(str(tmp_path / "2011_09_26"), drives=DRIVE).index == raw.index
  with pytest.raises(BadSample, match="no drive folder"):
    kitti.KittiRaw(str(tmp_path / "2011_09_26"), drives=("2011_09_26_drive_0002_sync",))
  os.remove(tmp_path / "2011_09_26" / "calib_velo_to_cam.txt")
  with pytest.raises(BadSample, match="calib_velo_to_cam"):
    kitti.KittiRaw(str(tmp_path / "2011_09_26"))

