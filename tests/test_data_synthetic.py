"""Procedural synthetic scenes: determinism, geometry consistency, visible shading."""

import dataclasses

import numpy as np
import pytest

from drs_vpt_jax.data import covisibility, synthetic

CONFIG = synthetic.SyntheticConfig(num_views=3, image_hw=(112, 147), lidar_steps=512,
                                   map_hw=(60, 80))


@pytest.fixture(scope="module", params=[(0, "auto"), (1, "auto"), (2, "lidar"), (3, "map")],
                ids=["room-map", "street-lidar", "room-lidar", "street-map"])
def scene(request):
  seed, scan = request.param
  config = dataclasses.replace(CONFIG, scan=scan)
  return seed, config, synthetic.render_sample(seed, config)


@pytest.fixture
def sample(scene):
  return scene[2]


def test_same_seed_same_sample(scene):
  seed, config, sample = scene
  again = synthetic.render_sample(seed, config)
  for field in ("images", "intrinsics", "T_cam0_cami", "points", "T_cam0_scan", "depth"):
    np.testing.assert_array_equal(getattr(sample, field), getattr(again, field))
  other = synthetic.render_sample(seed + 2, config)
  assert not np.array_equal(other.points[:10], sample.points[:10])


def test_depth_agrees_with_the_scan_under_the_true_pose(sample):
  K, (h, w) = sample.intrinsics[0], sample.image_hw
  cam = sample.points @ sample.T_cam0_scan[:3, :3].T + sample.T_cam0_scan[:3, 3]
  cam = cam[cam[:, 2] > 0.2]
  u, v = cam[:, 0] / cam[:, 2] * K[0, 0] + K[0, 2], cam[:, 1] / cam[:, 2] * K[1, 1] + K[1, 2]
  inside = (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
  u, v, z = u[inside], v[inside], cam[inside, 2]
  assert len(z) > 500
  # Inverse depth is linear in the image on a plane: interpolate it bilinearly.
  inv = np.where(sample.depth[0] > 0, 1.0 / np.maximum(sample.depth[0], 1e-6), np.nan)
  u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
  a, b = u - u0, v - v0
  interp = ((1 - a) * (1 - b) * inv[v0, u0] + a * (1 - b) * inv[v0, u0 + 1]
            + (1 - a) * b * inv[v0 + 1, u0] + a * b * inv[v0 + 1, u0 + 1])
  rel = np.abs(interp * z - 1.0)
  rel = np.where(np.isnan(rel), np.inf, rel)
  # Points hidden from the camera (the LiDAR sits 0.4 m higher; the map sees behind furniture)
  # and points on depth edges disagree; the rest agree to float32 ray-casting precision.
  assert np.median(rel) < 1e-3 and np.mean(rel < 0.01) > 0.6


def test_views_are_covisible_and_shaded(sample):
  K = sample.intrinsics[0]
  for i in range(1, sample.num_views):
    T_0i = sample.T_cam0_cami[i]
    assert covisibility.overlap(sample.depth[i], K, T_0i, sample.depth[0], K, np.eye(4)) >= 0.25
  for image in sample.images:
    assert image.std() > 15  # not blank
    grey = image.mean(-1)
    assert np.mean(np.abs(np.diff(grey, axis=1)) > 2) > 0.005  # texture and object edges
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 20  # shaded faces, not flat colours


def test_splits_are_disjoint():
  train = synthetic.SyntheticScenes(CONFIG, "train", size=10)
  held = synthetic.SyntheticScenes(CONFIG, "heldout", size=10)
  assert held.first_seed >= train.first_seed + 10
  with pytest.raises(ValueError):
    synthetic.SyntheticScenes(CONFIG, "test")


def test_scan_normals_are_unit_and_face_the_sensor(sample):
  n = sample.normals
  np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
  # Every scan point was seen from a viewpoint on the normal's side: its normal never points
  # away from every camera; check against camera 0 for the points camera 0 sees head-on.
  T = sample.T_cam0_scan
  cam = sample.points @ T[:3, :3].T + T[:3, 3]
  n_cam = n @ T[:3, :3].T
  facing = np.sum(n_cam * -cam, 1) / np.linalg.norm(cam, axis=1)
  assert np.mean(facing > 0) > 0.5


def test_scans_come_in_their_sensors_frame(scene):
  seed, config, sample = scene
  scan = config.scan if config.scan != "auto" else ("lidar" if seed % 2 else "map")
  rig = synthetic._rig(config.rig, scan, seed)
  R, t = (np.asarray(x) for x in synthetic.RIGS[rig])
  T = sample.T_cam0_scan
  angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3] @ R.T) - 1) / 2, -1, 1)))
  assert angle < 2.01 and np.all(np.abs(T[:3, 3] - t) < 0.0301)
  if rig in ("kitti", "nuscenes"):  # z up: the ground lies below the sensor
    assert np.percentile(sample.points[:, 2], 5) < -1.0
  with pytest.raises(ValueError, match="rig"):
    synthetic.SyntheticConfig(rig="velodyne")


def test_a_camera_that_hardly_sees_the_scan_is_drawn_again(monkeypatch):
  """Held-out seed 1,000,006 of the synthetic training config drew a camera 0 that saw none
  of its map cloud (0.0 %, benchmarks/scene_view.py); camera 0 is drawn again until it sees at
  least MIN_IN_VIEW. A seed whose first camera sees enough is rendered as before."""
  config = synthetic.SyntheticConfig(num_views=1, image_hw=(112, 154), lidar_beams=16,
                                     lidar_steps=512, map_views=3, map_hw=(45, 60))
  seed = synthetic.HELD_OUT_START + 6
  redrawn, kept = synthetic.render_sample(seed, config), synthetic.render_sample(0, config)
  assert synthetic.in_view_share(redrawn) >= synthetic.MIN_IN_VIEW
  monkeypatch.setattr(synthetic, "MAX_CAMERAS", 1)  # the generator before version 2
  assert synthetic.in_view_share(synthetic.render_sample(seed, config)) < 0.001
  first = synthetic.render_sample(0, config)
  np.testing.assert_array_equal(first.images, kept.images)
  np.testing.assert_array_equal(first.points, kept.points)
