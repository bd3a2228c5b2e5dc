"""Host transforms and covisibility."""

import numpy as np
import pytest

from drs_vpt_jax.data import covisibility, transforms
from drs_vpt_jax.data.sample import make_sample


def _sample(h=60, w=80, points=None):
  v, u = np.mgrid[:h, :w]
  image = np.stack([u * 3, v * 4, np.full((h, w), 128)], -1).astype(np.uint8)
  depth = (1.0 + u / w).astype(np.float32)
  K = np.array([[50.0, 0, 39.5], [0, 50.0, 29.5], [0, 0, 1]])
  pts = np.random.default_rng(0).uniform(-1, 1, (100, 3)) if points is None else points
  return make_sample(images=image[None], intrinsics=K[None], T_cam0_cami=np.eye(4)[None],
                     points=pts, T_cam0_scan=np.eye(4), is_metric=True, dataset="t", scene="s",
                     frames=("0",), depth=depth[None])


def test_aspect_sizes_are_mapanythings():
  assert transforms.aspect_sizes(518) == (
      (518, 518), (392, 518), (336, 518), (294, 518), (252, 518), (168, 518),
      (518, 392), (518, 336), (518, 294), (518, 252))
  for hw in transforms.aspect_sizes(224):
    assert hw[0] % 14 == 0 and hw[1] % 14 == 0 and max(hw) == 224
  assert transforms.nearest_size((375, 1242), transforms.aspect_sizes(518)) == (168, 518)
  with pytest.raises(ValueError):
    transforms.aspect_sizes(500)


@pytest.mark.parametrize("size,rng", [((84, 112), None), ((42, 70), None),
                                      ((56, 56), np.random.default_rng(3))])
def test_resize_and_crop_keeps_pixels_and_intrinsics_consistent(size, rng):
  s = _sample()
  out = transforms.resize_and_crop(s, size, rng=rng, jitter=4 if rng is not None else 0)
  assert out.images.shape == (1,) + size + (3,) and out.depth.shape == (1,) + size
  # A 3D point projects to pixel p before and p' after; the colour ramp (3u, 4v) says which
  # original pixel each new pixel shows.
  K0, K1 = s.intrinsics[0], out.intrinsics[0]
  X = np.array([0.1, -0.05, 1.0])
  p0, p1 = (K0 @ X)[:2], (K1 @ X)[:2]
  v1, u1 = np.round(p1[::-1]).astype(int)
  shown_u = out.images[0, v1, u1, 0] / 3.0
  shown_v = out.images[0, v1, u1, 1] / 4.0
  tolerance = 1.0 + 80 / size[1]  # resampling blur, in source pixels
  assert abs(shown_u - (p0[0] + (u1 - p1[0]) * K0[0, 0] / K1[0, 0])) < tolerance
  assert abs(shown_v - (p0[1] + (v1 - p1[1]) * K0[1, 1] / K1[1, 1])) < tolerance


def test_wide_baseline_perturbation_ranges_and_reproducibility():
  draws = [transforms.wide_baseline_perturbation(np.random.default_rng(i)) for i in range(500)]
  t = np.array([P[:3, 3] for P in draws])
  assert np.all(np.abs(t[:, [0, 2]]) <= 10) and np.all(t[:, 1] == 0)
  assert t[:, [0, 2]].min() < -9 and t[:, [0, 2]].max() > 9
  yaw = np.array([np.arctan2(P[0, 2], P[0, 0]) for P in draws])
  assert np.allclose([P[1, 1] for P in draws], 1.0) and yaw.min() < -3 and yaw.max() > 3
  again = transforms.wide_baseline_perturbation(np.random.default_rng(7))
  np.testing.assert_array_equal(again, draws[7])
  R = transforms.wide_baseline_perturbation(np.random.default_rng(0), full_so3=True)[:3, :3]
  np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_perturbed_scan_keeps_the_camera_frame_cloud():
  s = _sample()
  T = np.eye(4)
  T[:3, 3] = [0.5, 0.0, 3.0]
  s = s.replace(T_cam0_scan=T.astype(np.float32))
  out = transforms.perturb_scan(s, np.random.default_rng(0))
  cam = lambda x: x.points @ x.T_cam0_scan[:3, :3].T + x.T_cam0_scan[:3, 3]
  np.testing.assert_allclose(cam(out), cam(s), atol=1e-4)
  assert np.abs(out.points - cam(s)).max() > 0.1  # the scan did move


