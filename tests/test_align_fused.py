"""The fused CPU normal equations (align/fused.py, normal_equations.cc) against the XLA path:
values under every robust kernel and bad point, batching, derivatives, platforms, fallback."""

import dataclasses
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drs_vpt_jax import align
from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align import fused, synthetic
from drs_vpt_jax.align.gauss_newton import accumulate_normal_equations
from drs_vpt_jax.utils import cpp_extension

pytestmark = pytest.mark.skipif(not fused.available(),
                                reason="the fused kernel did not build (no C++ compiler)")
FUSED = align.AlignConfig(normalize_features=False)
XLA = dataclasses.replace(FUSED, fused_cpu=False)


def _problem(batch=2, n=3000, hw=(60, 80), d=16):
  """A perturbed synthetic level, with bad points: behind the camera, off the map, NaN and
  infinite features, zero and NaN weights, taps on the map's last column. Points whose pixel
  lies within 1e-3 of a cell edge are moved off it: there the bilinear gradient jumps, and
  the two paths' float32 rounding of u may fall on different sides."""
  p = synthetic.make_problem(3, batch=batch, num_points=n, dim=d, image_hw=hw,
                             level_scales=(1.0,), corr_px=(4.0,))
  T = synthetic.perturb(p.T_gt, 3.0, 0.3, np.random.default_rng(0))
  P = np.array(p.points)
  P[:, 0] = [0.0, 0.0, -5.0]
  P[:, 1] = [1e3, 0.0, 1.0]
  level = jax.tree.map(np.array, p.levels[0])
  level.point_features[:, 2, 0] = np.nan
  level.point_features[:, 3, 1] = np.inf
  level.point_weights[:, 4] = 0.0
  level.point_weights[:, 5] = np.nan
  for b in range(batch):
    p_cam = np.asarray(geo.transform(T[b], jnp.asarray(P[b])), np.float64)
    uv = p_cam[:, :2] / np.maximum(p_cam[:, 2:], 1e-3) * np.diag(p.K[b])[:2] + p.K[b, :2, 2]
    edge = np.any(np.abs(uv - np.round(uv)) < 1e-3, -1)
    P[b, edge] *= 1.0 + 1e-3 * np.random.default_rng(b).uniform(0.5, 1.0, (edge.sum(), 1))
  level = align.PyramidLevel(*map(jnp.asarray, level))
  return jnp.asarray(T), jnp.asarray(P), level, p.K


def _assert_close(a, b):
  # Per point both compute in float32 (FMA contraction differs); the fused sums in float64.
  for name in ("H", "g", "cost"):
    x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
    assert np.all(np.isfinite(x)), name
    scale = np.abs(y).max(axis=tuple(range(1, y.ndim)), keepdims=True) if y.ndim > 1 else np.abs(y)
    error = np.abs(x - y) / np.maximum(scale, 1e-30)  # both zero where no point counts
    assert error.max() < 2e-5, (name, error.max())
  np.testing.assert_array_equal(np.asarray(a.num_valid), np.asarray(b.num_valid))


@pytest.mark.parametrize("robust", [align.RobustKernel("cauchy", 0.1), align.RobustKernel("l2"),
                                    align.RobustKernel("huber", 0.3),
                                    align.RobustKernel("barron", 0.2, 1.0)],
                         ids=lambda r: r.name)
@pytest.mark.parametrize("normalize", [False, True], ids=["raw", "normalized"])
def test_fused_equals_xla_path_under_vmap(robust, normalize):
  T, P, level, K = _problem()
  if normalize:  # features of every norm: the map's and the points' (normalised after sampling)
    scale = np.random.default_rng(3).uniform(0.2, 3.0, level.image_features.shape[:-1] + (1,))
    level = level._replace(image_features=level.image_features * scale,
                           point_features=level.point_features * 2.5)
  config = lambda c: dataclasses.replace(c, robust=robust, normalize_features=normalize)
  run = lambda c: jax.jit(jax.vmap(lambda *a: accumulate_normal_equations(*a, c)))(T, P, level, K)
  fused_ne, xla_ne = run(config(FUSED)), run(config(XLA))
  assert 0 < int(fused_ne.num_valid.min()) < P.shape[1] - 6  # the bad points do not count
  _assert_close(fused_ne, xla_ne)


