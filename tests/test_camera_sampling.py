"""Pinhole projection and bilinear sampling: float64 central differences and brute force."""

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax import geometry as geo


def _central_difference(f, x, eps=1e-6):
  """d f / d x by central differences; f: [n] -> [...], returns [..., n]."""
  cols = []
  for i in range(x.shape[-1]):
    e = np.zeros_like(x)
    e[..., i] = eps
    cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * eps))
  return np.stack(cols, -1)


def _K(dtype):
  return geo.intrinsics(500.0, 480.0, 320.0, 240.0, dtype)


def test_projection_jacobian_matches_finite_differences():
  with jax.enable_x64(True):
    rng = np.random.default_rng(0)
    K = _K(jnp.float64)
    for _ in range(10):
      p = rng.uniform([-2, -2, 1], [2, 2, 8], 3)
      f = lambda q: geo.project(jnp.asarray(q)[None], K, (480, 640))[0][0]
      fd = _central_difference(f, p)
      J = np.asarray(geo.project_jacobian(jnp.asarray(p)[None], K))[0]
      np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())


def test_project_validity_and_unproject_roundtrip():
  K = _K(jnp.float32)
  p = jnp.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [0.0, 0.0, 1e-4], [10.0, 0.0, 1.0],
                 [0.6, 0.0, 1.0]])
  uv, valid = geo.project(p, K, (480, 640), border=2)
  np.testing.assert_array_equal(np.asarray(valid), [True, False, False, False, True])
  assert np.isfinite(np.asarray(uv)).all()
  # u = 320 + 500 * 0.6 = 620 < 640 - 1 - 2: inside; border 20 puts it outside.
  assert not bool(geo.project(p, K, (480, 640), border=20)[1][4])
  back = geo.unproject(uv[:1], p[:1, 2], K)
  np.testing.assert_allclose(np.asarray(back), np.asarray(p[:1]), atol=1e-6)
  r = geo.rays(uv, K)
  np.testing.assert_allclose(np.linalg.norm(np.asarray(r), axis=-1), 1.0, atol=1e-6)
  np.testing.assert_allclose(np.asarray(r[0]), [0, 0, 1], atol=1e-6)


def test_scale_intrinsics_keeps_pixel_centres_consistent():
  """A point's pixel in a 2x downsampled map is (u + 0.5) / 2 - 0.5."""
  K = _K(jnp.float32)
  p = jnp.array([[0.3, -0.2, 3.0]])
  uv, _ = geo.project(p, K, (480, 640))
  uv2, _ = geo.project(p, geo.scale_intrinsics(K, (0.5, 0.5)), (240, 320))
  np.testing.assert_allclose(np.asarray(uv2), (np.asarray(uv) + 0.5) / 2 - 0.5, atol=1e-4)


def _brute_bilinear(fmap, u, v):
  h, w, _ = fmap.shape
  x0, y0 = int(np.floor(u)), int(np.floor(v))
  out = np.zeros(fmap.shape[-1])
  for dx in (0, 1):
    for dy in (0, 1):
      x, y = x0 + dx, y0 + dy
      wgt = (1 - abs(u - x)) * (1 - abs(v - y))
      if 0 <= x < w and 0 <= y < h:
        out += wgt * fmap[y, x]
  return out


def test_bilinear_matches_brute_force_including_outside():
  rng = np.random.default_rng(1)
  fmap = rng.normal(size=(7, 9, 3))
  uv = np.concatenate([rng.uniform(-1.5, 9.5, (200, 1)), rng.uniform(-1.5, 7.5, (200, 1))], 1)
  uv[:4] = [[0, 0], [8, 6], [3, 2], [8.5, 6.5]]  # exact pixel centres and a half-outside tap
  with jax.enable_x64(True):
    vals, _ = geo.bilinear_sample(jnp.asarray(fmap), jnp.asarray(uv))
  expected = np.stack([_brute_bilinear(fmap, u, v) for u, v in uv])
  np.testing.assert_allclose(np.asarray(vals), expected, atol=1e-12)


def test_bilinear_gradient_matches_finite_differences_away_from_cell_boundaries():
  rng = np.random.default_rng(2)
  fmap = rng.normal(size=(12, 15, 5))
  cells = rng.integers([0, 0], [14, 11], (50, 2))
  uv = cells + rng.uniform(0.05, 0.95, (50, 2))  # >= 0.05 px from any boundary; eps = 1e-6
  with jax.enable_x64(True):
    fm = jnp.asarray(fmap)
    _, grad = geo.bilinear_sample(fm, jnp.asarray(uv))
    for n in range(50):
      f = lambda x: geo.bilinear_sample(fm, jnp.asarray(x)[None])[0][0]
      fd = _central_difference(f, uv[n])
      np.testing.assert_allclose(np.asarray(grad[:, n]).T, fd, rtol=1e-6, atol=1e-9)
