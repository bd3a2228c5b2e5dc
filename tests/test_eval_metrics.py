"""Evaluation metrics, summaries, tables and protocol preparation (hand-computed cases)."""

import warnings

import numpy as np
import pytest

from drs_vpt_jax.data.sample import make_sample
from drs_vpt_jax.evaluation import metrics, protocols
from drs_vpt_jax.evaluation.protocols import Protocol


def _rx(deg):
  c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
  return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(deg):
  c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(deg):
  c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _pose(R=np.eye(3), t=(0.0, 0.0, 0.0)):
  T = np.eye(4)
  T[:3, :3], T[:3, 3] = R, t
  return T


def _quat_xyzw_matrix(q):
  x, y, z, w = np.asarray(q, float) / np.linalg.norm(q)
  return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _qmul(a, b):  # Hamilton product, (x, y, z, w)
  (ax, ay, az, aw), (bx, by, bz, bw) = a, b
  return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                   aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def _qaxis(axis, deg):
  h = np.deg2rad(deg) / 2
  return np.concatenate([np.sin(h) * np.eye(3)[axis], [np.cos(h)]])


def _random_pose(rng):
  return _pose(_quat_xyzw_matrix(rng.normal(size=4)), rng.uniform(-5, 5, 3))


def _errors(T_est, T_gt, **kw):
  return metrics.pose_errors(np.asarray(T_est)[None], np.asarray(T_gt)[None], **kw)


# pose_errors --------------------------------------------------------------------------------

def test_identity_has_zero_errors():
  e = _errors(np.eye(4), np.eye(4))
  for k in metrics.METRICS:
    assert e[k][0] == pytest.approx(0.0, abs=1e-12)
  assert not e["failed"][0]


@pytest.mark.parametrize("rot", [_ry, _rx, _rz])
def test_single_axis_rotation_geodesic_equals_euler_sum(rot):
  e = _errors(np.eye(4), _pose(rot(30.0)))
  assert e["rot_deg"][0] == pytest.approx(30.0, abs=1e-9)
  assert e["rot_euler_sum_deg"][0] == pytest.approx(30.0, abs=1e-9)
  assert e["trans_m"][0] == pytest.approx(0.0, abs=1e-12)


def test_pure_translation():
  e = _errors(np.eye(4), _pose(t=(3.0, 4.0, 0.0)))
  assert e["trans_m"][0] == pytest.approx(5.0) and e["center_m"][0] == pytest.approx(5.0)
  assert e["rot_deg"][0] == pytest.approx(0.0, abs=1e-12)


def test_rte_and_camera_centre_distance_differ():
  # Same t but R off by 90 deg about y: t_est = t_gt, while the centres -R^T t are (-1, 0, 0)
  # (gt) and (0, 0, -1) (est).
  e = _errors(_pose(_ry(90.0), (1.0, 0.0, 0.0)), _pose(t=(1.0, 0.0, 0.0)))
  assert e["trans_m"][0] == pytest.approx(0.0, abs=1e-12)
  assert e["center_m"][0] == pytest.approx(np.sqrt(2.0))
  assert e["rot_deg"][0] == pytest.approx(90.0)


@pytest.mark.parametrize("a,b,c", [(10.0, 20.0, 30.0), (-10.0, 20.0, -30.0), (40.0, -35.0, 5.0)])
def test_composed_rotation_euler_sum_exceeds_geodesic(a, b, c):
  # Extrinsic 'xzy' with angles (a, b, c) is R = Ry(c) Rz(b) Rx(a): the Euler sum is |a|+|b|+|c|.
  # The geodesic angle comes independently, from the quaternion product qy * qz * qx.
  D = _ry(c) @ _rz(b) @ _rx(a)
  q = _qmul(_qmul(_qaxis(1, c), _qaxis(2, b)), _qaxis(0, a))
  geodesic = np.degrees(2 * np.arctan2(np.linalg.norm(q[:3]), abs(q[3])))
  T_est = _random_pose(np.random.default_rng(0))
  e = _errors(T_est, T_est @ _pose(D))  # inv(T_est) T_gt = D
  assert e["rot_euler_sum_deg"][0] == pytest.approx(abs(a) + abs(b) + abs(c), abs=1e-8)
  assert e["rot_deg"][0] == pytest.approx(geodesic, abs=1e-8)
  assert e["rot_deg"][0] < e["rot_euler_sum_deg"][0] - 1.0
  assert e["trans_m"][0] == pytest.approx(0.0, abs=1e-9)


