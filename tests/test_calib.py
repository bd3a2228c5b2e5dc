"""Classical mode (hand-crafted edge features driving the GN engine): feature sanity on a step
edge and on depth jumps, a rendered scene, bad input, and refinement on the real KITTI frames."""

import dataclasses
import os

import jax.numpy as jnp
import numpy as np
import pytest

from drs_vpt_jax import geometry as geo, viz
from drs_vpt_jax.calib import check, image_edges, scan_edges, solve, starts
from drs_vpt_jax.calib.config import FREE, ClassicalConfig
from drs_vpt_jax.data.readers import kitti
from conftest import realdata, require_realdata  # noqa: E402

REAL = realdata("kitti_object")


def _errors(T, T_true):
  """(rotation error deg, translation error m)."""
  rot, trans = geo.pose_error(jnp.asarray(T, jnp.float32), jnp.asarray(T_true, jnp.float32))
  return float(np.degrees(rot)), float(trans)


def _calibrate(image, K, points, T_init):
  """The classical mode on one frame."""
  return solve.calibrate([solve.Frame(image, K, points, T_init)])


# ------------------------------------------------------------------------------ features


def test_chamfer_map_is_zero_on_a_step_edge_and_grows_linearly_to_one():
  image = np.full((64, 96, 3), 40, np.uint8)
  image[:, 48:] = 200  # vertical step between columns 47 and 48
  strength = image_edges.edge_strength(image_edges.grayscale(image), 1.0)
  assert set(np.argmax(strength, 1)) <= {47, 48}
  config = ClassicalConfig(level_scales=(1.0,), edge_sigma=(1.0,), edge_fraction=(0.02,),
                                     tau=(4.0,), dt_smoothing=0.0, stages=((0, "rot"),))
  (f,), (w,), canvas = image_edges.image_feature_maps(image, config)
  assert canvas == (64, 96) and f.shape == (64, 96, 3) and np.all(w == 1)  # + orientation
  row = f[32, :, 0]
  c = int(np.argmin(row))  # the thinned edge: one of the two columns of the step
  assert c in (47, 48) and row[c] == 0
  np.testing.assert_allclose(row[c - 4:c], [1.0, 0.75, 0.5, 0.25])  # DT / tau, exact
  np.testing.assert_allclose(row[c + 1:c + 5], [0.25, 0.5, 0.75, 1.0])
  assert np.all(row[:c - 4] == 1) and np.all(row[c + 5:] == 1)  # truncated beyond tau
  edges = image_edges.edge_map(image_edges.grayscale(image), np.ones(strength.shape, bool), 1.0, 0.02)
  smooth = image_edges.chamfer_map(edges, 4.0, 0.7)[32]
  assert np.argmin(smooth) == c and np.all(np.diff(smooth[c - 5:c + 1]) < 0)


