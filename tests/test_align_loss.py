"""Reprojection loss: zero at the ground truth, PixLoc's penalty, gating, clamping, gradients."""

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax import align
from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align import synthetic

STRIDES = (4.0, 2.0, 1.0)


def _setup(batch=2):
  p = synthetic.make_problem(0, batch=batch, num_points=200, dim=4, image_hw=(60, 80),
                             level_scales=(1.0,))
  mask = jnp.ones(p.points.shape[:2], bool)
  return p, mask


def test_zero_at_ground_truth_and_matches_pixel_penalty():
  p, mask = _setup()
  T_levels = jnp.stack([p.T_gt] * 3)
  loss, err = align.reprojection_loss(p.T_gt, T_levels, p.T_gt, p.points, mask, p.K,
                                      p.image_hw, STRIDES)
  np.testing.assert_allclose(np.asarray(loss), 0.0, atol=1e-5)
  # A rotation about y moving points by about 3 px, against a brute-force mean of the penalty.
  T_rot = geo.matmul(geo.se3_exp(jnp.array([0, 0, 0, 0, 3.0 / float(p.K[0, 0, 0]), 0])), p.T_gt)
  T_levels = jnp.stack([T_rot] * 3)
  loss, err = align.reprojection_loss(p.T_gt, T_levels, p.T_gt, p.points, mask, p.K,
                                      p.image_hw, STRIDES, align.ReprojectionLossConfig(gate=False))
  uv_gt, vis = geo.project(geo.transform(p.T_gt, p.points), p.K, p.image_hw)
  uv, _ = geo.project(geo.transform(T_rot, p.points), p.K, p.image_hw)
  e = np.sum((np.asarray(uv) - np.asarray(uv_gt))**2, -1)
  expected = np.array([np.mean((np.sqrt(e[b] + 4) - 2)[np.asarray(vis[b])]) for b in range(2)])
  np.testing.assert_allclose(np.asarray(err[0]), expected, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(loss), expected, rtol=1e-5)
  assert 0.5 < expected.mean() < 3.0


def test_clamp_gate_and_min_points():
  p, mask = _setup()
  far = geo.matmul(geo.se3_exp(jnp.array([0, 0, 0, 0, 0.3, 0.0])), p.T_gt)  # ~17 degrees
  near = p.T_gt
  T_levels = jnp.stack([far, near, near])
  cfg = align.ReprojectionLossConfig(clamp=50.0, gate=True)
  loss, err = align.reprojection_loss(p.T_gt, T_levels, p.T_gt, p.points, mask, p.K,
                                      p.image_hw, STRIDES, cfg)
  assert np.all(np.asarray(err[0]) <= 50.0)
  # Level 0 failed (error > 3 * 4 px): level 1 is gated off, level 2 counts (level 1 succeeded).
  np.testing.assert_allclose(np.asarray(loss), np.asarray(err[0]) / 3, rtol=1e-5)
  few = mask.at[:, 9:].set(False)
  loss_few, _ = align.reprojection_loss(p.T_gt, T_levels, p.T_gt, p.points, few, p.K,
                                        p.image_hw, STRIDES, cfg)
  np.testing.assert_array_equal(np.asarray(loss_few), 0.0)


def test_loss_gradient_reaches_features_through_refinement():
  p = synthetic.make_problem(1, num_points=300, dim=8, image_hw=(60, 80))
  T_init = synthetic.perturb(p.T_gt, 2.0, 0.2, np.random.default_rng(0))
  mask = jnp.ones(p.points.shape[:2], bool)

  def loss_fn(levels):
    out = align.refine(T_init, p.points, levels, p.K, p.image_hw, align.AlignConfig(), 0.1)
    loss, _ = align.reprojection_loss(p.T_gt, out.T_levels, T_init, p.points, mask, p.K,
                                      p.image_hw, p.level_strides)
    return jnp.mean(loss)

  loss, grads = jax.jit(jax.value_and_grad(loss_fn))(p.levels)
  assert np.isfinite(float(loss))
  for lv in grads:
    for g in lv:
      assert np.isfinite(np.asarray(g)).all()
  assert np.abs(np.asarray(grads[-1].image_features)).max() > 0


def test_depth_weight_sees_what_pixels_do_not():
  """Pushing the scan 5 % further away barely moves pixels; depth_weight adds w f dz / z_gt."""
  p, mask = _setup()
  p_gt = np.asarray(geo.transform(p.T_gt, p.points), np.float64)
  dz = 0.05 * float(np.median(p_gt[..., 2]))
  T_far = geo.matmul(geo.se3_exp(jnp.array([0, 0, dz, 0, 0, 0])), p.T_gt)
  T_levels = jnp.stack([T_far] * 3)
  config = lambda w: align.ReprojectionLossConfig(gate=False, depth_weight=w)
  _, pixels = align.reprojection_loss(p.T_gt, T_levels, p.T_gt, p.points, mask, p.K,
                                      p.image_hw, STRIDES, config(0.0))
  _, both = align.reprojection_loss(p.T_gt, T_levels, p.T_gt, p.points, mask, p.K,
                                    p.image_hw, STRIDES, config(2.0))
  uv_gt, vis = geo.project(jnp.asarray(p_gt, jnp.float32), p.K, p.image_hw)
  uv, _ = geo.project(geo.transform(T_far, p.points), p.K, p.image_hw)
  f = np.mean(np.asarray(geo.focal_center(p.K)[0]), -1)[:, None]
  e = (np.sum((np.asarray(uv, np.float64) - np.asarray(uv_gt))**2, -1)
       + (2.0 * f * dz / p_gt[..., 2])**2)
  expected = np.array([np.mean((np.sqrt(e[b] + 4) - 2)[np.asarray(vis[b])]) for b in range(2)])
  np.testing.assert_allclose(np.asarray(both[0]), expected, rtol=1e-4)
  assert float(jnp.min(both[0] - pixels[0])) > 1.0  # the depth error dominates
