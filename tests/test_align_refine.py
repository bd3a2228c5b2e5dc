"""The damped GN step and the unrolled coarse-to-fine refinement: parity, convergence,
gradients, and bad input."""

import functools

import jax
import jax.numpy as jnp
import jaxopt
import numpy as np
import pytest
from jax.test_util import check_grads

from drs_vpt_jax import align
from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align import synthetic

CONSISTENT = align.AlignConfig(normalize_features=False)  # synthetic features are exact samples


@functools.lru_cache(maxsize=None)  # one traced program per set-up, shared by the tests
def _refine(config=CONSISTENT, damping=0.0):
  return jax.jit(lambda T, P, levels, K, hw: align.refine(T, P, levels, K, hw, config, damping),
                 static_argnums=4)


def test_undamped_step_equals_jaxopt_gauss_newton():
  p = synthetic.make_problem(0, num_points=300, dim=8, image_hw=(60, 80), level_scales=(1.0,),
                             corr_px=(3.0,))
  T = synthetic.perturb(p.T_gt, 2.0, 0.2, np.random.default_rng(0))[0]
  lvl = jax.tree.map(lambda x: x[0], p.levels[0])
  P, K = p.points[0], p.K[0]
  config = align.AlignConfig()
  kernel = config.robust
  xi, ok, _ = jax.jit(align.gn_step, static_argnums=5)(T, P, lvl, K, 0.0, config)

  # The same least-squares problem for jaxopt: IRLS weights and validity frozen at T,
  # residual sqrt(w) (F_P / |F_P| - s / |s|), s = F_I(pi(exp(xi) T P)) (the default config
  # normalises after sampling), with jaxopt's own autodiff Jacobian.
  lin = align.linearize(T, P, *lvl, K, normalize=True)
  w = lin.weight * kernel(jnp.sum(lin.residual**2, -1))[1]
  unit = align.residuals.l2_normalize  # |x| clamped at 1e-6: no NaN off the map

  def residual(x):
    uv, _ = geo.project(geo.transform(geo.matmul(geo.se3_exp(x), T), P), K, (60, 80))
    r = unit(lvl.point_features) - unit(geo.bilinear_sample(lvl.image_features, uv)[0])
    return (jnp.sqrt(w)[:, None] * jnp.where(lin.valid[:, None], r, 0.0)).ravel()

  ref = jax.jit(lambda x0: jaxopt.GaussNewton(residual_fun=residual, maxiter=1).run(x0).params)(
      jnp.zeros(6))  # one program: op by op, its hundreds of small ops compile one by one
  assert bool(ok)
  np.testing.assert_allclose(np.asarray(xi), np.asarray(ref), atol=1e-5 * np.abs(ref).max())


def test_damped_step_is_marquardt_and_learned_damping_parameterisation():
  rng = np.random.default_rng(0)
  A = rng.normal(size=(40, 6)) * np.array([1, 1, 1, 100, 100, 100])
  H, g = A.T @ A, A.T @ rng.normal(size=40)
  lam = np.array([0.1, 0.2, 0.3, 1.0, 2.0, 0.5])
  with jax.enable_x64(True):
    xi, ok = align.damped_step(jnp.asarray(H), jnp.asarray(g), jnp.asarray(lam))
  expected = -np.linalg.solve(H + np.diag(lam * np.diag(H)), g)
  assert bool(ok)
  np.testing.assert_allclose(np.asarray(xi), expected, rtol=1e-9)
  np.testing.assert_allclose(float(align.damping_from_logit(jnp.zeros(()))), 10**-0.5, rtol=1e-6)
  np.testing.assert_allclose(np.asarray(align.damping_from_logit(jnp.array([-30.0, 30.0]))),
                             [1e-6, 1e5], rtol=1e-5)


@pytest.mark.parametrize("H,g", [
    (np.zeros((6, 6)), np.zeros(6)),  # no information at all
    (np.diag([1.0, 1, 1, 1, 1, 0]), np.ones(6)),  # one unconstrained direction
    (np.outer(np.arange(1.0, 7), np.arange(1.0, 7)), np.ones(6)),  # rank one
    (np.full((6, 6), np.nan), np.ones(6)),
    (np.eye(6), np.full(6, np.inf)),
])
def test_damped_step_fails_cleanly_on_singular_or_nonfinite_systems(H, g):
  for damping in (0.0, 0.3):
    step = jax.jit(align.damped_step)
    xi, ok = step(jnp.asarray(H, jnp.float32), jnp.asarray(g, jnp.float32), damping)
    assert not bool(ok)
    np.testing.assert_array_equal(np.asarray(xi), np.zeros(6))
    grad = jax.grad(lambda h: jnp.sum(step(h, jnp.asarray(g, jnp.float32), damping)[0]))(
        jnp.asarray(H, jnp.float32))
    assert np.isfinite(np.asarray(grad)).all()


