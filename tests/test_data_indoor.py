"""Indoor relocalization readers: 7-Scenes on 50 real redkitchen frames, 12-Scenes on a synthetic
room written in the release's exact format, and the map fusion / cache they share."""

import os
import shutil

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree

from drs_vpt_jax.data import depth_maps
from drs_vpt_jax.data.depth_maps import MapConfig, VoxelMap, back_project, warp_depth
from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.readers.sevenscenes import SevenScenes
from drs_vpt_jax.data.readers.twelvescenes import TwelveScenes
from conftest import realdata, require_realdata  # noqa: E402

REAL = realdata("7scenes_redkitchen")


def _link_frames(scene, seq, frames):
  os.makedirs(os.path.join(scene, seq))
  for i in frames:
    for suffix in ("color.png", "depth.png", "pose.txt"):
      name = f"frame-{i:06d}.{suffix}"
      os.symlink(os.path.abspath(os.path.join(REAL, name)), os.path.join(scene, seq, name))


def write_kitchen(root) -> str:
  """Official layout: frames 150-179 as seq-01 (train), 180-199 as seq-02 (test)."""
  require_realdata("7scenes_redkitchen")
  scene = os.path.join(root, "redkitchen")
  _link_frames(scene, "seq-01", range(150, 180))
  _link_frames(scene, "seq-02", range(180, 200))
  open(os.path.join(scene, "TrainSplit.txt"), "w").write("sequence1\n")
  open(os.path.join(scene, "TestSplit.txt"), "w").write("sequence2\n")
  return str(root)


@pytest.fixture(scope="module")
def kitchen(tmp_path_factory):
  return write_kitchen(tmp_path_factory.mktemp("7scenes"))


def _zbuffer(points_cam, K, hw):
  """Nearest z per pixel of points [N, 3] in the camera (inf where none lands)."""
  z = points_cam[:, 2]
  front = z > 0.1
  p, z = points_cam[front], z[front]
  u = np.round(p[:, 0] / z * K[0, 0] + K[0, 2]).astype(int)
  v = np.round(p[:, 1] / z * K[1, 1] + K[1, 2]).astype(int)
  inside = (u >= 0) & (u < hw[1]) & (v >= 0) & (v < hw[0])
  out = np.full(hw, np.inf)
  np.minimum.at(out, (v[inside], u[inside]), z[inside])
  return out


def _depth_residual(sample, view=0):
  """Median |map z-buffer - depth| over pixels both cover, and how many they are."""
  T = sample.T_cam0_scan.astype(np.float64)
  if view:
    T = np.linalg.inv(sample.T_cam0_cami[view].astype(np.float64)) @ T
  cam = sample.points @ T[:3, :3].T + T[:3, 3]
  zb = _zbuffer(cam, sample.intrinsics[view], sample.image_hw)
  d = sample.depth[view]
  both = np.isfinite(zb) & (d > 0)
  return float(np.median(np.abs(zb[both] - d[both]))), int(both.sum())


# ----------------------------------------------------------------------------- 7-Scenes, real


def test_sevenscenes_splits(kitchen, tmp_path):
  ds = SevenScenes(kitchen, "redkitchen", cache_dir=str(tmp_path))
  assert ds.frames("train") == [("seq-01", i) for i in range(150, 180)]
  assert ds.frames("test") == [("seq-02", i) for i in range(180, 200)]
  assert len(ds) == 20
  assert ds.map_frames() == [("seq-01", i) for i in (150, 160, 170)]  # stride 10


def test_sevenscenes_neighbouring_depth_agrees(kitchen, tmp_path):
  """Posed depth of frames 1 and 15 apart, back-projected, lie on the same surfaces (measured
  median point-to-nearest 3.6 mm and 8.1 mm); the inverted pose convention misses (0.24 m)."""
  ds = SevenScenes(kitchen, "redkitchen", cache_dir=str(tmp_path))
  a = ds._posed_depth(("seq-01", 150))
  for other in (151, 165):
    b = ds._posed_depth(("seq-01", other))
    tree = cKDTree(back_project(*a))
    near = np.median(tree.query(back_project(*b)[::10])[0])
    assert near < 0.015, (other, near)
  inverted = lambda d, K, T: back_project(d, K, np.linalg.inv(T))
  wrong = np.median(cKDTree(inverted(*a)).query(inverted(*b)[::10])[0])
  assert wrong > 10 * near, (wrong, near)