def test_sensor_frame_perturbation_is_the_extrinsic_moved_in_the_camera():
  s = _sample()
  T = np.eye(4)  # a LiDAR mount: x forward, y left, z up, behind and above the camera
  T[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
  T[:3, 3] = [0.0, -0.1, -0.3]
  s = s.replace(T_cam0_scan=T.astype(np.float32))
  P = transforms.wide_baseline_perturbation(np.random.default_rng(3), 2.0, max_yaw=0.5)
  cam = lambda x: x.points @ x.T_cam0_scan[:3, :3].T + x.T_cam0_scan[:3, 3]
  for frame, truth in (("camera", np.linalg.inv(P)), ("sensor", np.linalg.inv(P) @ T)):
    out = transforms.move_scan(s, transforms.perturbation_motion(P, T, frame))
    np.testing.assert_allclose(out.T_cam0_scan, truth, atol=1e-5, err_msg=frame)
    np.testing.assert_allclose(cam(out), cam(s), atol=1e-4, err_msg=frame)
  # Without a perturbation the sensor frame is the scan's own frame.
  np.testing.assert_allclose(transforms.perturbation_motion(np.eye(4), T, "sensor"), np.eye(4),
                             atol=1e-12)
  with pytest.raises(ValueError, match="scan_frame"):
    transforms.perturbation_motion(P, T, "world")


def test_voxel_downsample_keeps_one_point_per_voxel():
  points = np.random.default_rng(1).uniform(0, 1, (3000, 3))
  keep = transforms.voxel_downsample(points, 0.2, seed=5)
  keys = lambda p: {tuple(k) for k in np.floor(p / 0.2).astype(int)}
  assert keys(points[keep]) == keys(points) and len(keep) == len(keys(points))
  np.testing.assert_array_equal(keep, transforms.voxel_downsample(points, 0.2, seed=5))


def test_sample_points_never_repeats():
  index, mask = transforms.sample_points(50, 80, np.random.default_rng(0))
  assert mask.sum() == 50 and len(set(index[mask])) == 50
  index, mask = transforms.sample_points(500, 80, np.random.default_rng(0))
  assert mask.all() and len(set(index)) == 80


def test_overlap_of_views():
  h, w = 48, 64
  K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
  depth = np.full((h, w), 4.0, np.float32)
  depth[:, :8] = 0  # invalid stripe
  assert covisibility.overlap(depth, K, np.eye(4), depth, K, np.eye(4)) == pytest.approx(56 / 64)
  shifted = np.eye(4)
  shifted[0, 3] = 4.0 * 32 / 50  # half the image width at 4 m
  half = covisibility.overlap(depth, K, np.eye(4), depth, K, shifted)
  assert 0.3 < half < 0.6
  far = np.eye(4)
  far[2, 3] = -50.0
  assert covisibility.overlap(depth, K, np.eye(4), depth, K, far) == 0.0


def test_sample_views_walks_connected_sets():
  n = 12
  matrix = np.eye(n) + 0.5 * (np.eye(n, k=1) + np.eye(n, k=-1))  # a chain
  for seed in range(20):
    views = covisibility.sample_views(matrix, 4, np.random.default_rng(seed))
    assert len(set(views)) == 4
    assert all(any(abs(a - b) == 1 for b in views if b != a) for a in views)
  allowed = np.zeros(n)
  allowed[[3, 4]] = 1.0
  views = covisibility.sample_views(matrix, 4, np.random.default_rng(0), scan_overlap=allowed)
  assert set(views) <= {3, 4} and len(views) == 4


def test_covisibility_matrix_is_cached(tmp_path):
  K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
  load = lambda i: (np.full((48, 64), 3.0, np.float32), K, np.eye(4))
  cache = str(tmp_path / "c" / "covis.npy")
  m = covisibility.covisibility_matrix(3, load, cache)
  assert m.shape == (3, 3) and np.allclose(m, 1.0)
  np.testing.assert_array_equal(covisibility.covisibility_matrix(3, None, cache), m)


def test_aggregate_clouds():
  a = np.zeros((10, 3))
  T = np.eye(4)
  T[0, 3] = 1.0
  merged = covisibility.aggregate_clouds([a, a], [np.eye(4), T], voxel=0.5)
  assert sorted(merged[:, 0].tolist()) == [0.0, 1.0]
