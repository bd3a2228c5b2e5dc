"""The training losses against direct NumPy implementations, and their invariances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drs_vpt_jax import losses
from drs_vpt_jax.models.drs_vpt import DRSVPTOutput, Pyramids, ScanOutputs, ViewOutputs

B, V, H, W, N = 2, 2, 4, 5, 7


def _rotation(rng):
  q = rng.normal(size=4)
  x, y, z, w = q / np.linalg.norm(q)
  return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _pose(rng):
  T = np.eye(4)
  T[:3, :3], T[:3, 3] = _rotation(rng), rng.normal(size=3)
  return T


def _batch(rng):
  K = np.tile(np.array([[4.0, 0, 2.0], [0, 4.0, 1.5], [0, 0, 1]]), (B, V, 1, 1))
  depth = rng.uniform(1, 5, (B, V, H, W))
  depth[0, 1, :2] = 0.0  # invalid pixels
  T = np.stack([np.stack([np.eye(4), _pose(rng)]) for _ in range(B)])
  valid = np.ones((B, 16), bool)
  valid[1, 10:] = False
  coord = rng.normal(size=(B, 16, 3)) * 3
  return {"intrinsics": K, "depth": depth, "has_depth": np.array([True, True]),
          "T_cam0_cami": T, "T_cam0_scan": np.stack([_pose(rng) for _ in range(B)]),
          "is_metric": np.array([True, False]), "images": np.zeros((B, V, H, W, 3), np.uint8),
          "scan": {"valid_0": valid, "coord_0": coord}}


def _output(rng):
  q = rng.normal(size=(B, V, 4))
  rays = rng.normal(size=(B, V, H, W, 3))
  views = ViewOutputs(q / np.linalg.norm(q, axis=-1, keepdims=True), rng.normal(size=(B, V, 3)),
                      rays / np.linalg.norm(rays, axis=-1, keepdims=True),
                      rng.uniform(0.5, 3, (B, V, H, W)), 1 + rng.uniform(0, 2, (B, V, H, W)),
                      rng.normal(size=(B, V, H, W)), rng.normal(size=(B, V, H, W, 3)),
                      rng.normal(size=(B, V, H, W, 3)))
  qs = rng.normal(size=(B, 4))
  scan = ScanOutputs(rng.normal(size=(B, 16, 3)), 1 + rng.uniform(0, 2, (B, 16)),
                     qs / np.linalg.norm(qs, axis=-1, keepdims=True), rng.normal(size=(B, 3)),
                     np.ones((B, 16), bool))
  return DRSVPTOutput(rng.uniform(0.5, 2, B), views, scan, Pyramids([], [], [], []), None, None)


def _to_jnp(tree):
  return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if np.asarray(x).dtype.kind == "f"
                      else jnp.asarray(x), tree)


def _flog(x):
  n = np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
  return x / n * np.log1p(n)


def _quat(R):
  """(x, y, z, w) of a rotation matrix, via the largest-component rule (float64)."""
  from scipy.spatial.transform import Rotation
  return Rotation.from_matrix(R).as_quat()


def _numpy_losses(out, batch, alpha=0.2):
  """Direct implementation of the paper's equations, per sample, in float64."""
  res = {k: [] for k in ("pointmap", "rays", "rot", "translation", "depth", "lpm", "scale")}
  for b in range(B):
    K = batch["intrinsics"][b, 0]
    v, u = np.mgrid[:H, :W]
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    gt = {"X": [], "L": [], "D": [], "R": [], "valid": []}
    for i in range(V):
      z = batch["depth"][b, i]
      T = batch["T_cam0_cami"][b, i]
      L = z[..., None] * ray
      gt["L"].append(L)
      gt["X"].append(L @ T[:3, :3].T + T[:3, 3])
      gt["D"].append(z * np.linalg.norm(ray, axis=-1))
      gt["R"].append(ray / np.linalg.norm(ray, axis=-1, keepdims=True))
      gt["valid"].append(z > 0)
    valid_s = batch["scan"]["valid_0"][b]
    Ts = batch["T_cam0_scan"][b]
    Xs = batch["scan"]["coord_0"][b] @ Ts[:3, :3].T + Ts[:3, 3]
    dists = [np.linalg.norm(X[m], axis=-1) for X, m in zip(gt["X"], gt["valid"])]
    z_hat = np.concatenate(dists + [np.linalg.norm(Xs[valid_s], axis=-1)]).mean()
    pv = out.views
    pred_d = [np.linalg.norm(pv.world_points[b, i][gt["valid"][i]], axis=-1) for i in range(V)]
    z_til = np.concatenate(pred_d + [np.linalg.norm(out.scan.points_tilde[b][valid_s], axis=-1)]).mean()
    l2 = lambda r: np.linalg.norm(r, axis=-1)
    acc = {k: 0.0 for k in res}
    for i in range(V):
      m = gt["valid"][i]
      acc["rays"] += l2(gt["R"][i] - pv.rays[b, i]).mean()
      q_gt = _quat(batch["T_cam0_cami"][b, i][:3, :3])
      acc["rot"] += min(l2(q_gt - pv.quat[b, i]), l2(-q_gt - pv.quat[b, i]))
      acc["translation"] += l2(batch["T_cam0_cami"][b, i][:3, 3] / z_hat - pv.t_tilde[b, i] / z_til)
      acc["depth"] += np.abs(np.log1p(gt["D"][i] / z_hat) - np.log1p(pv.depth[b, i] / z_til))[m].mean()
      acc["lpm"] += l2(_flog(gt["L"][i] / z_hat) - _flog(pv.local_points[b, i] / z_til))[m].mean()
      C = pv.confidence[b, i]
      e = l2(_flog(gt["X"][i] / z_hat) - _flog(pv.world_points[b, i] / z_til))
      acc["pointmap"] += (C * e - alpha * np.log(C))[m].mean()
    q_gt = _quat(Ts[:3, :3])
    acc["rot"] += min(l2(q_gt - out.scan.quat[b]), l2(-q_gt - out.scan.quat[b]))
    acc["translation"] += l2(Ts[:3, 3] / z_hat - out.scan.t_tilde[b] / z_til)
    Cs = out.scan.confidence[b]
    e = l2(_flog(Xs / z_hat) - _flog(out.scan.points_tilde[b] / z_til))
    acc["pointmap"] += (Cs * e - alpha * np.log(Cs))[valid_s].mean()
    if batch["is_metric"][b]:
      acc["scale"] = abs(np.log1p(z_hat) - np.log1p(out.scale[b] * z_til))
    for k in res:
      res[k].append(acc[k])
  return {k: np.array(v) for k, v in res.items()}