def test_surround_suppression_removes_texture_and_keeps_an_isolated_contour():
  """Left: a flat dark region with one step to a flat bright one (a contour); right: a 4 px
  checkerboard of higher contrast (texture). Without suppression the checker's edges take the
  whole edge budget; with it the step survives whole and the checker's interior is gone."""
  image = np.full((96, 192, 3), 60, np.uint8)
  image[:, 48:96] = 190
  yy, xx = np.mgrid[:96, :96]
  image[:, 96:] = np.where(((yy // 4 + xx // 4) % 2 == 0)[..., None], 30, 220)
  gray, valid = image_edges.grayscale(image), np.ones(image.shape[:2], bool)
  plain = image_edges.edge_map(gray, valid, 1.0, 0.1)
  suppressed = image_edges.edge_map(gray, valid, 1.0, 0.1, inhibition=3.0, surround=5.0)
  step = np.zeros_like(plain)
  step[8:-8, 46:50] = True  # the contour, away from the image's top and bottom borders
  interior = np.zeros_like(plain)
  interior[16:-16, 120:-16] = True  # the checker, a surround's width from its outline
  assert plain[interior].sum() > 1000 and plain[step].sum() == 0
  assert suppressed[interior].sum() == 0
  assert np.all(suppressed[step].reshape(80, 4).any(1))  # every row keeps its contour pixel
  assert suppressed.sum() < plain.sum() / 2


def test_start_poses_cross_rotations_with_shifts_identity_first():
  config = ClassicalConfig(start_steps=(1, 1, 0), start_shift_m=0.1,
                                     start_shift_steps=(1, 1, 1))
  poses = starts.start_poses(config)
  assert poses.shape == (9 * 27, 4, 4)
  np.testing.assert_array_equal(poses[0], np.eye(4))
  shifts = {tuple(np.round(T[:3, 3], 6)) for T in poses}
  assert len(shifts) == 27 and max(max(abs(v) for v in t) for t in shifts) == pytest.approx(0.1)
  angles = np.degrees(np.arccos(np.clip((np.trace(poses[:, :3, :3], axis1=1, axis2=2) - 1) / 2,
                                        -1, 1)))
  assert angles.max() == pytest.approx(np.hypot(0.75, 0.75), abs=1e-3)


def _ray_grid(az_deg, el_deg):
  """Unit rays [N, 3] (z forward, y down) on an azimuth x elevation grid, and the grid shape."""
  az, el = np.meshgrid(np.deg2rad(az_deg), np.deg2rad(el_deg), indexing="ij")
  rays = np.stack([np.sin(az) * np.cos(el), -np.sin(el), np.cos(az) * np.cos(el)], -1)
  return rays.reshape(-1, 3), az.shape


def test_depth_discontinuity_marks_the_near_side_of_a_jump_only():
  az, el = np.arange(-20, 20.01, 0.2), np.arange(-8, 8.01, 0.4)
  rays, shape = _ray_grid(az, el)
  box = (np.abs(np.rad2deg(np.arctan2(rays[:, 0], rays[:, 2]))) < 5.05) & (np.abs(
      np.rad2deg(np.arcsin(-rays[:, 1]))) < 4.05)
  depth = np.where(box, 10.0, 20.0)  # a box face at z = 10 m before a wall at z = 20 m
  points = rays * (depth / rays[:, 2])[:, None]
  jump = scan_edges.depth_discontinuity(points)[0].reshape(shape)
  box = box.reshape(shape)
  inner = box & np.roll(box, 1, 0) & np.roll(box, -1, 0) & np.roll(box, 1, 1) & np.roll(box, -1, 1)
  rim = box & ~inner
  assert np.all(jump[rim] > 9.9)  # the near side of the contour: 10 m in front of the wall
  # One point wide: the next ones in have a nearer neighbour in between. On the planes (box
  # face, wall) only centimetres of range change between neighbouring rays.
  assert np.all(jump[inner] < 0.05) and np.all(jump[~box] < 0.05)


def test_oriented_chamfer_reads_an_edge_along_the_contour_as_the_chamfer_map_does():
  """A box 10 m before a wall, seen straight on, and an image of its outline: the contour
  normals of the box's sides are horizontal, of its top and bottom vertical; on the oriented
  map a point reads its own target on an edge of its contour's direction (residual 0, as on
  the chamfer map) and is pushed off an edge across it (residual norm 2 x the weight)."""
  az, el = np.arange(-20, 20.01, 0.2), np.arange(-8, 8.01, 0.4)
  rays, _ = _ray_grid(az, el)
  box = (np.abs(np.rad2deg(np.arctan2(rays[:, 0], rays[:, 2]))) < 5.05) & (np.abs(
      np.rad2deg(np.arcsin(-rays[:, 1]))) < 4.05)
  points = rays * (np.where(box, 10.0, 20.0) / rays[:, 2])[:, None]
  K = np.array([[400.0, 0, 240], [0, 400, 120], [0, 0, 1]])
  config = ClassicalConfig(orientation_weight=0.5)
  P, _, normal, _, _ = scan_edges.edge_points(points, np.eye(4), K, (240, 480), config)
  uv = viz.project_scan(P, np.eye(4), K, (240, 480))[0]
  side = np.abs(uv[:, 0] - 240) > 30  # left and right sides (x = +-35 px), away from corners
  top = np.abs(uv[:, 1] - 120) > 25  # top and bottom (y = +-28 px)
  assert side.sum() > 20 and top.sum() > 20  # within 25 deg: the grid's diagonals do not tilt it
  assert np.all(np.abs(normal[side & ~top, 0]) > 0.9) and np.all(np.abs(normal[top & ~side, 1]) > 0.9)
  lone = np.concatenate([points, [[30.0, 0.0, 5.0]]])  # a point with no neighbouring ray
  assert np.all(scan_edges.depth_discontinuity(lone)[2][-1] == 0)
  target = solve.point_targets(normal, config)
  assert target.shape == (len(P), 3) and np.all(target[:, 0] == 0)

  image = np.full((64, 96, 3), 40, np.uint8)
  image[:, 48:] = 200  # a vertical edge: its gradient is horizontal
  one = dict(level_scales=(1.0,), edge_sigma=(1.0,), edge_fraction=(0.02,), tau=(4.0,),
             dt_smoothing=0.0, stages=((0, "rot"),))
  (maps,), _, _ = image_edges.image_feature_maps(image, dataclasses.replace(config, **one))
  f = image_edges.weighted(maps, config)
  assert f.shape == (64, 96, 3)
  assert image_edges.weighted(maps, config.rig_search()).shape == (64, 96, 1)  # the chamfer map
  c = int(np.argmin(f[32, :, 0]))
  along, across = solve.point_targets(np.array([[1.0, 0.0], [0.0, 1.0]]), config)
  scale = 1 / np.sqrt(1 + 0.5 ** 2)  # config.channel_scale
  assert np.linalg.norm(along - f[32, c]) < 1e-6  # on its edge: 0, as on the chamfer map
  assert np.linalg.norm(across - f[32, c]) == pytest.approx(scale)  # 2 x 0.5 x scale
  np.testing.assert_allclose(f[32, 2], [scale, 0, 0], atol=1e-6)  # beyond tau
  assert np.linalg.norm(along - f[32, 2]) == pytest.approx(1.0)  # far: as on the chamfer map


def test_depth_discontinuity_ignores_ground_seen_at_grazing_angles():
  rays, _ = _ray_grid(np.arange(-40, 40.01, 0.2), np.arange(-24, -1.9, 0.4))
  points = rays * (1.7 / -rays[:, 1:2])  # flat ground 1.7 m below the sensor (y down)
  near = np.linalg.norm(points, axis=1) < 50
  jump = scan_edges.depth_discontinuity(points[near])[0]
  unfiltered = scan_edges.depth_discontinuity(points[near], max_ramp=1e9)[0]
  relative = lambda j: np.mean(j > np.maximum(0.5, 0.1 * np.linalg.norm(points[near], axis=1)))
  assert relative(unfiltered) > 0.05  # ring-to-ring range steps look like jumps ...
  assert relative(jump) == 0.0  # ... but the opposite ring is nearer by as much: a slope


def test_hidden_points_match_brute_force():
  rng = np.random.default_rng(0)
  rays = rng.normal([0, 0, 1], 0.002, (400, 3))
  points = rays / np.linalg.norm(rays, axis=1, keepdims=True) * rng.uniform(2, 10, (400, 1))
  d = points / np.linalg.norm(points, axis=1, keepdims=True)
  angle = np.degrees(np.arccos(np.clip(d @ d.T, -1, 1)))
  r = np.linalg.norm(points, axis=1)
  behind = (angle <= 0.1) & (r[:, None] > 1.2 * r[None])  # [i, j]: j hides i
  brute = int(np.sum(behind.any(1)))
  assert 20 < brute < 400
  assert scan_edges.hidden_points(points, np.zeros(3), neighbours=400) == brute
  assert scan_edges.hidden_points(points, np.zeros(3)) <= brute  # 8 neighbours: a lower bound


def test_contour_rays_start_at_the_camera_where_the_scan_origin_is_not_the_sensor():
  """A sweep stored with its origin near the ground beneath the sensor (as DGP's vehicle frame
  stores it): seen from there the road hides itself and looks like contours everywhere."""
  rays, _ = _ray_grid(np.arange(-40, 40.01, 0.2), np.arange(-24, -1.9, 0.4))
  rays += np.random.default_rng(0).normal(0, 5e-4, rays.shape)  # not quite a grid (0.03 deg)
  rays /= np.linalg.norm(rays, axis=1, keepdims=True)
  ground = rays * (1.7 / -rays[:, 1:2]) * [1, 1, -1]  # the plane y = -1.7, ahead (z > 0)
  ground = ground[np.linalg.norm(ground, axis=1) < 50]
  sensor = np.array([0.0, 1.5, 0.0])  # in the stored frame, whose origin is 0.2 m up
  points, T = ground + sensor, np.eye(4)
  T[:3, 3] = -sensor  # the camera at the sensor
  K, hw = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]]), (240, 320)
  assert np.allclose(scan_edges.viewpoint(points, T), sensor)
  assert np.allclose(scan_edges.viewpoint(ground, np.eye(4)), 0.0)  # stored at the sensor
  off = ClassicalConfig(viewpoint_ratio=0.0)
  road_edges = len(scan_edges.edge_points(points, T, K, hw, off)[0])  # measured: 403
  edges = scan_edges.edge_points(points, T, K, hw)
  assert road_edges > 300 and len(edges[0]) < road_edges / 4
  # Stored with another origin off the sensor, the same edges (the rays start at the camera).
  a, shift = np.array([0.5, 0.1, -0.3]), np.eye(4)
  shift[:3, 3] = a
  again = scan_edges.edge_points(points - a, T @ shift, K, hw)
  np.testing.assert_allclose(again[0] + a, edges[0], atol=1e-9)
  np.testing.assert_allclose(again[2], edges[2], atol=1e-9)

