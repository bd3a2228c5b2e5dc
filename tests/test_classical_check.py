"""The classical mode's self-check on Hessians whose observability is known."""

import numpy as np

from drs_vpt_jax.align.classical_check import AXES, CheckConfig, _keep_start_along, _observability

DEPTH = 10.0  # metres: the edge points' median depth


def test_a_flat_direction_is_named_and_sigma_follows_the_curvature():
  H = np.diag([4.0, 4.0, 1e-6, 400.0, 400.0, 400.0])  # t_z barely constrained
  sigma, weak, vectors = _observability(H, DEPTH, CheckConfig())
  assert weak == (AXES[2],) and vectors.shape == (6, 1) and abs(vectors[2, 0]) > 0.99
  np.testing.assert_allclose(sigma["t_x"], np.sqrt(2 * 0.01 / 4.0))
  np.testing.assert_allclose(sigma["r_x"], np.degrees(np.sqrt(2 * 0.01 / 400.0)))
  # Rotation is compared at the points' depth: 400 on a rad, at 10 m, is 4 on a metre.
  assert _observability(np.diag([4.0, 4, 4, 400, 400, 400]), DEPTH, CheckConfig())[1] == ()


def test_the_move_along_a_weak_direction_is_taken_back():
  D = np.eye(4)  # the correction from the start
  D[:3, 3] = [0.1, -0.2, 0.5]
  _, _, vectors = _observability(np.diag([4.0, 4.0, 1e-6, 400, 400, 400]), DEPTH, CheckConfig())
  kept = _keep_start_along(vectors, D, DEPTH)
  np.testing.assert_allclose(kept[:3, 3], [0.1, -0.2, 0.0], atol=1e-6)
  np.testing.assert_allclose(kept[:3, :3], np.eye(3), atol=1e-6)