def test_euler_angles_match_scipy():
  Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
  rng = np.random.default_rng(1)
  R = np.stack([_quat_xyzw_matrix(rng.normal(size=4)) for _ in range(200)])
  expected = Rotation.from_matrix(R).as_euler("xzy", degrees=True)
  np.testing.assert_allclose(metrics.euler_xzy_deg(R), expected, atol=1e-7)
  lock = np.stack([_ry(30) @ _rz(90) @ _rx(10), _ry(30) @ _rz(-90) @ _rx(10)])
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # scipy warns about the gimbal lock
    expected = Rotation.from_matrix(lock).as_euler("xzy", degrees=True)
  np.testing.assert_allclose(metrics.euler_xzy_deg(lock), expected, atol=1e-6)
  np.testing.assert_allclose(metrics.euler_xzy_deg(lock), [[40, 90, 0], [-20, -90, 0]], atol=1e-6)


def test_rotation_error_is_free_of_the_quaternion_sign():
  q = np.array([0.3, -0.2, 0.5, 0.7])
  e = _errors(_pose(_quat_xyzw_matrix(q)), _pose(_quat_xyzw_matrix(-q)))
  assert e["rot_deg"][0] == pytest.approx(0.0, abs=1e-6)
  assert e["rot_euler_sum_deg"][0] == pytest.approx(0.0, abs=1e-6)
  assert _errors(np.eye(4), _pose(_ry(350.0)))["rot_deg"][0] == pytest.approx(10.0)
  assert _errors(np.eye(4), _pose(_ry(180.0)))["rot_deg"][0] == pytest.approx(180.0)


def test_failures_are_infinite_with_fallback_errors():
  T_gt = np.stack([_pose(t=(1.0, 0, 0)), _pose(_ry(30.0), (0, 0, 2.0)), _pose(t=(0, 3.0, 0))])
  T_est = T_gt.copy()
  T_est[1, 0, 0] = np.nan
  e = metrics.pose_errors(T_est, T_gt, failed=np.array([False, False, True]))
  np.testing.assert_array_equal(e["failed"], [False, True, True])
  for k in metrics.METRICS:
    assert e[k][0] == pytest.approx(0.0, abs=1e-12) and np.isinf(e[k][1:]).all()
  np.testing.assert_allclose(e["fallback_trans_m"], [1.0, 2.0, 3.0])  # the identity's errors
  np.testing.assert_allclose(e["fallback_rot_deg"], [0.0, 30.0, 0.0], atol=1e-12)
  T_init = np.stack([np.eye(4), np.full((4, 4), np.nan), _pose(t=(0, 1.0, 0))])
  e = metrics.pose_errors(T_est, T_gt, T_init=T_init)  # a non-finite T_init falls back to I
  np.testing.assert_allclose(e["fallback_trans_m"], [1.0, 2.0, 2.0])


def test_bad_inputs_raise_naming_them():
  with pytest.raises(ValueError, match="T_est"):
    metrics.pose_errors(np.eye(4)[None], np.eye(4)[None].repeat(2, 0))
  with pytest.raises(ValueError, match="T_est"):
    metrics.pose_errors(2 * np.eye(4)[None], np.eye(4)[None])  # finite but not rigid
  with pytest.raises(ValueError, match="T_gt"):
    metrics.pose_errors(np.eye(4)[None], np.full((1, 4, 4), np.nan))
  with pytest.raises(ValueError, match="failed"):
    metrics.pose_errors(np.eye(4)[None], np.eye(4)[None], failed=np.zeros(2, bool))


# summarize / tables -------------------------------------------------------------------------

def _hand_errors():
  # (t, r, r_euler): four successes and one failure whose fallback is (10 m, 90 deg).
  inf = np.inf
  t = np.array([0.5, 1.5, 1.9, 3.0, inf])
  return {"trans_m": t, "center_m": t.copy(), "rot_deg": np.array([1.0, 4.0, 6.0, 8.0, inf]),
          "rot_euler_sum_deg": np.array([1.0, 5.5, 6.0, 8.0, inf]),
          "failed": np.array([False, False, False, False, True]),
          "fallback_trans_m": np.full(5, 10.0), "fallback_center_m": np.full(5, 10.0),
          "fallback_rot_deg": np.full(5, 90.0), "fallback_rot_euler_sum_deg": np.full(5, 90.0)}