def test_refinement_converges_from_wide_perturbation():
  """5 degrees and 10 % of the mean scene depth (8 m) -> < 0.05 deg and < 0.1 % of depth."""
  p = synthetic.make_problem(3, batch=8, num_points=1500, dim=16, image_hw=(120, 160))
  T_init = synthetic.perturb(p.T_gt, 5.0, 0.8, np.random.default_rng(7))
  out = _refine()(T_init, p.points, p.levels, p.K, p.image_hw)
  rot0, _ = geo.pose_error(T_init, p.T_gt)
  rot, trans = geo.pose_error(out.T_cam_scan, p.T_gt)
  np.testing.assert_allclose(np.rad2deg(np.asarray(rot0)), 5.0, rtol=1e-4)
  assert np.rad2deg(np.asarray(rot)).max() < 0.05
  assert np.asarray(trans).max() < 0.001 * 8.0
  assert not np.asarray(out.failed).any()
  assert out.T_levels.shape == (3, 8, 4, 4) and out.trace.cost.shape == (3, 8, 5)
  cost = np.asarray(out.trace.cost)
  assert np.all(cost[-1, :, -1] < 1e-3 * cost[0, :, 0])  # energy falls by > 1000x


def test_gradients_through_unrolled_coarse_to_fine_refinement():
  """check_grads (float64, forward and reverse) w.r.t. every feature and weight input."""
  with jax.enable_x64(True):
    p = synthetic.make_problem(1, num_points=48, dim=4, image_hw=(40, 56))
    f64 = lambda x: jnp.asarray(x, jnp.float64)
    T_init = f64(synthetic.perturb(p.T_gt, 1.5, 0.1, np.random.default_rng(2)))
    config = align.AlignConfig(num_iters=2, detach_between_levels=False)
    levels = jax.tree.map(f64, p.levels)

    def refined(levels):
      out = align.refine(T_init, f64(p.points), levels, f64(p.K), p.image_hw, config, 0.1)
      return out.T_levels

    refined = jax.jit(refined)  # one compile per transformation, not an op-by-op trace
    assert not np.asarray(refined(levels)).std() == 0
    check_grads(refined, (levels,), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-6,
                rtol=1e-5)


def test_detach_stops_gradient_between_levels_and_damping_is_trainable():
  p = synthetic.make_problem(2, num_points=200, dim=8, image_hw=(60, 80))
  T_init = synthetic.perturb(p.T_gt, 2.0, 0.2, np.random.default_rng(0))

  def fine_pose_sum(levels, theta):
    out = align.refine(T_init, p.points, levels, p.K, p.image_hw, align.AlignConfig(),
                       align.damping_from_logit(theta))
    return jnp.sum(out.T_levels[-1] * jnp.arange(16.0).reshape(4, 4))

  g_levels, g_theta = jax.jit(jax.grad(fine_pose_sum, argnums=(0, 1)))(p.levels, jnp.zeros((3, 6)))
  assert np.all(np.asarray(g_levels[0].point_features) == 0)  # coarse level: detached
  assert np.abs(np.asarray(g_levels[-1].point_features)).max() > 0
  g_theta = np.asarray(g_theta)
  assert np.isfinite(g_theta).all() and np.all(g_theta[:2] == 0) and np.abs(g_theta[2]).max() > 0


def _corrupt(p, which):
  levels = list(p.levels)
  points = p.points
  rep = lambda i, **kw: levels.__setitem__(i, levels[i]._replace(**kw))
  for i, lv in enumerate(levels):
    if which == "nan_point_features":
      rep(i, point_features=jnp.full_like(lv.point_features, jnp.nan))
    elif which == "inf_image_features":
      rep(i, image_features=jnp.full_like(lv.image_features, jnp.inf))
    elif which == "zero_weights":
      rep(i, point_weights=jnp.zeros_like(lv.point_weights))
    elif which == "constant_image_features":  # zero feature gradient: H = 0
      rep(i, image_features=jnp.ones_like(lv.image_features))
    elif which == "nine_points":
      rep(i, point_weights=lv.point_weights.at[:, 9:].set(0.0))
  if which == "nan_points":
    points = jnp.full_like(points, jnp.nan)
  elif which == "behind_camera":  # mirror every point through the camera centre
    p_cam = geo.transform(p.T_gt, points)
    points = geo.transform(geo.inverse(p.T_gt), -p_cam)
  elif which == "single_location":  # every point at one place: rank-2 Hessian
    points = jnp.broadcast_to(points[:, :1], points.shape)
  return levels, points


@pytest.mark.parametrize("which", ["nan_point_features", "inf_image_features", "zero_weights",
                                   "constant_image_features", "nine_points", "nan_points",
                                   "behind_camera", "single_location"])