# -------------------------------------------------------------------- a rendered scene

# Fronto-parallel rectangles (x0, x1, y0, y1, z) in the scan frame (z forward); a far wall.
_PATCHES = np.array([[-3.0, -1.2, -2.5, 1.5, 7.0], [-0.5, 1.0, -1.0, 1.6, 9.0],
                     [1.8, 3.5, -3.0, 1.6, 11.0], [-1.5, 2.5, -4.0, -2.8, 13.0],
                     [-60, 60, -60, 60, 25.0]])
_SHADES = np.array([210, 150, 240, 110, 40], np.uint8)


def _cast(origin, rays):
  """Nearest patch hit along rays [N, 3] from origin [3]: (distance t [N], patch id [N])."""
  t = (_PATCHES[:, 4] - origin[2])[None] / rays[:, 2:3]  # [N, P]
  x, y = origin[0] + t * rays[:, 0:1], origin[1] + t * rays[:, 1:2]
  hit = ((x >= _PATCHES[:, 0]) & (x <= _PATCHES[:, 1]) & (y >= _PATCHES[:, 2])
         & (y <= _PATCHES[:, 3]) & (t > 0))
  t = np.where(hit, t, np.inf)
  return t.min(1), t.argmin(1)


def _rendered_scene():
  K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
  T = np.eye(4)  # T_cam_scan
  T[:3, :3] = np.asarray(geo.so3_exp(jnp.deg2rad(jnp.array([1.0, -2.0, 0.5]))), np.float64)
  T[:3, 3] = [0.1, -0.15, 0.3]
  v, u = np.mgrid[0:240, 0:320]
  d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)
  d_scan = d_cam.reshape(-1, 3) @ T[:3, :3]  # R^T d
  _, ids = _cast(-T[:3, :3].T @ T[:3, 3], d_scan)
  image = np.repeat(_SHADES[ids].reshape(240, 320, 1), 3, -1)
  rays, _ = _ray_grid(np.arange(-35, 35, 0.15), np.arange(-20, 12, 0.4))
  t, _ = _cast(np.zeros(3), rays)
  return image, K, rays * t[:, None], T


