"""Residuals, analytic Jacobian, robust weights and normal equations of one level."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drs_vpt_jax import align
from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align import synthetic


# Jitted: eagerly, every operation of a linearization is a compile of its own (seconds each test).
_linearize = jax.jit(align.linearize)
_normal_equations = jax.jit(align.normal_equations, static_argnums=1)
_accumulate = jax.jit(align.accumulate_normal_equations, static_argnums=4)


def _level_problem(dtype, seed=0, n=300):
  """One element of a small synthetic problem, perturbed off the ground truth."""
  p = synthetic.make_problem(seed, num_points=n, dim=8, image_hw=(60, 80), level_scales=(1.0,),
                             corr_px=(3.0,))
  T = synthetic.perturb(p.T_gt, 2.0, 0.2, np.random.default_rng(seed))[0]
  lvl = jax.tree.map(lambda x: jnp.asarray(x[0], dtype), p.levels[0])
  cast = lambda x: jnp.asarray(x, dtype)
  return cast(T), cast(p.points[0]), *lvl, cast(p.K[0])


@pytest.mark.parametrize("kernel", [align.RobustKernel("l2"), align.RobustKernel("cauchy", 0.1),
                                    align.RobustKernel("barron", 0.5, alpha=1.0),
                                    align.RobustKernel("barron", 0.5, alpha=-2.0),
                                    align.RobustKernel("huber", 0.3)])
def test_robust_weight_is_derivative_of_rho(kernel):
  with jax.enable_x64(True):
    s = jnp.linspace(1e-4, 4.0, 57)
    rho, weight = kernel(s)
    drho = jax.vmap(jax.grad(lambda x: kernel(x)[0]))(s)
    np.testing.assert_allclose(np.asarray(weight), np.asarray(drho), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(kernel(jnp.zeros(1))[1]), 1.0)  # rho'(0) = 1


def test_cauchy_is_pixloc_scaled_barron_and_barron_limits():
  s = jnp.linspace(0, 4, 9)
  _, w = align.RobustKernel("cauchy", 0.1)(s)
  np.testing.assert_allclose(np.asarray(w), 1 / (1 + 50 * np.asarray(s)), rtol=1e-6)
  np.testing.assert_allclose(np.asarray(align.RobustKernel("barron", 0.1, 0.0)(s)[0]),
                             np.asarray(align.RobustKernel("cauchy", 0.1)(s)[0]), rtol=1e-6)
  np.testing.assert_allclose(np.asarray(align.RobustKernel("barron", 0.1, 2.0)(s)[0]), s)
  # alpha = 1, c = 2, divided by 4: PixLoc's reprojection penalty sqrt(s + 4) - 2.
  np.testing.assert_allclose(np.asarray(align.RobustKernel("barron", 2.0, 1.0)(s)[0]) / 4,
                             np.sqrt(np.asarray(s) + 4) - 2, rtol=1e-6, atol=1e-7)
  with pytest.raises(ValueError, match="robust kernel name"):
    align.RobustKernel("tukey")


@pytest.mark.parametrize("normalize", [False, True], ids=["raw", "normalized"])
def test_residual_jacobian_matches_finite_differences_float64(normalize):
  with jax.enable_x64(True):
    T, P, fp, wp, fi, wi, K = _level_problem(jnp.float64)
    if normalize:  # maps of varying norm, so that normalising after sampling matters
      fi = fi * (1.5 + jnp.sin(jnp.arange(fi.shape[1]) / 7.0))[None, :, None]
    linearize = jax.jit(functools.partial(align.linearize, normalize=normalize))
    lin = linearize(T, P, fp, wp, fi, wi, K)
    J = np.asarray(align.jacobian(lin))

    @jax.jit
    def residual(xi):
      return linearize(geo.matmul(geo.se3_exp(xi), T), P, fp, wp, fi, wi, K).residual

    eps = 1e-6
    fd = np.stack([(np.asarray(residual(jnp.asarray(e))) - np.asarray(residual(jnp.asarray(-e))))
                   / (2 * eps) for e in np.eye(6) * eps], -1)
    # Compare points valid and > 1e-3 px from a bilinear cell boundary (FD moves u by ~1e-4 px).
    uv, _ = geo.project(geo.transform(T, P), K, fi.shape[:2])
    frac = np.asarray(uv) % 1.0
    keep = np.asarray(lin.valid) & np.all((frac > 1e-3) & (frac < 1 - 1e-3), -1)
    assert keep.sum() > 200
    err = np.abs(J[keep] - fd[keep]).max() / np.abs(fd[keep]).max()
    assert err < 1e-6, err


def test_fused_normal_equations_equal_full_jacobian_form():
  with jax.enable_x64(True):
    T, P, fp, wp, fi, wi, K = _level_problem(jnp.float64, seed=1)
    lin = _linearize(T, P, fp, wp, fi, wi, K)
    kernel = align.RobustKernel("cauchy", 0.1)
    ne = _normal_equations(lin, kernel)
    J = np.asarray(align.jacobian(lin))
    r = np.asarray(lin.residual)
    w = np.asarray(lin.weight) * np.asarray(kernel(jnp.sum(lin.residual**2, -1))[1])
    np.testing.assert_allclose(np.asarray(ne.H), np.einsum("ndk,n,ndl->kl", J, w, J), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(ne.g), np.einsum("ndk,n,nd->k", J, w, r), rtol=1e-10)
    assert int(ne.num_valid) == int(np.asarray(lin.valid).sum())


def test_corrupt_points_are_excluded_exactly():
  """NaN/Inf points or features and zero weights: the system equals that without them."""
  T, P, fp, wp, fi, wi, K = _level_problem(jnp.float32, seed=2, n=50)
  bad_P = P.at[0].set(jnp.nan).at[1].set(jnp.inf)
  bad_fp = fp.at[2].set(jnp.nan).at[4, 3].set(jnp.inf)
  bad_wp = wp.at[3].set(0.0)
  kernel = align.RobustKernel("cauchy", 0.1)
  ne = _normal_equations(_linearize(T, bad_P, bad_fp, bad_wp, fi, wi, K), kernel)
  keep = slice(5, None)
  ref = _normal_equations(_linearize(T, P[keep], fp[keep], wp[keep], fi, wi, K), kernel)
  for got, want in zip(ne, ref):
    assert np.isfinite(np.asarray(got)).all()
    # Float32 sums over 50 and 45 rows: different reduction trees, so entries that cancel
    # (H's off-diagonals) differ by a few ulp of the largest entry, not of their own size.
    want = np.asarray(want)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6, atol=1e-6 * np.abs(want).max())


def test_blocked_accumulation_equals_one_pass():
  """Summing the system over padded blocks of points (cache blocking) changes nothing."""
  T, P, fp, wp, fi, wi, K = _level_problem(jnp.float32, seed=3, n=250)
  level = align.PyramidLevel(fp, wp, fi, wi)
  one = _accumulate(T, P, level, K, align.AlignConfig(chunk_size=250))
  for chunk in (7, 64, 1000):
    got = _accumulate(T, P, level, K, align.AlignConfig(chunk_size=chunk))
    for a, b in zip(got, one):
      np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=1e-6)


def test_normalized_reductions_equal_the_normalized_rows_float64():
  """The solver's normal equations of unit features from the raw rows' ten dot products
  equal those of the explicitly normalised rows (maps and points of varying norm)."""
  with jax.enable_x64(True):
    T, P, fp, wp, fi, wi, K = _level_problem(jnp.float64, seed=2)
    fi = fi * (1.5 + jnp.sin(jnp.arange(fi.shape[1]) / 7.0))[None, :, None]
    fp = fp * 3.0
    kernel = align.RobustKernel("cauchy", 0.1)
    raw = _linearize(T, P, fp, wp, fi, wi, K)
    unit = jax.jit(functools.partial(align.linearize, normalize=True))(T, P, fp, wp, fi, wi, K)
    dots = jax.jit(align.residuals.normalized_reductions)(raw, fp)
    for x, y in zip(dots, align.residuals.reductions(unit)):
      np.testing.assert_allclose(np.asarray(x)[np.asarray(raw.valid)],
                                 np.asarray(y)[np.asarray(raw.valid)], rtol=1e-9, atol=1e-12)
    a = align.normal_equations(raw, kernel, dots)
    b = align.normal_equations(unit, kernel)
    for name in ("H", "g", "cost"):
      np.testing.assert_allclose(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)),
                                 rtol=1e-9, atol=1e-12)