def test_bad_input_keeps_pose_flags_failure_and_stays_finite(which):
  p = synthetic.make_problem(4, batch=2, num_points=300, dim=8, image_hw=(60, 80))
  T_init = synthetic.perturb(p.T_gt, 2.0, 0.2, np.random.default_rng(1))
  levels, points = _corrupt(p, which)
  # Element 0 is corrupted, element 1 is left clean: vmap must keep them independent.
  levels = [jax.tree.map(lambda bad, good: bad.at[1].set(good[1]), a, b)
            for a, b in zip(levels, p.levels)]
  points = points.at[1].set(p.points[1])
  out = _refine()(T_init, points, levels, p.K, p.image_hw)
  for x in jax.tree.leaves(out):
    assert np.isfinite(np.asarray(x, np.float64)).all()
  assert bool(out.failed[0])
  np.testing.assert_array_equal(np.asarray(out.T_cam_scan[0]), np.asarray(T_init[0]))
  assert not bool(out.failed[1])
  rot, _ = geo.pose_error(out.T_cam_scan[1], p.T_gt[1])
  assert np.rad2deg(float(rot)) < 0.05


def test_partially_corrupt_points_are_ignored():
  p = synthetic.make_problem(5, num_points=400, dim=8, image_hw=(60, 80))
  T_init = synthetic.perturb(p.T_gt, 3.0, 0.3, np.random.default_rng(2))
  points = p.points.at[:, ::10].set(jnp.nan)
  out = _refine()(T_init, points, p.levels, p.K, p.image_hw)
  rot, _ = geo.pose_error(out.T_cam_scan, p.T_gt)
  assert not bool(out.failed[0]) and np.rad2deg(float(rot[0])) < 0.05


def test_initial_pose_scales_translation_and_stops_scale_gradient():
  q = jnp.array([0.1, -0.2, 0.3, 0.9])
  t = jnp.array([1.0, 2.0, -0.5])
  T = align.initial_pose(q, t, jnp.array(2.5))
  np.testing.assert_allclose(np.asarray(geo.translation(T)), 2.5 * np.asarray(t), rtol=1e-6)
  np.testing.assert_allclose(np.asarray(geo.rotation(T)), np.asarray(geo.quat_to_matrix(q)))
  g_s, g_t = jax.grad(lambda s, t: jnp.sum(align.initial_pose(q, t, s)), argnums=(0, 1))(
      jnp.array(2.5), t)
  assert float(g_s) == 0.0 and np.all(np.asarray(g_t) == 2.5)


def test_map_and_vmap_over_the_batch_agree():
  p = synthetic.make_problem(6, batch=3, num_points=300, dim=8, image_hw=(60, 80))
  T_init = synthetic.perturb(p.T_gt, 2.0, 0.2, np.random.default_rng(3))
  outs = [_refine(align.AlignConfig(normalize_features=False, batch_mode=m))(
      T_init, p.points, p.levels, p.K, p.image_hw) for m in ("map", "vmap")]
  for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])):
    np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), atol=1e-5)
  with pytest.raises(ValueError, match="batch_mode"):
    align.AlignConfig(batch_mode="pmap")


def test_shared_gauss_newton_is_one_correction_for_all_frames():
  """Frames of two rigs (different T_gt) whose guesses share one error D: the summed normal
  equations recover D for both. One frame equals `gauss_newton`; a frame given twice equals it
  given once (H and g double, the Gauss-Newton step does not change)."""
  from drs_vpt_jax.align.gauss_newton import gauss_newton, shared_gauss_newton
  p = synthetic.make_problem(7, batch=2, num_points=400, dim=8, image_hw=(60, 80),
                             level_scales=(1.0,), corr_px=(6.0,))
  D = synthetic.perturb(jnp.eye(4)[None], 1.5, 0.1, np.random.default_rng(4))[0]
  T_init = geo.matmul(D, p.T_gt)
  config = align.AlignConfig(normalize_features=False, num_iters=8)
  solve = jax.jit(lambda T, P, level, K: shared_gauss_newton(T, P, level, K, 0.0, config))
  T, failed, _ = solve(T_init, p.points, p.levels[0], p.K)
  rot, trans = geo.pose_error(T, p.T_gt)
  assert not bool(failed) and float(jnp.max(rot)) < 1e-3 and float(jnp.max(trans)) < 1e-3
  one = lambda x: jax.tree.map(lambda a: a[:1], x)
  T_1, _, _ = solve(T_init[:1], p.points[:1], one(p.levels[0]), p.K[:1])
  T_gn, _, _ = jax.jit(lambda *a: gauss_newton(*a, 0.0, config))(
      T_init[0], p.points[0], jax.tree.map(lambda a: a[0], p.levels[0]), p.K[0])
  np.testing.assert_allclose(np.asarray(T_1[0]), np.asarray(T_gn), atol=1e-6)
  twice = lambda x: jax.tree.map(lambda a: jnp.concatenate([a[:1], a[:1]]), x)
  T_2, _, _ = solve(twice(T_init), twice(p.points), twice(p.levels[0]), twice(p.K))
  np.testing.assert_allclose(np.asarray(T_2), np.asarray(jnp.concatenate([T_1, T_1])), atol=1e-5)