def test_sevenscenes_map_is_cached(kitchen, tmp_path, monkeypatch):
  ds = SevenScenes(kitchen, "redkitchen", cache_dir=str(tmp_path))
  points = ds.map_points()
  assert points.dtype == np.float32 and points.shape[1] == 3 and len(points) > 10_000
  assert os.path.basename(ds.map_path).startswith("7scenes-redkitchen-stride10-voxel0.02-")
  assert os.path.isfile(ds.map_path)
  # one centroid per 2 cm voxel occupied by the fused frames' points
  fused = np.concatenate([back_project(*ds._posed_depth(f)) for f in ds.map_frames()])
  assert len(np.unique(np.floor(fused / 0.02).astype(np.int64), axis=0)) == len(points)

  def no_fusion(*args, **kwargs):
    raise AssertionError("the map was rebuilt instead of read from the cache")
  monkeypatch.setattr(depth_maps, "back_project", no_fusion)
  again = SevenScenes(kitchen, "redkitchen", cache_dir=str(tmp_path))
  assert again.map_path == ds.map_path
  np.testing.assert_array_equal(again.map_points(), points)
  other = SevenScenes(kitchen, "redkitchen", map_config=MapConfig(stride=5),
                      cache_dir=str(tmp_path))
  assert other.map_path != ds.map_path