def test_rendered_scene_refinement_recovers_rotation():
  """And the self-check's held-translation rule: with the edges about 9 m away, a start
  translation 0.2 m off could turn the rotation by 1.2 deg, one 5 cm off by 0.3."""
  image, K, points, T_true = _rendered_scene()
  rng = np.random.default_rng(0)
  held_refusals = 0
  for _ in range(2):
    T_init = starts.perturbation(rng, (1.5, 2.0), (0.05, 0.1)) @ T_true
    result = _calibrate(image, K, points, T_init)
    frames = [solve.Frame(image, K, points, T_init)]
    loose, sure = (check.check(result, frames, check.CheckConfig(min_frames=1,
                                                                 held_translation_m=held))
                   for held in (0.2, 0.05))
    assert loose.status == "rejected", loose.reason
    if sure.status != "rejected":
      assert "translation is held" in loose.reason, loose.reason
      held_refusals += 1
    assert not result.failed and np.all(np.isfinite(result.T_cam_scan))
    (r0, t0), (r1, t1) = _errors(T_init, T_true), _errors(result.T_cam_scan[0], T_true)
    # Measured 1.80 -> 0.42 and 1.86 -> 0.36 deg on an Intel VM, 1.80 -> 0.59 and 1.86 -> 0.48
    # on an AMD EPYC one (float32 rounding differs by CPU and the best start flips; 0.13 deg
    # with no translation error: the scan's 0.15 x 0.4 deg ray spacing); translation 8.6 ->
    # 6.6 (6.8) and 5.6 -> 4.8 (4.4) cm.
    assert r1 < 0.4 * r0, (r0, r1)
    assert t1 < t0 + 0.02, (t0, t1)
  assert held_refusals >= 1  # measured: the second start (its cost 0.306 -> 0.259 at 5 cm)


