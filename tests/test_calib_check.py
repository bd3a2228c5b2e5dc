"""The classical mode's self-check on Hessians whose observability is known."""

import numpy as np

from drs_vpt_jax.calib.check import AXES, CheckConfig, _keep_start_along, _observability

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


def test_frames_whose_halves_disagree_are_rejected():
  """Four real KITTI frames of one calibration, the odd ones' scans turned by 1 deg (as if
  from another rig; both truths within the basin of the start): each half alone finds its own
  correction (measured 0.14 and 1.05 deg from the first truth): the halves, compared here from
  4 frames, disagree by about 1 deg and the result is refused, the start kept."""
  import os

  from drs_vpt_jax.calib import check, solve, starts
  from drs_vpt_jax.calib.config import ClassicalConfig
  from drs_vpt_jax.data.readers import kitti
  from conftest import require_realdata
  real = os.path.dirname(require_realdata("kitti_object_more"))
  samples = [kitti.KittiObject(os.path.join(real, "kitti_object_more"))[i] for i in range(3)]
  samples.append(kitti.KittiObject(os.path.join(real, "kitti_object"))[1])
  D = starts.rotation(np.deg2rad([0.9, -1.0, 0.0]))  # the shared error of the guess
  other_rig = starts.rotation(np.deg2rad([-1.0, 0.0, 0.0]))
  frames = []
  for k, s in enumerate(samples):
    T = s.T_cam0_scan.astype(np.float64)
    points = s.points.astype(np.float64)
    if k % 2:  # the true extrinsic of these scans is other_rig^-1 @ T
      M = np.linalg.inv(T) @ other_rig @ T  # in the scan frame
      points = points @ M[:3, :3].T + M[:3, 3]
    frames.append(solve.Frame(s.images[0], s.intrinsics[0], points, D @ T))
  config = ClassicalConfig(start_steps=(1, 1, 0))
  result = solve.calibrate(frames, config)
  halves = check._halves(result, frames)
  assert check._subset_disagreement(frames, result, halves)["rot_deg"] > 0.6
  verdict = check.check(result, frames, check.CheckConfig(min_subset_frames=4))
  assert verdict.status == "rejected", verdict.reason
  np.testing.assert_array_equal(verdict.T_cam_scan, np.stack([f.T_init for f in frames]))


def test_frames_vote_by_a_sign_test():
  """The frames whose own cost must fall: the fewest k of n with P(>= k | a fair coin) <= 5 %
  (summed here from binomial coefficients), or all n where no k reaches it."""
  from math import comb

  from drs_vpt_jax.calib.check import votes_needed
  tail = lambda k, n: sum(comb(n, j) for j in range(k, n + 1)) / 2**n
  for n in range(1, 40):
    k = votes_needed(n, 0.05)
    if tail(n, n) > 0.05:
      assert k == n
    else:
      assert tail(k, n) <= 0.05 < tail(k - 1, n)
  assert [votes_needed(n, 0.05) for n in (3, 5, 8, 13)] == [3, 5, 7, 10]


def test_a_parked_vehicles_repeated_frames_count_as_one():
  """Frames with the same guess and nearly the same image (a stationary rig's, as the shared
  tri_dgp scene's three) are one view for the votes and min_frames; a frame with another
  image or another guess is not."""
  from types import SimpleNamespace

  from drs_vpt_jax.calib.check import _distinct_views
  rng = np.random.default_rng(0)
  blocks = lambda: np.kron(rng.integers(0, 255, (8, 12, 3)), np.ones((8, 8, 1)))  # 64 x 96
  image, other = blocks().astype(np.uint8), blocks().astype(np.uint8)
  noisy = np.clip(image + rng.normal(0, 2, image.shape), 0, 255).astype(np.uint8)
  T_moved = np.eye(4)
  T_moved[0, 3] = 0.01
  frames = [SimpleNamespace(image=im, T_init=T) for im, T in
            ((image, np.eye(4)), (noisy, np.eye(4)), (other, np.eye(4)), (image, T_moved))]
  result = SimpleNamespace(used=np.ones(4, bool))
  assert _distinct_views(result, frames, CheckConfig()) == [0, 2, 3]


def test_three_frames_reach_their_pooled_minimum_and_a_far_correction_is_refused():
  """Three kitti_object_more frames from a 1.5 deg / 15 cm guess: the few-frame search frees
  all six and runs to the pooled minimum, 0.18-0.35 deg from KITTI's calibration in 20
  trials (benchmarks/RESULTS.md, "Classical mode, the few-frame search"), accepted with the
  translation kept; the same result is refused where the rules allow no correction beyond
  0.5 deg (max_correction_deg, the guess's basin), the start kept."""
  from drs_vpt_jax.calib import check, solve, starts
  from drs_vpt_jax.data.readers import kitti
  from drs_vpt_jax.evaluation.metrics import geodesic_deg
  from conftest import require_realdata
  source = kitti.KittiObject(require_realdata("kitti_object_more"))
  D = starts.rotation(np.deg2rad([1.0, -1.0, 0.5]))
  D[:3, 3] = [0.1, -0.08, 0.06]
  samples = [source[i] for i in range(len(source))]
  frames = [solve.Frame(s.images[0], s.intrinsics[0], s.points.astype(np.float64),
                        D @ s.T_cam0_scan.astype(np.float64)) for s in samples]
  result = solve.calibrate(frames)
  assert result.config.frees_all_six
  verdict = check.check(result, frames)
  assert verdict.status != "rejected", verdict.reason
  R_err = lambda T, s: geodesic_deg(T[:3, :3] @ s.T_cam0_scan[:3, :3].T)
  assert R_err(verdict.T_cam_scan[0], samples[0]) < 0.4  # from 1.5 deg
  T_init = np.stack([f.T_init for f in frames])
  np.testing.assert_allclose(verdict.T_cam_scan[:, :3, 3], T_init[:, :3, 3])  # kept
  refused = check.check(result, frames, check.CheckConfig(max_correction_deg=0.5))
  assert refused.status == "rejected" and "turns the guess" in refused.reason
  np.testing.assert_array_equal(refused.T_cam_scan, T_init)