def test_sevenscenes_query_sample(kitchen, tmp_path):
  """The test query's T_cam0_scan puts the (train-only) map onto its own depth: measured
  median |z-buffer - depth| 1.4 cm (frame 180) and 1.8 cm (frame 199) with a 2 cm voxel."""
  ds = SevenScenes(kitchen, "redkitchen", cache_dir=str(tmp_path))
  s = ds[0]
  assert s.images.shape == (1, 480, 640, 3) and s.images.dtype == np.uint8
  assert s.depth.shape == (1, 480, 640) and s.depth.min() == 0 and 0.5 < s.depth.max() < 6
  np.testing.assert_array_equal(s.intrinsics[0], [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
  np.testing.assert_allclose(s.T_cam0_cami, np.eye(4)[None], atol=1e-6)
  T_world_cam = np.loadtxt(os.path.join(REAL, "frame-000180.pose.txt"))
  np.testing.assert_allclose(s.T_cam0_scan, np.linalg.inv(T_world_cam), atol=1e-5)
  assert (s.dataset, s.scene, s.frames, s.scan_id, s.is_metric) == (
      "7scenes", "redkitchen", ("seq-02/frame-000180",), "redkitchen/map", True)
  assert s.points is ds.map_points()
  for i in (0, len(ds) - 1):
    residual, covered = _depth_residual(ds[i])
    assert covered > 10_000 and residual < 0.03, (i, residual, covered)


def test_sevenscenes_reads_jpg_colour_frames(kitchen, tmp_path):
  """A copy with the colour frames as .color.jpg reads the same scene; neither: the .png named."""
  scene = tmp_path / "redkitchen"
  shutil.copytree(os.path.join(kitchen, "redkitchen"), scene, symlinks=True)
  png = scene / "seq-02" / "frame-000180.color.png"
  Image.open(png).save(scene / "seq-02" / "frame-000180.color.jpg", quality=95)
  png.unlink()
  ds = SevenScenes(str(tmp_path), "redkitchen", cache_dir=str(tmp_path))
  want = np.asarray(Image.open(os.path.join(REAL, "frame-000180.color.png")).convert("RGB"))
  assert np.abs(ds[0].images[0].astype(int) - want).mean() < 3.0  # JPEG at quality 95
  (scene / "seq-02" / "frame-000180.color.jpg").unlink()
  with pytest.raises(BadSample, match="missing file .*frame-000180.color.png"):
    ds[0]


def test_sevenscenes_multi_view(kitchen, tmp_path):
  ds = SevenScenes(kitchen, "redkitchen", cache_dir=str(tmp_path))
  s = ds.sample([("seq-02", 185), ("seq-02", 195)])
  assert s.frames == ("seq-02/frame-000185", "seq-02/frame-000195") and s.num_views == 2
  T = [np.loadtxt(os.path.join(REAL, f"frame-{i:06d}.pose.txt")) for i in (185, 195)]
  np.testing.assert_allclose(s.T_cam0_cami[1], np.linalg.inv(T[0]) @ T[1], atol=1e-5)
  np.testing.assert_allclose(s.T_cam0_scan, np.linalg.inv(T[0]), atol=1e-5)
  residual, _ = _depth_residual(s, view=1)
  assert residual < 0.03


def test_sevenscenes_bad_input(kitchen, tmp_path):
  scene = tmp_path / "data" / "redkitchen"
  _link_frames(str(scene), "seq-01", [150, 151])
  _link_frames(str(scene), "seq-02", [180])
  (scene / "TrainSplit.txt").write_text("sequence1\n")
  (scene / "TestSplit.txt").write_text("sequence2\n")
  ds = SevenScenes(str(tmp_path / "data"), "redkitchen", cache_dir=str(tmp_path / "cache"))
  missing = scene / "seq-02" / "frame-000180.depth.png"
  missing.unlink()
  with pytest.raises(BadSample, match=f"7scenes: missing file {missing}"):
    ds[0]
  pose = scene / "seq-01" / "frame-000151.pose.txt"
  pose.unlink()
  pose.write_text("1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
  with pytest.raises(BadSample, match=f"7scenes: {pose} holds non-finite values"):
    ds.sample([("seq-01", 151)])
  (scene / "TestSplit.txt").write_text("sequence7\n")
  with pytest.raises(BadSample, match="missing sequence folder .*seq-07"):
    SevenScenes(str(tmp_path / "data"), "redkitchen").frames("test")


# ------------------------------------------------------------------- 12-Scenes, synthetic room

COLOR_HW, DEPTH_HW = (968, 1296), (480, 640)
K_COLOR = np.array([[1158.3, 0, 649.0], [0, 1153.53, 483.5], [0, 0, 1]])
# the release's depth intrinsics are close to the scaled colour ones; these differ on purpose,
# so that registering depth onto the image grid is exercised
K_DEPTH = np.array([[560.0, 0, 316.0], [0, 560.0, 244.0], [0, 0, 1]])
# the room: the world plane n.X = d, z = 3 + 0.5 x (tilted, so that depth misregistered by a
# pixel or two is visibly wrong)
PLANE_N, PLANE_D = np.array([-0.5, 0.0, 1.0]), 3.0
MARK = np.array([0.30, -0.20, 3.15])  # a known point on it, drawn as a blob in every image


def _matrix_line(K):
  M = np.eye(4)
  M[:3, :3] = K
  return " ".join(f"{x:g}" for x in M.ravel())


def _pose(i):
  """camera-to-world of frame i: looking along world +z, a little turned and moved."""
  a, b = 0.04 * (i - 2), 0.03 * (i % 3)
  Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
  Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
  T = np.eye(4)
  T[:3, :3] = Ry @ Rx
  T[:3, 3] = [0.05 * i, -0.03 * i, 0.1 * (i % 2)]
  return T


def _plane_depth(K, hw, T):
  """z of the plane seen by camera K of size hw at pose T (camera-to-world)."""
  v, u = np.mgrid[:hw[0], :hw[1]]
  rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(hw)], -1)
  return (PLANE_D - PLANE_N @ T[:3, 3]) / (rays @ (PLANE_N @ T[:3, :3]))


def _project(K, T_cam_world, X):
  p = T_cam_world[:3, :3] @ X + T_cam_world[:3, 3]
  return (K @ (p / p[2]))[:2]


def write_room(root):
  """office2/5a-like room: frames 0-2 = sequence0 (test), 3-5 = sequence1; frame 4's pose INF."""
  folder = root / "office2" / "5a"
  (folder / "data").mkdir(parents=True)
  (folder / "info.txt").write_text(
      "m_versionNumber = 4\nm_sensorName = StructureSensor\n"
      f"m_colorWidth = {COLOR_HW[1]}\nm_colorHeight = {COLOR_HW[0]}\n"
      f"m_depthWidth = {DEPTH_HW[1]}\nm_depthHeight = {DEPTH_HW[0]}\nm_depthShift = 1000\n"
      f"m_calibrationColorIntrinsic = {_matrix_line(K_COLOR)}\n"
      f"m_calibrationColorExtrinsic = {_matrix_line(np.eye(3))}\n"
      f"m_calibrationDepthIntrinsic = {_matrix_line(K_DEPTH)}\n"
      f"m_calibrationDepthExtrinsic = {_matrix_line(np.eye(3))}\n"
      "m_frames.size = 6\n")
  (folder / "split.txt").write_text("sequence0 [frames=3]  [start=0 ; end=2]\n"
                                    "sequence1 [frames=3]  [start=3 ; end=5]\n")
  v, u = np.mgrid[:COLOR_HW[0], :COLOR_HW[1]]
  for i in range(6):
    T = _pose(i)
    mu, mv = _project(K_COLOR, np.linalg.inv(T), MARK)
    blob = 255 * np.exp(-((u - mu) ** 2 + (v - mv) ** 2) / (2 * 6.0 ** 2))
    Image.fromarray(np.repeat(blob[..., None], 3, -1).astype(np.uint8)).save(
        folder / "data" / f"frame-{i:06d}.color.jpg", quality=95)
    depth = np.round(_plane_depth(K_DEPTH, DEPTH_HW, T) * 1000).astype(np.uint16)
    depth[:40, :60] = 0  # a hole
    Image.fromarray(depth).save(folder / "data" / f"frame-{i:06d}.depth.png")
    pose = "INF INF INF INF\n" * 4 if i == 4 else "\n".join(" ".join(f"{x:.9f}" for x in r)
                                                             for r in T)
    (folder / "data" / f"frame-{i:06d}.pose.txt").write_text(pose + "\n")
  return str(root)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
  return write_room(tmp_path_factory.mktemp("12scenes"))


def test_twelvescenes_split_and_skipped(room, tmp_path):
  ds = TwelveScenes(room, "office2/5a", cache_dir=str(tmp_path), map_config=MapConfig(stride=1))
  assert ds.frames("test") == [0, 1, 2] and len(ds) == 3
  assert ds.frames("train") == [3, 5] and ds.map_frames() == [3, 5]
  assert ds.skipped == {"test": (), "train": (4,)} and ds.num_skipped == 1
  with pytest.raises(BadSample, match="no valid pose"):
    ds.sample([4])
  train = TwelveScenes(room, "office2/5a", split="train", cache_dir=str(tmp_path))
  assert [s.frames for s in (train[0], train[1])] == [("frame-000003",), ("frame-000005",)]


def test_twelvescenes_sample_projects_known_point(room, tmp_path):
  """The blob drawn at MARK's projection (colour resolution) is found, after the resize to
  640x480, where the sample's K and T_cam0_scan project MARK (measured 0.01-0.03 px)."""
  ds = TwelveScenes(room, "office2/5a", cache_dir=str(tmp_path), map_config=MapConfig(stride=1))
  for i in range(len(ds)):
    s = ds[i]
    assert s.images.shape == (1, 480, 640, 3) and s.depth.shape == (1, 480, 640)
    assert (s.dataset, s.scene, s.frames, s.scan_id) == (
        "12scenes", "office2/5a", (f"frame-{i:06d}",), "office2/5a/map")
    np.testing.assert_allclose(s.T_cam0_scan, np.linalg.inv(_pose(i)), atol=1e-6)
    uv = _project(s.intrinsics[0].astype(np.float64), s.T_cam0_scan.astype(np.float64), MARK)
    image = s.images[0, ..., 0].astype(np.float64)
    c = np.round(uv).astype(int)
    win = image[c[1] - 12:c[1] + 13, c[0] - 12:c[0] + 13]
    win = np.where(win > 20, win, 0)
    gv, gu = np.mgrid[-12:13, -12:13]
    found = c + np.array([(gu * win).sum(), (gv * win).sum()]) / win.sum()
    assert np.linalg.norm(found - uv) < 0.1, (i, found, uv)  # a half-pixel slip is 0.25 px


def test_twelvescenes_depth_and_map(room, tmp_path):
  ds = TwelveScenes(room, "office2/5a", cache_dir=str(tmp_path), map_config=MapConfig(stride=1))
  points = ds.map_points()
  np.testing.assert_allclose(points @ PLANE_N, PLANE_D, atol=2e-3)  # mm-rounded depth
  for i in range(len(ds)):
    s = ds[i]
    # the depth, registered onto the image's camera, is the plane seen by that camera
    truth = _plane_depth(s.intrinsics[0].astype(np.float64), (480, 640), _pose(i))
    valid = s.depth[0] > 0
    assert valid.mean() > 0.9
    error = np.median(np.abs(s.depth[0][valid] - truth[valid]))
    assert error < 0.002, (i, error)
    residual, covered = _depth_residual(s)
    assert covered > 5_000 and residual < 0.003, (i, residual, covered)


def test_twelvescenes_intrinsics(room, tmp_path):
  ds = TwelveScenes(room, "office2/5a", cache_dir=str(tmp_path))
  sx, sy = 640 / 1296, 480 / 968
  np.testing.assert_allclose(ds.K_image, [[1158.3 * sx, 0, 649.5 * sx - 0.5],
                                          [0, 1153.53 * sy, 484 * sy - 0.5], [0, 0, 1]])
  mean = TwelveScenes(room, "office2/5a", mean_focal=True).K_image
  assert mean[0, 0] == pytest.approx((1158.3 + 1153.53) / 2 * sx)
  assert mean[1, 1] == pytest.approx((1158.3 + 1153.53) / 2 * sy)
  full = TwelveScenes(room, "office2/5a", cache_dir=str(tmp_path), image_hw=COLOR_HW)
  np.testing.assert_allclose(full.K_image, K_COLOR)
  s = full[0]
  assert s.images.shape == (1, 968, 1296, 3) and s.depth.shape == (1, 968, 1296)


def test_twelvescenes_bad_input(room, tmp_path):
  import shutil
  folder = tmp_path / "office2" / "5a"
  shutil.copytree(os.path.join(room, "office2", "5a"), folder)
  ds = TwelveScenes(str(tmp_path), "office2/5a", cache_dir=str(tmp_path / "cache"))
  missing = folder / "data" / "frame-000001.depth.png"
  missing.unlink()
  with pytest.raises(BadSample, match=f"12scenes: missing file {missing}"):
    ds[1]
  (folder / "info.txt").write_text("m_colorWidth = 1296\n")
  with pytest.raises(BadSample, match="has no m_colorHeight"):
    TwelveScenes(str(tmp_path), "office2/5a")
  (folder / "info.txt").unlink()
  with pytest.raises(BadSample, match=f"12scenes: missing file {folder / 'info.txt'}"):
    TwelveScenes(str(tmp_path), "office2/5a")


# ------------------------------------------------------------------------------ shared helpers


def test_voxel_map_centroids_do_not_depend_on_chunking():
  rng = np.random.default_rng(0)
  points = rng.uniform(-1, 1, (20_000, 3))
  whole = VoxelMap(0.1)
  whole.add(points)
  parts = VoxelMap(0.1)
  for chunk in np.array_split(points[rng.permutation(len(points))], 7):
    parts.add(chunk)
  np.testing.assert_allclose(parts.points(), whole.points(), atol=1e-6)
  # against a direct mean per voxel (voxel order differs: compare sorted rows)
  keys = np.floor(points / 0.1).astype(np.int64)
  _, inverse = np.unique(keys, axis=0, return_inverse=True)
  means = np.stack([np.bincount(inverse, points[:, i]) / np.bincount(inverse) for i in range(3)], 1)
  ordered = lambda x: x[np.lexsort(x.T)]
  np.testing.assert_allclose(ordered(whole.points()), ordered(means), atol=1e-6)


def test_warp_depth_is_a_pixel_remap():
  depth = np.arange(12, dtype=np.float32).reshape(3, 4) + 1
  K = np.array([[2.0, 0, 1.5], [0, 2.0, 1.0], [0, 0, 1]])
  np.testing.assert_array_equal(warp_depth(depth, K, K, (3, 4)), depth)
  shifted = K.copy()
  shifted[0, 2] += 1  # the output camera's principal point one pixel right
  out = warp_depth(depth, K, shifted, (3, 4))
  np.testing.assert_array_equal(out[:, 1:], depth[:, :3])
  np.testing.assert_array_equal(out[:, 0], 0)


def test_covisible_view_sets_on_real_frames(kitchen, tmp_path):
  from drs_vpt_jax.data.covisibility import CovisibleSets, adjacency
  ds = SevenScenes(kitchen, "redkitchen", cache_dir=str(tmp_path))
  cache = str(tmp_path / "covis.npy")
  sets = CovisibleSets(ds, num_views=3, split="train", seed=1, cache=cache)
  assert sets.matrix.shape == (30, 30) and os.path.isfile(cache)
  # Consecutive Kinect frames overlap strongly; the matrix says so.
  assert np.median(np.diagonal(sets.matrix, 1) / np.diagonal(sets.matrix)[:-1]) > 0.8
  adj = adjacency(sets.matrix)
  for i in (0, 7):
    s = sets[i]
    ids = [int(f[-6:]) - 150 for f in s.frames]
    assert s.num_views == 3 and len(set(ids)) == 3
    assert all(adj[a].any() for a in ids)
    again = sets[i]
    assert again.frames == s.frames