# ----------------------------------------------------------------------------- bad input


def test_bad_inputs_raise_value_errors_naming_the_input():
  image, K, points, T = _rendered_scene()
  call = lambda **kw: _calibrate(**({"image": image, "K": K, "points": points, "T_init": T} | kw))
  for kw, name in [({"points": np.zeros((0, 3))}, "points"),
                   ({"points": np.r_[points[:5], [[np.nan, 0, 1]]]}, "points"),
                   ({"points": points[:, :2]}, "points"),
                   ({"K": np.eye(3) * [0, 1, 1]}, "K"), ({"K": np.full((3, 3), np.nan)}, "K"),
                   ({"image": image[..., 0]}, "image"),
                   ({"image": image.astype(np.float32)}, "image"),
                   ({"T_init": np.diag([2.0, 1, 1, 1])}, "T_init")]:
    with pytest.raises(ValueError, match=name):
      call(**kw)


def test_scan_without_depth_edges_fails_cleanly():
  image, K, _, T = _rendered_scene()
  rays, _ = _ray_grid(np.arange(-30, 30, 0.2), np.arange(-10, 10, 0.4))
  wall = rays * (20.0 / rays[:, 2:3])  # one plane: no discontinuity anywhere
  result = _calibrate(image, K, wall, T)
  assert result.failed and np.array_equal(result.T_cam_scan[0], T) and not result.used[0]
  # Oblique rays see the plane's range change by centimetres, far below min_jump = 0.5 m.
  assert np.all(result.edges[0].discontinuity < 0.1) and len(result.edges[0].points) == 0


def test_blank_image_fails_cleanly():
  image, K, points, T = _rendered_scene()
  result = _calibrate(np.full_like(image, 90), K, points, T)
  assert result.failed and np.array_equal(result.T_cam_scan[0], T)  # no edges: singular system
  assert np.all(np.isfinite(result.T_stages))


# ------------------------------------------------------------------------ real KITTI frames

TRIALS_PER_FRAME = 4


@pytest.fixture(scope="module")
def kitti_trials():
  """(initial, final) (rotation deg, translation m) errors for 4 seeded perturbations per frame
  (1-2 deg about a random axis, 10-20 cm along a random direction) of the true T_cam_scan."""
  require_realdata("kitti_object")
  source = kitti.KittiObject(REAL)
  rows = []
  for f in range(len(source)):
    s = source[f]
    T_true = s.T_cam0_scan.astype(np.float64)
    rng = np.random.default_rng(10 + f)
    for _ in range(TRIALS_PER_FRAME):
      T_init = starts.perturbation(rng) @ T_true
      result = _calibrate(s.images[0], s.intrinsics[0], s.points, T_init)
      assert not result.failed and np.all(np.isfinite(result.T_cam_scan))
      rows.append(_errors(T_init, T_true) + _errors(result.T_cam_scan[0], T_true))
  return np.array(rows)  # [trials, (rot0, trans0, rot1, trans1)]


def test_kitti_refinement_reduces_rotation_error_in_most_trials(kitti_trials):
  rot0, trans0, rot1, trans1 = kitti_trials.T
  assert len(rot0) == 3 * TRIALS_PER_FRAME
  assert 1.0 <= rot0.min() and rot0.max() <= 2.0 + 1e-4
  # Measured: 12 / 12 trials here, 28 / 30 in benchmarks/classical_kitti.py (the misses are on
  # 000001, a highway whose contours mostly converge on the vanishing point, so roll is weakly
  # held); >= 75 % (9 / 12) leaves room for other BLAS / JAX versions.
  assert np.mean(rot1 < rot0) >= 0.75, np.c_[rot0, rot1]
  # Median 1.51 -> 0.69 deg measured (ratio 0.45). Much of what remains is the translation
  # error, which one frame barely constrains, absorbed as rotation (15 cm at ~12 m ~ 0.7 deg).
  assert np.median(rot1) < 0.6 * np.median(rot0), (np.median(rot0), np.median(rot1))