def test_fused_under_map_nested_vmap_and_one_element():
  T, P, level, K = _problem(batch=4, n=500)
  ref = jax.jit(jax.vmap(lambda *a: accumulate_normal_equations(*a, XLA)))(T, P, level, K)
  one = lambda args: accumulate_normal_equations(*args, FUSED)
  mapped = jax.jit(lambda a: jax.lax.map(one, a))((T, P, level, K))
  nest = lambda x: x.reshape((2, 2) + x.shape[1:])
  nested = jax.jit(jax.vmap(jax.vmap(lambda *a: one(a))))(*jax.tree.map(nest, (T, P, level, K)))
  single = jax.jit(lambda *a: one(a))(*jax.tree.map(lambda x: x[1], (T, P, level, K)))
  # Starts batched, maps shared (the classical mode's restarts), then both at once: the maps'
  # batch dimensions of size 1 broadcast in the kernel.
  per_start = lambda c: jax.vmap(lambda t, p, l, k: accumulate_normal_equations(t, p, l, k, c),
                                 (0, None, None, None))
  starts = jax.tree.map(lambda x: x[1], (P, level, K))
  _assert_close(jax.jit(per_start(FUSED))(T, *starts), jax.jit(per_start(XLA))(T, *starts))
  grid = lambda c: jax.vmap(per_start(c), (None, 0, 0, 0))
  _assert_close(jax.jit(grid(FUSED))(T[:2], P, level, K), jax.jit(grid(XLA))(T[:2], P, level, K))
  _assert_close(mapped, ref)
  _assert_close(jax.tree.map(lambda x: x.reshape((4,) + x.shape[2:]), nested), ref)
  _assert_close(jax.tree.map(lambda x: x[None], single), jax.tree.map(lambda x: x[1:2], ref))


def test_derivatives_are_the_xla_paths():
  """The custom JVP's rule is the XLA path's: reverse and forward mode give its numbers."""
  T, P, level, K = jax.tree.map(lambda x: x[0], _problem(n=400))

  def loss(config, image_features, T):
    ne = accumulate_normal_equations(T, P, level._replace(image_features=image_features), K,
                                     config)
    return jnp.sum(ne.H**2) * 1e-6 + jnp.sum(ne.g) + ne.cost

  grads = [jax.jit(jax.grad(loss, (1, 2)), static_argnums=0)(c, level.image_features, T)
           for c in (FUSED, XLA)]
  for a, b in zip(*grads):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  tangent = jnp.ones_like(level.image_features)
  jvp = lambda c: jax.jit(lambda f: jax.jvp(lambda x: loss(c, x, T), (f,), (tangent,)))(
      level.image_features)
  (v_fused, t_fused), (v_xla, t_xla) = jvp(FUSED), jvp(XLA)
  assert float(t_fused) == float(t_xla) and abs(float(v_fused) - float(v_xla)) < 1e-4 * abs(
      float(v_xla))


def test_refinement_converges_the_same_and_other_platforms_lower_without_the_kernel():
  p = synthetic.make_problem(1, batch=2, num_points=1000, dim=16, image_hw=(48, 64),
                             level_scales=(1.0,), corr_px=(3.0,))
  T0 = synthetic.perturb(p.T_gt, 4.0, 0.4, np.random.default_rng(2))
  refine = lambda c: jax.jit(lambda T: align.refine(T, p.points, p.levels, p.K, p.image_hw, c))
  a, b = refine(FUSED)(T0), refine(XLA)(T0)
  np.testing.assert_allclose(np.asarray(a.T_cam_scan), np.asarray(b.T_cam_scan), atol=1e-4)
  rot, _ = geo.pose_error(a.T_cam_scan, p.T_gt)
  assert float(jnp.max(rot)) < np.radians(0.1) and not bool(a.failed.any())
  traced = refine(FUSED).trace(T0)
  assert fused.TARGET in traced.lower(lowering_platforms=("cpu",)).as_text()
  for platform in ("cuda", "tpu"):
    assert fused.TARGET not in traced.lower(lowering_platforms=(platform,)).as_text()


def test_without_a_compiler_the_xla_path_is_used_with_a_warning(monkeypatch, tmp_path):
  monkeypatch.setenv("DRS_VPT_JAX_FFI_CACHE", str(tmp_path))
  monkeypatch.setenv("CXX", "")
  monkeypatch.setattr(shutil, "which", lambda name: None)
  register = lambda: cpp_extension.register_cpu_targets.__wrapped__(fused.SOURCE, ())
  with pytest.warns(UserWarning, match="no C.. compiler found"):
    assert not register()
  monkeypatch.setenv("DRS_VPT_JAX_FFI", "0")
  assert not register()


def test_library_cache_is_keyed_by_the_source(monkeypatch, tmp_path):
  monkeypatch.setenv("DRS_VPT_JAX_FFI_CACHE", str(tmp_path / "cache"))
  source = tmp_path / "k.cc"
  source.write_text('extern "C" int answer() { return 42; }\n')
  path = cpp_extension.build(str(source))
  assert cpp_extension.load(str(source)).answer() == 42
  mtime = os.path.getmtime(path)
  assert cpp_extension.build(str(source)) == path and os.path.getmtime(path) == mtime
  source.write_text('extern "C" int answer() { return 7; }\n')
  assert cpp_extension.build(str(source)) != path
  assert cpp_extension.load(str(source)).answer() == 7
  source.write_text("not C++\n")
  with pytest.raises(cpp_extension.BuildError, match="compiling .*k.cc failed"):
    cpp_extension.build(str(source))
  assert len(os.listdir(tmp_path / "cache")) == 2  # the two builds; no temporary file left