def test_summarize_hand_made_list():
  s = metrics.summarize(_hand_errors(), None, ((2.0, 5.0), (5.0, 10.0)))
  assert s["num_pairs"] == 5 and s["num_failed"] == 1
  assert s["trans_m"]["mean"] == pytest.approx((0.5 + 1.5 + 1.9 + 3.0 + 10.0) / 5)
  assert s["trans_m"]["median"] == pytest.approx(1.9)
  assert s["trans_m"]["std"] == pytest.approx(np.std([0.5, 1.5, 1.9, 3.0, 10.0]))
  assert s["trans_m"]["mean_success"] == pytest.approx(6.9 / 4)
  assert s["trans_m"]["median_success"] == pytest.approx(1.7)
  assert s["rot_deg"]["median"] == pytest.approx(6.0)
  assert s["recall"]["2m_5deg"] == {"rot_deg": pytest.approx(0.4),
                                    "rot_euler_sum_deg": pytest.approx(0.2)}
  assert s["recall"]["5m_10deg"]["rot_deg"] == pytest.approx(0.8)
  assert s["hits"]["2m_5deg"] == {"rot_deg": 2, "rot_euler_sum_deg": 1}
  # An extra failure flag turns the third pair into a miss.
  s2 = metrics.summarize(_hand_errors(), np.array([False, False, True, False, False]),
                         ((2.0, 5.0),))
  assert s2["num_failed"] == 2 and s2["trans_m"]["median"] == pytest.approx(3.0)
  # Without fallbacks, failures count as inf: the mean is inf, the median stays finite.
  bare = {k: v for k, v in _hand_errors().items() if not k.startswith("fallback_")}
  s3 = metrics.summarize(bare, None, ((2.0, 5.0),))
  assert np.isinf(s3["trans_m"]["mean"]) and s3["trans_m"]["median"] == pytest.approx(1.9)


def test_summarize_indoor_recall_uses_camera_centre():
  e = {"trans_m": np.zeros(4), "center_m": np.array([0.03, 0.04, 0.06, 0.01]),
       "rot_deg": np.array([1.0, 6.0, 1.0, 2.0]), "rot_euler_sum_deg": np.array([1.0, 6.0, 1, 2])}
  s = metrics.summarize(e, None, ((0.05, 5.0),), translation="center_m")
  assert s["recall"]["0.05m_5deg"]["rot_deg"] == pytest.approx(0.5)
  with pytest.raises(ValueError, match="translation"):
    metrics.summarize(e, None, ((0.05, 5.0),), translation="t")


def test_per_scene_table_mean_and_pooled_rows():
  a = _hand_errors()
  b = {k: v[:2] for k, v in _hand_errors().items()}  # two successes
  th = ((2.0, 5.0),)
  results = {"a": metrics.summarize(a, None, th), "b": metrics.summarize(b, None, th)}
  table = metrics.per_scene_table(results)
  mean, pooled = table["mean_over_scenes"], table["pooled"]
  assert mean["recall"]["2m_5deg"]["rot_deg"] == pytest.approx((0.4 + 1.0) / 2)
  assert pooled["recall"]["2m_5deg"]["rot_deg"] == pytest.approx(4 / 7)
  assert pooled["num_pairs"] == 7 and pooled["num_failed"] == 1
  exact = metrics.summarize(metrics.pool_errors([a, b]), None, th)
  for stat in ("mean", "std", "mean_success", "std_success"):
    assert pooled["trans_m"][stat] == pytest.approx(exact["trans_m"][stat])
  assert pooled["trans_m"]["median"] is None
  with_exact = metrics.per_scene_table(results, pooled=exact)
  assert with_exact["pooled"]["trans_m"]["median"] == pytest.approx(1.5)
  md = metrics.markdown_table(with_exact, "wide_baseline", title="KITTI")
  assert "| a | 3.38 / 1.90 |" in md and "all pairs" in md and "40.00 / 20.00" in md
  assert "1 / 5" in md and md.startswith("**KITTI**")
  indoor = {"chess": metrics.summarize(b, None, ((0.05, 5.0),), translation="center_m")}
  md = metrics.markdown_table(metrics.per_scene_table(indoor), "relocalization")
  assert "| chess | mean over scenes | pooled |" in md and "100.0 / 2.50 |" in md
  assert "Recall t<5 cm, r<5° [%] | 0.0 |" in md
  with pytest.raises(ValueError, match="layout"):
    metrics.markdown_table(with_exact, "kitti")


# protocols ----------------------------------------------------------------------------------

KITTI = Protocol("kitti", point_budget=100, voxel=0.5, image_scale=0.5, image_hw=(160, 512))