@pytest.fixture(scope="module")
def problem():
  rng = np.random.default_rng(0)
  return _output(rng), _batch(rng)


def test_every_term_matches_numpy(problem):
  out, batch = problem
  got = losses.geometry_losses(_to_jnp(out), losses.GroundTruth(_to_jnp(batch)),
                               losses.LossConfig())
  want = _numpy_losses(out, batch)
  for k, v in want.items():
    # float32 against float64 on O(1) values: 1e-5 relative.
    np.testing.assert_allclose(got[k], v, rtol=1e-5, atol=1e-5, err_msg=k)


def test_quaternion_sign_does_not_matter(problem):
  out, batch = problem
  flipped = out._replace(views=out.views._replace(quat=-out.views.quat),
                         scan=out.scan._replace(quat=-out.scan.quat))
  gt = losses.GroundTruth(_to_jnp(batch))
  a = losses.geometry_losses(_to_jnp(out), gt, losses.LossConfig())["rot"]
  b = losses.geometry_losses(_to_jnp(flipped), gt, losses.LossConfig())["rot"]
  np.testing.assert_allclose(a, b, rtol=1e-6)


def test_scaling_prediction_and_ground_truth_leaves_geometry_terms(problem):
  out, batch = problem
  scaled_out = out._replace(
      views=out.views._replace(t_tilde=3 * out.views.t_tilde, depth=3 * out.views.depth,
                               local_points=3 * out.views.local_points,
                               world_points=3 * out.views.world_points),
      scan=out.scan._replace(points_tilde=3 * out.scan.points_tilde, t_tilde=3 * out.scan.t_tilde))
  T = batch["T_cam0_cami"].copy()
  T[..., :3, 3] *= 0.5
  Ts = batch["T_cam0_scan"].copy()
  Ts[..., :3, 3] *= 0.5
  scaled_batch = dict(batch, depth=0.5 * batch["depth"], T_cam0_cami=T, T_cam0_scan=Ts,
                      scan={"valid_0": batch["scan"]["valid_0"],
                            "coord_0": 0.5 * batch["scan"]["coord_0"]})
  cfg = losses.LossConfig()
  a = losses.geometry_losses(_to_jnp(out), losses.GroundTruth(_to_jnp(batch)), cfg)
  b = losses.geometry_losses(_to_jnp(scaled_out), losses.GroundTruth(_to_jnp(scaled_batch)), cfg)
  for k in ("pointmap", "rays", "rot", "translation", "depth", "lpm"):
    np.testing.assert_allclose(a[k], b[k], rtol=1e-4, err_msg=k)


def test_scale_term_reaches_only_the_scale(problem):
  out, batch = problem
  gt = losses.GroundTruth(_to_jnp(batch))

  def scale_loss(world, scale):
    o = _to_jnp(out)
    o = o._replace(scale=scale, views=o.views._replace(world_points=world))
    return jnp.sum(losses.geometry_losses(o, gt, losses.LossConfig())["scale"])

  g_world, g_scale = jax.grad(scale_loss, (0, 1))(jnp.asarray(out.views.world_points, jnp.float32),
                                                  jnp.asarray(out.scale, jnp.float32))
  assert float(jnp.abs(g_world).max()) == 0.0  # sg(z~): no gradient into the point maps
  assert float(jnp.abs(g_scale[0])) > 0 and float(g_scale[1]) == 0.0  # sample 1 is not metric


def test_barron_criterion_matches_mapanything():
  r = np.random.default_rng(3).normal(size=(10, 3)) * 0.1
  got = losses.criterion(jnp.asarray(r), losses.LossConfig(criterion="barron"))
  e2 = np.sum((r / 0.05)**2, -1)
  np.testing.assert_allclose(got, 3 * ((e2 / 1.5 + 1)**0.25 - 1), rtol=1e-5)
  with pytest.raises(ValueError):
    losses.LossConfig(criterion="l1")
