"""train.ground_truth_starts: PixLoc-style refinement starts near the ground truth."""

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax import geometry as geo
from drs_vpt_jax import train


def test_starts_stay_within_their_ranges_and_fraction():
  T_gt = geo.make_pose(geo.so3_exp(jnp.asarray([[0.3, -0.2, 0.1]] * 4000)),
                       jnp.asarray([[1.0, 2.0, 3.0]] * 4000))
  T, use = train.ground_truth_starts(jax.random.key(0), T_gt, 0.3, 15.0, 1.0)
  delta = geo.compose(T, geo.inverse(T_gt))  # the move, in the camera frame
  rot = np.rad2deg(np.asarray(geo.rotation_angle(geo.rotation(delta))))
  trans = np.linalg.norm(np.asarray(geo.translation(delta)), axis=-1)
  assert rot.max() <= 15.0 + 1e-3 and trans.max() <= 1.0 + 1e-5
  assert 6.5 < np.median(rot) < 8.5 and 0.45 < np.median(trans) < 0.55  # U(0, max) medians
  assert abs(np.mean(np.asarray(use)) - 0.3) < 0.03
  T0, use0 = train.ground_truth_starts(jax.random.key(1), T_gt[:8], 1.0, 0.0, 0.0)
  np.testing.assert_allclose(T0, T_gt[:8], atol=1e-6)
  assert bool(jnp.all(use0))


def test_near_share_stays_within_the_near_range():
  T_gt = jnp.broadcast_to(jnp.eye(4), (4000, 4, 4))
  T, use = train.ground_truth_starts(jax.random.key(2), T_gt, 1.0, 15.0, 1.0, near_fraction=0.5,
                                     near_rot_deg=2.0, near_trans_m=0.1)
  rot = np.rad2deg(np.asarray(geo.rotation_angle(geo.rotation(T))))
  trans = np.linalg.norm(np.asarray(geo.translation(T)), axis=-1)
  near = (rot <= 2.0 + 1e-3) & (trans <= 0.1 + 1e-5)
  # Near starts all qualify; a wide one lands in both near bounds with p = 2/15 * 0.1.
  assert 0.48 < near.mean() < 0.54
  assert rot.max() <= 15.0 + 1e-3 and trans.max() <= 1.0 + 1e-5 and bool(jnp.all(use))


def test_near_from_step_puts_every_start_near_from_that_step():
  T_gt = jnp.broadcast_to(jnp.eye(4), (2000, 4, 4))
  gt_starts = dict(fraction=1.0, max_rot_deg=15.0, max_trans_m=1.0, near_fraction=0.0,
                   near_from_step=100)
  rot = lambda s: np.rad2deg(np.asarray(geo.rotation_angle(geo.rotation(s["T_start"]))))
  before = train.refinement_starts(jax.random.key(3), T_gt, jnp.asarray(99), gt_starts)
  after = train.refinement_starts(jax.random.key(3), T_gt, jnp.asarray(100), gt_starts)
  assert np.median(rot(before)) > 5.0  # the wide range, U(0, 15 deg)
  assert rot(after).max() <= 2.0 + 1e-3  # the near range's default, 2 deg
  trans = np.linalg.norm(np.asarray(geo.translation(after["T_start"])), axis=-1)
  assert trans.max() <= 0.1 + 1e-5
  assert train.refinement_starts(jax.random.key(3), T_gt, jnp.asarray(0),
                                 dict(gt_starts, fraction=0.0)) == {}


def test_without_near_from_step_the_starts_are_ground_truth_starts_draws():
  T_gt = jnp.broadcast_to(jnp.eye(4), (64, 4, 4))
  kwargs = dict(fraction=0.5, max_rot_deg=15.0, max_trans_m=1.0, near_fraction=0.5,
                near_rot_deg=2.0, near_trans_m=0.1)
  T, use = train.ground_truth_starts(jax.random.key(4), T_gt, **kwargs)
  starts = train.refinement_starts(jax.random.key(4), T_gt, jnp.asarray(10**6),
                                   kwargs | {"near_from_step": None})
  np.testing.assert_array_equal(starts["T_start"], T)
  np.testing.assert_array_equal(starts["use_start"], use)