def test_perturbation_ranges_and_reproducibility():
  indices = range(500)
  Ps = np.stack([protocols.perturbation(KITTI, i) for i in indices])
  backwards = np.stack([protocols.perturbation(KITTI, i) for i in reversed(indices)])[::-1]
  np.testing.assert_array_equal(Ps, backwards)
  R, t = Ps[:, :3, :3], Ps[:, :3, 3]
  assert np.all(np.abs(t[:, [0, 2]]) <= 10.0) and np.all(t[:, 1] == 0.0)
  np.testing.assert_allclose(R[:, 1], np.tile([0.0, 1.0, 0.0], (500, 1)), atol=1e-15)
  np.testing.assert_allclose(R[:, :, 1], np.tile([0.0, 1.0, 0.0], (500, 1)), atol=1e-15)
  np.testing.assert_allclose(np.linalg.det(R), 1.0)
  yaw = np.arctan2(R[:, 0, 2], R[:, 0, 0])
  assert np.all((yaw > -np.pi) & (yaw <= np.pi)) and yaw.min() < -3.0 and yaw.max() > 3.0
  assert np.abs(t[:, [0, 2]]).max() > 9.5
  assert len({P.tobytes() for P in Ps}) == 500
  # The draws come from SeedSequence([index]) (CoFiI2P): yaw first, then tx, tz.
  rng = np.random.default_rng(np.random.SeedSequence([7]))
  assert yaw[7] == pytest.approx(np.pi * (1 - 2 * rng.random()))
  assert t[7, 0] == pytest.approx(rng.uniform(-10, 10))
  np.testing.assert_array_equal(protocols.perturbation(
      Protocol("reloc", perturbation="none"), 3), np.eye(4))
  with pytest.raises(ValueError, match="index"):
    protocols.perturbation(KITTI, -1)


def _scan_sample(hw=(370, 1226), num_points=400, seed=0):
  rng = np.random.default_rng(seed)
  h, w = hw
  T_cam_lidar = _pose(np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]) @ _rz(3.0), (0.1, -0.3, -0.5))
  return make_sample(images=np.zeros((1, h, w, 3), np.uint8),
                     intrinsics=np.array([[[700.0, 0, w / 2], [0, 700.0, h / 2], [0, 0, 1]]]),
                     T_cam0_cami=np.eye(4)[None], points=rng.uniform(-10, 10, (num_points, 3)),
                     T_cam0_scan=T_cam_lidar, is_metric=True, dataset="t", scene="s",
                     frames=("0",), intensity=rng.uniform(0, 1, num_points))


def test_prepare_sample_ground_truth_maps_back_onto_the_camera_frame():
  s = _scan_sample()
  out = protocols.prepare_sample(KITTI, s, 11)
  assert len(out.points) == 100 and out.intensity.shape == (100,)
  cam_original = s.points.astype(np.float64) @ s.T_cam0_scan[:3, :3].T.astype(np.float64) \
      + s.T_cam0_scan[:3, 3]
  T = out.T_cam0_scan.astype(np.float64)
  cam_prepared = out.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
  dist = np.linalg.norm(cam_prepared[:, None] - cam_original[None], axis=-1).min(1)
  assert dist.max() < 1e-5
  np.testing.assert_allclose(T, np.linalg.inv(protocols.perturbation(KITTI, 11)), atol=1e-5)
  A = protocols.scan_motion(KITTI, s.T_cam0_scan, 11)  # sensor origin in the prepared frame
  np.testing.assert_allclose(T[:3, :3] @ A[:3, 3] + T[:3, 3], s.T_cam0_scan[:3, 3], atol=1e-5)
  again = protocols.prepare_sample(KITTI, s, 11)
  np.testing.assert_array_equal(again.points, out.points)
  assert not np.allclose(protocols.prepare_sample(KITTI, s, 12).T_cam0_scan, out.T_cam0_scan)


def test_prepare_sample_in_the_sensor_frame_perturbs_the_extrinsic():
  """scan_frame="sensor": the scan keeps its LiDAR axes and the truth is P^-1 T (the rig's
  extrinsic perturbed), with the same P as the camera-frame protocol."""
  import dataclasses
  s = _scan_sample()
  sensor = dataclasses.replace(KITTI, scan_frame="sensor")
  out = protocols.prepare_sample(sensor, s, 11)
  P = protocols.perturbation(KITTI, 11)
  np.testing.assert_allclose(out.T_cam0_scan, np.linalg.inv(P) @ s.T_cam0_scan, atol=1e-5)
  cam_original = s.points.astype(np.float64) @ s.T_cam0_scan[:3, :3].T + s.T_cam0_scan[:3, 3]
  T = out.T_cam0_scan.astype(np.float64)
  cam_prepared = out.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
  assert np.linalg.norm(cam_prepared[:, None] - cam_original[None], axis=-1).min(1).max() < 1e-4
  with pytest.raises(ValueError, match="scan_frame"):
    Protocol("p", scan_frame="world")