def test_kitti_refinement_does_not_degrade_translation(kitti_trials):
  _, trans0, _, trans1 = kitti_trials.T
  # One frame observes translation weakly (measured median 0.153 -> 0.137 m here): it must
  # not get worse by more than 1 cm at the median. It is free in every stage, and one frame
  # can pull it far (worst measured 0.375 m): a runaway guard, not a quality bound;
  # judging it is the self-check's work (min_frames).
  assert np.median(trans1) < np.median(trans0) + 0.01, (np.median(trans0), np.median(trans1))
  assert np.max(trans1) < 0.6


def test_rig_search_frees_all_six_and_adds_shifted_starts():
  config = ClassicalConfig()
  rig = config.rig_search()
  assert all(free == "rot+xy" or free == "rot" for _, free in config.stages)  # t_z held
  assert [level for level, _ in rig.stages] == [level for level, _ in config.stages]
  assert {free for _, free in rig.stages} == {"all"} and FREE["all"] == (1,) * 6
  assert len(starts.start_poses(config)) == 75 and len(starts.start_poses(rig)) == 243
  assert config.orientation_weight > 0 and rig.orientation_weight == 0  # the plain chamfer map
  assert dataclasses.replace(rig, stages=config.stages, start_steps=config.start_steps,
                             start_shift_steps=config.start_shift_steps,
                             orientation_weight=config.orientation_weight) == config


def test_few_frame_search_frees_all_six_after_a_rotation_stage():
  config = ClassicalConfig()
  few = config.few_frame_search()
  assert few.stages[0] == (config.stages[0][0], "rot")
  assert [level for level, _ in few.stages] == [level for level, _ in config.stages]
  assert {free for _, free in few.stages[1:]} == {"all"}
  assert few.damping < config.damping and few.num_iters > config.num_iters
  assert dataclasses.replace(few, stages=config.stages, damping=config.damping,
                             num_iters=config.num_iters) == config


def test_a_vehicle_frame_sweep_needs_three_views():
  """TRI's DGP scene stores its sweep in the vehicle's frame (origin near the ground): from
  the camera's centre fewer edge points lie on the road (z < 0.3 m; CAMERA_01: 58 % from the
  origin, 25 % from the camera), and one such frame is refused even where min_frames allows
  one: a CAMERA_05 trial of benchmarks/classical_kitti.py (seed 0, its fourth start, 1.69 deg
  off) that every other rule accepts (to 1.09 deg: an improvement the rule gives up, as it
  gives up 8 others of that camera's 30 trials to refuse the 2 accepted worse)."""
  from drs_vpt_jax.data.sources import make_source
  root = os.path.join(require_realdata("tri_dgp"), "scene_01")
  sample = lambda camera: make_source({"kind": "dgp", "root": root, "camera": camera})[0]
  s = sample("CAMERA_01")
  points, T = s.points.astype(np.float64), s.T_cam0_scan.astype(np.float64)
  K, hw = s.intrinsics[0].astype(np.float64), s.images[0].shape[:2]
  road = lambda config: np.mean(scan_edges.edge_points(points, T, K, hw, config)[0][:, 2] < 0.3)
  assert road(ClassicalConfig(viewpoint_ratio=0.0)) > 0.5 > 0.35 > road(ClassicalConfig())
  s = sample("CAMERA_05")
  rng = np.random.default_rng(0)
  D = [starts.perturbation(rng) for _ in range(4)][-1]
  frame = solve.Frame(s.images[0], s.intrinsics[0].astype(np.float64),
                      s.points.astype(np.float64), D @ s.T_cam0_scan.astype(np.float64))
  result = solve.calibrate([frame])
  assert np.any(result.edges[0].viewpoint)
  alone = check.check(result, [frame], check.CheckConfig(min_frames=1, off_sensor_min_frames=1))
  assert alone.status != "rejected", alone.reason
  for rules in (check.CheckConfig(min_frames=1), check.CheckConfig()):
    verdict = check.check(result, [frame], rules)
    assert verdict.status == "rejected" and "off its sensor" in verdict.reason, verdict.reason
    assert "--min-frames" not in verdict.reason  # lowering it would not help
  np.testing.assert_array_equal(verdict.T_cam_scan[0], frame.T_init)
