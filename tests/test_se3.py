"""SE(3)/SO(3) against scipy's matrix exponential and rotation code (independent references)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from drs_vpt_jax import geometry as geo

ANGLES = [0.0, 1e-12, 1e-7, 1e-4, 5e-3, 0.3, 1.5, 2.5, np.pi - 1e-2, np.pi - 1e-5,
          np.pi - 1e-9, np.pi]


def _twist(rng, angle):
  axis = rng.normal(size=3)
  return np.concatenate([rng.normal(size=3) * 3, axis / np.linalg.norm(axis) * angle])


def _twist_matrix(xi):
  m = np.zeros((4, 4))
  m[:3, :3] = [[0, -xi[5], xi[4]], [xi[5], 0, -xi[3]], [-xi[4], xi[3], 0]]
  m[:3, 3] = xi[:3]
  return m


@pytest.mark.parametrize("angle", ANGLES)
def test_exp_matches_matrix_exponential_and_log_inverts(angle):
  rng = np.random.default_rng(int(angle * 1e6) % 1000)
  with jax.enable_x64(True):
    xi = _twist(rng, angle)
    T = np.asarray(geo.se3_exp(jnp.asarray(xi)))
    np.testing.assert_allclose(T, expm(_twist_matrix(xi)), atol=1e-12)
    xi_back = np.asarray(geo.se3_log(jnp.asarray(T)))
    np.testing.assert_allclose(np.asarray(geo.se3_exp(jnp.asarray(xi_back))), T, atol=1e-12)
    if angle < np.pi - 1e-6:  # at pi, omega and -omega are both valid logs
      np.testing.assert_allclose(xi_back, xi, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-6, 0.2, 2.0, np.pi - 1e-4, np.pi])
def test_float32_log_exp_roundtrip(angle):
  xi = _twist(np.random.default_rng(3), angle).astype(np.float32)
  T = geo.se3_exp(jnp.asarray(xi))
  T2 = geo.se3_exp(geo.se3_log(T))
  np.testing.assert_allclose(np.asarray(T2), np.asarray(T), atol=2e-5)
  assert np.isfinite(np.asarray(geo.se3_log(T))).all()


def test_exp_and_log_have_finite_gradients_at_zero():
  g_exp = jax.jit(jax.jacfwd(geo.se3_exp))(jnp.zeros(6))  # eagerly: a compile per operation
  g_log = jax.jit(jax.jacrev(geo.se3_log))(jnp.eye(4))
  assert np.isfinite(np.asarray(g_exp)).all() and np.isfinite(np.asarray(g_log)).all()
  # d exp / d xi at 0 is the generator basis: translation columns then hat(e_i).
  np.testing.assert_allclose(np.asarray(g_exp[:3, 3, :3]), np.eye(3), atol=1e-7)
  np.testing.assert_allclose(np.asarray(g_exp[:3, :3, 3]), np.asarray(geo.hat(jnp.eye(3)[0])),
                             atol=1e-7)


def test_compose_inverse_apply_batched():
  rng = np.random.default_rng(0)
  xi = jnp.asarray(rng.normal(size=(5, 6)), jnp.float32)
  T = geo.se3_exp(xi)
  np.testing.assert_allclose(np.asarray(geo.compose(T, geo.inverse(T))),
                             np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-5)
  p = jnp.asarray(rng.normal(size=(5, 7, 3)), jnp.float32)
  homog = np.concatenate([np.asarray(p), np.ones((5, 7, 1))], -1)
  expected = np.einsum("bij,bnj->bni", np.asarray(T), homog)[..., :3]
  np.testing.assert_allclose(np.asarray(geo.transform(T, p)), expected, atol=1e-5)
  a, t = geo.pose_error(T, T)
  assert np.all(np.asarray(a) < 1e-3) and np.all(np.asarray(t) < 1e-5)


def test_quaternion_matches_scipy_and_sign_symmetry():
  rng = np.random.default_rng(1)
  q = rng.normal(size=(64, 4))
  q /= np.linalg.norm(q, axis=-1, keepdims=True)
  with jax.enable_x64(True):
    R = np.asarray(geo.quat_to_matrix(jnp.asarray(q)))
    np.testing.assert_allclose(R, Rotation.from_quat(q).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(np.asarray(geo.quat_to_matrix(jnp.asarray(-q))), R, atol=1e-12)
    q_back = np.asarray(geo.matrix_to_quat(jnp.asarray(R)))
    np.testing.assert_allclose(q_back, q * np.sign(q[:, 3:]), atol=1e-12)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]])
def test_matrix_to_quat_near_half_turns(axis):
  """Every Shepperd branch: w ~ 0 at 180 degrees about any axis, and just below."""
  axis = np.asarray(axis, float) / np.linalg.norm(axis)
  for angle in [np.pi, np.pi - 1e-6, np.pi - 1e-3]:
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    q = np.asarray(geo.matrix_to_quat(jnp.asarray(R, jnp.float32)))
    np.testing.assert_allclose(np.asarray(geo.quat_to_matrix(jnp.asarray(q))), R, atol=2e-6)
    assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-6


def test_rotation_angle_accuracy_near_zero_and_pi():
  for angle in [1e-6, 1e-3, np.pi - 1e-3]:
    R = Rotation.from_rotvec([0, angle, 0]).as_matrix()
    got = float(geo.rotation_angle(jnp.asarray(R, jnp.float32)))
    assert abs(got - angle) < 1e-6 + 1e-4 * angle