def test_point_budget_repeats_or_keeps_all():
  s = _scan_sample(num_points=30)
  keep_all = protocols.subsample(Protocol("p", point_budget=100, voxel=None), s, 0)
  np.testing.assert_array_equal(keep_all.points, s.points)
  rep = protocols.subsample(Protocol("p", point_budget=100, voxel=None, repeat_points=True), s, 0)
  assert len(rep.points) == 100 and len(np.unique(rep.points, axis=0)) == 30
  reloc = Protocol("r", perturbation="none", point_budget=50, voxel=None, image="model")
  out = protocols.prepare_sample(reloc, s, 0)
  np.testing.assert_array_equal(out.T_cam0_scan, s.T_cam0_scan)  # the map is not moved


@pytest.mark.parametrize("hw,protocol,protocol_hw,model_hw", [
    ((370, 1226), KITTI, (160, 512), (154, 518)),
    ((376, 1241), KITTI, (160, 512), (154, 518)),
    ((900, 1600), Protocol("nus", crop_top=100, image_scale=0.2, image_hw=(160, 320)),
     (160, 320), (154, 322)),
    ((480, 640), Protocol("7s", perturbation="none", image="model"), None, (392, 518)),
])
def test_image_sizes(hw, protocol, protocol_hw, model_hw):
  s = _scan_sample(hw, num_points=10)
  if protocol_hw is not None:
    assert protocols.protocol_image(protocol, s).image_hw == protocol_hw
  out = protocols.prepare_image(protocol, s)
  assert out.image_hw == model_hw and out.images.shape == (1,) + model_hw + (3,)


def _bilinear(image, u, v):
  u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
  fu, fv = (u - u0)[:, None], (v - v0)[:, None]
  im = image.astype(np.float64)
  return ((1 - fu) * (1 - fv) * im[v0, u0] + fu * (1 - fv) * im[v0, u0 + 1]
          + (1 - fu) * fv * im[v0 + 1, u0] + fu * fv * im[v0 + 1, u0 + 1])


@pytest.mark.parametrize("protocol", [
    Protocol("p", crop_top=6, image_scale=0.5, image_hw=(40, 56)),  # then 42x56 for patch 14
    Protocol("m", image="model", model_long_side=98),
])
def test_intrinsics_follow_the_image_content(protocol):
  # The colour ramp (2u, 2v) records which original pixel every prepared pixel shows. A pixel
  # back-projected with the old K and projected with the new K must land on the same content.
  # With the correct K the error is below 0.2 px; shifting K by 0.25 px gives 0.5 px.
  h, w = 120, 120
  v, u = np.mgrid[:h, :w]
  image = np.stack([2 * u, 2 * v, np.full((h, w), 128)], -1).astype(np.uint8)
  K = np.array([[100.0, 0, 58.0], [0, 95.0, 61.0], [0, 0, 1]])
  s = make_sample(images=image[None], intrinsics=K[None], T_cam0_cami=np.eye(4)[None],
                  points=np.zeros((1, 3)), T_cam0_scan=np.eye(4), is_metric=True, dataset="t",
                  scene="s", frames=("0",))
  out = protocols.prepare_image(protocol, s)
  assert out.image_hw[0] % 14 == 0 and out.image_hw[1] % 14 == 0
  K1 = out.intrinsics[0].astype(np.float64)
  uu, vv = np.meshgrid(np.linspace(30, 90, 9), np.linspace(35, 85, 7))
  p1 = K1 @ np.linalg.inv(K) @ np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
  u1, v1 = p1[0] / p1[2], p1[1] / p1[2]
  oh, ow = out.image_hw
  assert np.all((u1 > 2) & (u1 < ow - 3) & (v1 > 2) & (v1 < oh - 3))
  colour = _bilinear(out.images[0], u1, v1) / 2
  np.testing.assert_allclose(colour[:, 0], uu.ravel(), atol=0.3)
  np.testing.assert_allclose(colour[:, 1], vv.ravel(), atol=0.3)


def test_protocol_validation_and_config():
  with pytest.raises(ValueError, match="perturbation"):
    Protocol("x", perturbation="so3")
  with pytest.raises(ValueError, match="thresholds"):
    Protocol("x", thresholds=())
  p = protocols.protocol_from_config({"name": "k", "image_hw": [160, 512],
                                      "thresholds": [[2, 5]]})
  assert p.image_hw == (160, 512) and p.thresholds == ((2.0, 5.0),)
  with pytest.raises(ValueError, match="unknown"):
    protocols.protocol_from_config({"name": "k", "budget": 3})
