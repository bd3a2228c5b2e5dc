"""Registrar: a fixed set of compiled programs, results equal to the model's forward, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import drs_vpt_jax
from drs_vpt_jax.models.vit import normalize
from drs_vpt_jax.registrar import Registrar

K = np.array([[80.0, 0.0, 40.0], [0.0, 80.0, 30.0], [0.0, 0.0, 1.0]])


def _scan(rng, n):
  return rng.uniform(-3.0, 3.0, (n, 3)) + np.array([0.0, 0.0, 6.0])


@pytest.fixture(scope="module")
def registrar(tiny_checkpoint):
  return Registrar.from_checkpoint(tiny_checkpoint, point_buckets=(1024, 4096))


def test_programs_stay_fixed_over_varying_calls(registrar):
  rng = np.random.default_rng(0)
  sizes = [(60, 80), (62, 84), (120, 160)]  # one aspect bucket at the checkpoint's long side
  keys = set()
  for call in range(20):
    n = int(rng.integers(300, 4000))  # grid 0.1 m: under and over 1024 voxels
    hw = sizes[call % len(sizes)]
    image = rng.integers(0, 255, hw + (3,), np.uint8)
    K_call = K * np.array([[hw[1] / 80], [hw[0] / 60], [1.0]])
    prepared = registrar.prepare(image, K_call, _scan(rng, n))
    keys.add((prepared.images.shape, prepared.bucket))
    result = registrar.register(image, K_call, _scan(rng, n))
    assert np.all(np.isfinite(result.T_cam0_scan)) and result.T_levels.shape == (3, 4, 4)
  assert {b for _, b in keys} == {1024, 4096}
  assert registrar.num_programs == len(keys) == 2


def test_results_equal_the_model_forward_and_batching(registrar):
  rng = np.random.default_rng(1)
  problems = [(rng.integers(0, 255, (60, 80, 3), np.uint8), K, _scan(rng, 500)) for _ in range(2)]
  prepared = registrar.prepare(*problems[0])
  out = jax.jit(lambda p, im, k, s: registrar.model.apply({"params": p}, normalize(im), k, s))(
      registrar.params, jnp.asarray(prepared.images[None]), jnp.asarray(prepared.intrinsics[None]),
      jax.tree.map(jnp.asarray, prepared.scan))
  single = registrar.register(*problems[0])
  # The same program on the same inputs: equal up to XLA's op fusion choices.
  np.testing.assert_allclose(single.T_cam0_scan, np.asarray(out.T_cam0_scan[0]), atol=1e-5)
  np.testing.assert_allclose(single.T_init, np.asarray(out.T_init[0]), atol=1e-5)
  np.testing.assert_allclose(single.scale, float(out.scale[0]), rtol=1e-5)
  batched = registrar.register_batch(problems)
  for b, problem in zip(batched, problems):
    np.testing.assert_allclose(b.T_cam0_scan, registrar.register(*problem).T_cam0_scan, atol=1e-5)
  R = single.T_cam0_cami[0, :3, :3]
  np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)  # view 0's pose is a rotation


@pytest.mark.parametrize("images, intrinsics, scan, message", [
    (np.zeros((60, 80, 3), np.uint8), K, np.zeros((0, 3)), "scan: needs at least 2 points"),
    (np.zeros((60, 80, 3), np.uint8), K, np.full((10, 3), np.nan), "NaN or infinite"),
    (np.zeros((60, 80, 3), np.uint8), -K, np.ones((10, 3)), "focal lengths"),
    (np.zeros((60, 80, 3), np.uint8), K + [[0, 0, 500], [0, 0, 0], [0, 0, 0]], np.ones((10, 3)),
     "principal point"),
    (np.zeros((8, 80, 3), np.uint8), K, np.ones((10, 3)), "smaller than one 14-pixel patch"),
    (np.zeros((60, 80), np.uint8), K, np.ones((10, 3)), "expected uint8"),
])
def test_bad_input_is_named(registrar, images, intrinsics, scan, message):
  with pytest.raises(ValueError, match=message):
    registrar.register(images, intrinsics, scan)


def test_missing_checkpoint(tmp_path):
  with pytest.raises(FileNotFoundError, match="no checkpoints"):
    Registrar.from_checkpoint(str(tmp_path / "nowhere"))


def test_package_exports_the_registrar():
  assert drs_vpt_jax.Registrar is Registrar
