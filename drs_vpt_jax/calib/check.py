"""Whether a classical-mode calibration can be trusted: evidence, not hope (issue 19).

A result (`calib.solve.calibrate`, one frame or many) is accepted only when the tool can show it is
better than its start:
  - the robust chamfer cost at the result, pooled over the frames (the last stage's level, the
    same edge points and weights), must fall below the cost at the start by `min_decrease`
    (relative); a start the tool cannot improve is rejected and returned unchanged. The cost
    (and each frame's vote) is taken at the reported pose, or where the search solved all six
    parameters (`ClassicalConfig.frees_all_six`: three frames or more) at the pose it found,
    translation included, even where the translation is then reported kept at the start: the
    rotation was fitted with that translation, and at the start's translation the best
    rotation is the one that absorbs its error (three kitti_object frames: 0.48 deg against
    the pooled minimum's 0.25). One or two frames, whose freed translation wanders, are judged
    where reported (a DGP frame's cost fell 5.3 % with its translation moved and its rotation
    went 1.76 -> 1.96 deg);
  - the Gauss-Newton Hessian of that cost at the result, sum_f J_f^T W_f J_f over the 6-DoF left
    twist of the camera (the solver's own normal equations: W the point and pixel weights times
    the robust kernel's IRLS weights), says
    which directions the edges constrain. Rotations are scaled by the median depth of the edge
    points (a rotation moves points by about depth x angle), so the eigenvalues compare; a
    direction whose eigenvalue is below `weak_ratio` x the largest is reported
    `unconstrained`, with its dominant axes (t_z: along the optical axis); the result's move
    along it is taken back to the start (the edges do not say where it is) before the cost
    test, and the verdict says so;
  - sigma: per axis, sqrt(2 cost_rise diag(H^-1)) in metres and degrees: the move that raises
    the mean cost by cost_rise (a scale, not a calibrated covariance: three KITTI frames
    improve the translation at sigmas of 0.15-0.2 m, and worsen it in 3 of 20 trials);
  - the translation is accepted only where the halves below vouch for it (from
    `min_subset_frames` frames): each half's cost must fall by `min_decrease` from the
    result's rotation at the start translation to the result itself; else the translation is
    kept at the start and only the rotation is refined (`unconstrained: translation`); with
    fewer frames, a camera axis' translation is refined where `min_translation_frames` frames
    were solved and its sigma is below `max_translation_sigma`, else kept (`t_x (kept)`);
  - another minimum of the search (a start that ended `rival_apart_deg` / `rival_apart_m`
    from the winner) farther than `rival_far_deg` and costing less than (1 + `rival_margin`)
    x the winner's (for one distinct frame `single_rival_*`): ambiguous, refused;
  - agreement of independent subsets: each frame alone votes whether the result is better
    than the start (its own cost falls, on the map the search ran on: the oriented one below
    a rig; the tests above use the plain chamfer map, `_problem`), and the votes must pass a
    one-sided sign test at
    `sign_level` (all of 3 or 5 frames, 7 of 8, 10 of 13): a pull that only some frames feel
    (a shadow edge, a contour matched to the wrong image edge) is not a calibration, while
    one weak frame among many may rise by chance. On the rendered rigs
    (benchmarks/classical_kitti.py --synthetic 8) this refused the results that ended worse
    and kept those that improved; and, with `min_subset_frames` frames or more, the even and
    the odd frames are calibrated alone from the same start and their rotations must agree
    within `max_subset_deg`. Halves of two or three frames disagree by 0.6-2.3 deg even where
    the joint result is good (the rendered rigs), so the halves are compared only from 8
    frames (halves of 4); their translations are not compared: halves of 6-7 rendered frames
    find minima of their own 0.1-0.17 m off where the joint 13 are within 1 cm (their own
    cost below the truth's);
  - where the translation stays at the start across the optical axis, the rotation the edges
    prefer absorbs the start's translation error: an offset of `held_translation_m` at the
    edges' median depth d turns it by up to atan(held / d); above `max_held_bias_deg` the
    result is refused (near walls: the edges cannot tell the rotation from the offset);
  - at least `min_frames` frames (3): one frame's cost and votes do not tell a better pose from
    a worse one often enough (see CheckConfig); at least `off_sensor_min_frames` where the
    sweep's contours were found from the camera's centre (`scan_edges.viewpoint`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align.gauss_newton import accumulate_normal_equations, batched
from drs_vpt_jax.align.types import PyramidLevel
from drs_vpt_jax.calib import image_edges, solve
from drs_vpt_jax.calib.config import RIG_FRAMES, ClassicalConfig
from drs_vpt_jax.calib.solve import Calibration, Frame
from drs_vpt_jax.evaluation.metrics import geodesic_deg

AXES = ("t_x", "t_y", "t_z (along the optical axis)", "r_x (pitch)", "r_y (yaw)",
        "r_z (roll, about the optical axis)")


@dataclasses.dataclass(frozen=True)
class CheckConfig:
  # Relative cost decrease a result must reach. 3 % (tuned on kitti_object) let a worse
  # rotation through on the held-out kitti_object_more (1 of 19 accepted); 5 % none.
  min_decrease: float = 0.05
  weak_ratio: float = 1e-2  # eigenvalue / largest below this: an unconstrained direction
  cost_rise: float = 0.01  # sigma: the move that raises the mean cost (in [0, 1]) this much
  sign_level: float = 0.05  # the per-frame votes' sign test (all frames where it cannot reach)
  min_subset_frames: int = RIG_FRAMES  # frames in the solve from which the halves must agree
  max_subset_deg: float = 0.5  # rotation between the even and the odd frames' corrections
  # Frames a result needs to be accepted. One frame has no other to vote: its accepted results
  # were worse than their start in 17-21 % of the KITTI trials, three frames' in 0 of 35
  # (benchmarks/RESULTS.md). 1 accepts a single frame on its cost test alone.
  min_frames: int = 3
  # Another minimum of the search (`Calibration.rival`) farther than rival_far_deg from the
  # result and costing less than (1 + rival_margin) x its cost: the edges do not single out a
  # pose within the search's reach (tri_dgp CAMERA_01, whose cost at the truth is no lower than
  # 1-2 deg away: benchmarks/RESULTS.md, "Classical mode on a second rig").
  rival_margin: float = 0.0035
  rival_far_deg: float = 1.5
  # One distinct frame has no other view to break a valley's tie: its rival may lie no nearer
  # than single_rival_far_deg at (1 + single_rival_margin) x the cost (tri_dgp CAMERA_05/06's
  # accepted single frames were worse with rivals 0.70-0.79 deg away at 0.07-0.44 % more).
  single_rival_margin: float = 0.005
  single_rival_far_deg: float = 0.6
  # Frames that repeat another's view (a parked vehicle's: the same T_init and nearly the same
  # image, `_distinct_views`) are one frame for the votes and min_frames.
  repeat_difference: float = 0.03
  # Without the halves' evidence (fewer than min_subset_frames), a translation axis (camera
  # frame) is refined from this many frames where its sigma is below max_translation_sigma
  # metres, and kept at the start otherwise (issue 39: translation where the frames pin it).
  min_translation_frames: int = 3
  max_translation_sigma: float = 0.02
  # A translation held at the start across the optical axis (t_x or t_y kept) that is
  # held_translation_m off (the top of the 10-20 cm starts this tool is documented for) turns
  # the best-fitting rotation by up to atan(held / d) at the edges' median depth d; above
  # max_held_bias_deg the edges cannot tell the rotation from the held offset: refused. (Both
  # set a priori, not tuned: rendered streets with walls 2-8 m away accepted 24-31 % of their
  # single-frame results worse than the start, benchmarks/RESULTS.md.)
  held_translation_m: float = 0.2
  max_held_bias_deg: float = 1.0
  # The search refines a nearby guess (starts within 1.5 deg, a basin of about 2 deg: within
  # 2 deg / 20 cm of the truth); a correction turning the guess farther than this found another
  # minimum than the guess's (a rendered three-street rig with walls 3.5 m away: 1.0 -> 4.1 deg,
  # every frame's cost lower).
  max_correction_deg: float = 3.0
  # Distinct frames a result needs, whatever min_frames says, where the contours were found
  # from the camera's centre (a sweep not in its sensor's frame, `scan_edges.viewpoint`): the
  # sensor saw each contour from elsewhere, so its points sit off the camera's contour by the
  # parallax (baseline x (1/d_near - 1/d_far): 1 m at 10 / 20 m, 3 deg), a bias one view
  # cannot average out (tri_dgp CAMERA_05 alone: 11 of 30 accepted, 2 worse than the start).
  off_sensor_min_frames: int = 3

  def __post_init__(self):
    if self.min_frames < 1:
      raise ValueError(f"min_frames (register --min-frames) must be at least 1, got "
                       f"{self.min_frames}")
    if not self.max_held_bias_deg >= 0:
      raise ValueError(f"max_held_bias_deg must be an angle >= 0 in degrees, got "
                       f"{self.max_held_bias_deg}")
    if not self.held_translation_m >= 0:
      raise ValueError(f"held_translation_m (register --start-translation-error) must be a "
                       f"distance >= 0 in metres, got {self.held_translation_m}")


class Verdict(NamedTuple):
  status: str  # "improved", "unconstrained" or "rejected"
  reason: str  # one line for the user
  T_cam_scan: np.ndarray  # [F, 4, 4] the result, or the start when rejected
  cost_start: float
  cost_result: float
  sigma: dict[str, float]  # per axis: t_* in metres, r_* in degrees
  weak: tuple[str, ...]  # the unconstrained directions' dominant axes
  # the halves' disagreement (rot_deg, trans_m) and, per half, whether the translation lowers
  # its cost (translation_falls); empty if not run
  subsets: dict
  frame_costs: list  # per used frame [cost at the start, at the result] (the votes' map)


@functools.partial(jax.jit, static_argnums=4)
def _costs(T: jax.Array, points: jax.Array, level: PyramidLevel, K: jax.Array,
           config: ClassicalConfig) -> tuple[jax.Array, jax.Array]:
  """(pooled mean cost, each frame's mean cost [F]): T [F, 4, 4], points [F, N, 3], level
  [F, ...], K [F, 3, 3] of the level (`solve.frame_costs`)."""
  cost, weight = solve.frame_costs(T, points, level, K, config)
  return solve.pooled(cost, weight), cost / jnp.maximum(weight, 1e-9)


@functools.partial(jax.jit, static_argnums=4)
def _hessian(T: jax.Array, points: jax.Array, level: PyramidLevel, K: jax.Array,
             config: ClassicalConfig) -> jax.Array:
  """Gauss-Newton Hessian [6, 6] of the pooled mean cost over the shared left twist: the
  solver's own IRLS normal equations, summed over frames, over the summed point weight."""
  align_config = config.align_config()
  ne = batched(lambda args: accumulate_normal_equations(*args, align_config),
               (T, points, level, K), align_config)
  return jnp.sum(ne.H, 0) / jnp.maximum(jnp.sum(level.point_weights), 1e-9)


class _Problem(NamedTuple):
  """The used frames' edge points and last-level maps, stacked as the solver stacks them."""
  used: np.ndarray  # [F] bool
  points: np.ndarray  # [F_used, N, 3]
  level: PyramidLevel
  K: jax.Array  # [F_used, 3, 3] of the level
  config: ClassicalConfig  # the search the result ran

  def _args(self, T: np.ndarray) -> tuple:
    return (jnp.asarray(T[self.used], jnp.float32), jnp.asarray(self.points), self.level, self.K,
            self.config)

  def cost(self, T: np.ndarray) -> tuple[float, np.ndarray]:
    """(pooled mean cost, each used frame's mean cost) under T [F, 4, 4]."""
    c, per_frame = _costs(*self._args(T))
    return float(c), np.asarray(per_frame, np.float64)

  def hessian(self, T: np.ndarray) -> np.ndarray:
    return np.asarray(_hessian(*self._args(T)), np.float64)

  def median_depth(self, T: np.ndarray) -> float:
    """Of the weighted edge points in their cameras under T [F, 4, 4]."""
    w = np.asarray(self.level.point_weights) > 0
    cam = np.einsum("fij,fnj->fni", T[self.used, :3, :3], self.points) + T[self.used, None, :3, 3]
    return float(np.median(cam[..., 2][w])) if w.any() else 1.0


def _problem(result: Calibration, frames: Sequence[Frame], subset: np.ndarray | None = None,
             plain: bool = True) -> _Problem:
  """The used frames' problem, or that of the used frames among `subset` (indices), under the
  search the result ran (`result.config`), on the plain chamfer map unless not `plain`.

  The pooled cost, its Hessian and the halves are judged on the plain map: the oriented
  channels raise every cost by a floor of points whose contour matches no edge, which halved
  the falls the thresholds were chosen for (5 % became 2-4 % on good three-frame KITTI
  results). The frames vote on the map the search ran on: on the plain one the frame whose
  wrong minimum the orientation removes (kitti_object_more 000003) voted down 4 of its folder's
  20 three-frame results, all of them better than their start (benchmarks/RESULTS.md,
  "Classical mode, the oriented chamfer")."""
  config = dataclasses.replace(result.config, orientation_weight=0.0) if plain else result.config
  used = result.used if subset is None else np.isin(np.arange(len(frames)), subset) & result.used
  kept = np.flatnonzero(used)
  points, levels = solve.stacked([result.edges[k] for k in kept], config)
  level = levels[config.stages[-1][0]]
  K = np.stack([np.asarray(frames[k].K, np.float32) for k in kept])
  return _Problem(used, points, level,
                  solve.level_intrinsics_of(jnp.asarray(K), result.canvas, level), config)


def check(result: Calibration, frames: Sequence[Frame], rules: CheckConfig = CheckConfig()
          ) -> Verdict:
  """The verdict on a calibration of `frames` (module docstring), by the search it ran
  (`result.config`); a failed one is rejected."""
  T_init = np.stack([np.asarray(f.T_init, np.float64) for f in frames])
  if result.failed:
    return Verdict("rejected", "rejected: the refinement failed (too few edge points or no "
                   "start solved); the start is kept", T_init, np.inf, np.inf, {}, (), {}, [])
  problem = _problem(result, frames)
  c0, f0 = problem.cost(T_init)
  H = problem.hessian(result.T_cam_scan)
  depth = problem.median_depth(result.T_cam_scan)
  sigma, weak, weak_vectors = _observability(H, depth, rules)
  # From min_subset_frames frames the halves vouch for the translation; with fewer, its sigma
  # per axis does (`_translation_kept`); where neither, the rotation alone is refined.
  subsets = {}
  if result.used.sum() >= rules.min_subset_frames:
    halves = _halves(result, frames)
    subsets = _subset_disagreement(frames, result, halves)
    subsets["translation_falls"] = _halves_prefer_translation(result, halves, T_init, rules)
  kept = _translation_kept(sigma, int(result.used.sum()), subsets, rules)
  if kept.all():
    weak = tuple(dict.fromkeys(weak + ("translation",)))
  elif kept.any():
    weak = tuple(dict.fromkeys(weak + tuple(f"t_{a} (kept)" for a, k in zip("xyz", kept) if k)))
  D = _keep_start_along(weak_vectors, result.correction, depth)
  T = _corrected(D, T_init, kept)
  judged = _corrected(D, T_init, False) if result.config.frees_all_six else T
  c1, f1 = problem.cost(judged)
  if problem.config != result.config:  # each frame votes on the map the search ran on
    votes = _problem(result, frames, plain=False)
    f0, f1 = votes.cost(T_init)[1], votes.cost(judged)[1]
  frame_costs = np.stack([f0, f1], 1).tolist()
  keep = lambda reason: Verdict("rejected", f"rejected: {reason}; the start is kept", T_init,
                                c0, c1, sigma, weak, subsets, frame_costs)
  views = _distinct_views(result, frames, rules)  # indices into frame_costs
  margin, far = ((rules.single_rival_margin, rules.single_rival_far_deg) if len(views) == 1
                 else (rules.rival_margin, rules.rival_far_deg))
  rival = result.rival
  if rival is not None and rival[0] < 1.0 + margin and rival[1] > far:
    return keep(f"ambiguous: another minimum {rival[1]:.2f} deg / {rival[2]:.3f} m from the "
                f"result costs only {100 * (rival[0] - 1):.2f} % more")
  turn = float(geodesic_deg(D[:3, :3]))
  if turn > rules.max_correction_deg:
    return keep(f"the correction turns the guess by {turn:.2f} deg, farther than the "
                f"{rules.max_correction_deg:g} deg a nearby guess is refined from: another "
                f"minimum than the guess's")
  if not c1 < c0 * (1.0 - rules.min_decrease):
    return keep(f"the cost did not fall by {100 * rules.min_decrease:g} % ({c0:.4f} -> {c1:.4f})")
  rose = [int(np.flatnonzero(result.used)[k]) for k in views
          if not frame_costs[k][1] < frame_costs[k][0]]
  needed = votes_needed(len(views), rules.sign_level)
  if len(views) - len(rose) < needed:
    return keep(f"the cost of frame(s) {', '.join(map(str, rose))} did not fall: "
                f"{len(views) - len(rose)} of {len(views)} agree, {needed} needed "
                f"(pooled {c0:.4f} -> {c1:.4f})")
  if subsets and subsets["rot_deg"] > rules.max_subset_deg:
    return keep(f"the even and the odd frames disagree by {subsets['rot_deg']:.2f} deg, "
                f"{subsets['trans_m']:.3f} m")
  off_sensor = any(np.any(e.viewpoint) for e, u in zip(result.edges, result.used) if u)
  few = (f"{len(views)} distinct frame(s){_repeats(views, frame_costs)} cannot vouch for the "
         f"result (cost {c0:.4f} -> {c1:.4f}; T_levels holds it)")
  if off_sensor and len(views) < rules.off_sensor_min_frames:
    return keep(f"{few}: the sweep seems stored off its sensor (seen from its origin its points "
                f"hide each other), so its contours were found from the camera's centre, and "
                f"that needs {rules.off_sensor_min_frames} or more distinct frames of the rig")
  if len(views) < rules.min_frames:
    return keep(f"{few}: calibrate {rules.min_frames} or more frames of the rig together, or "
                f"lower min_frames (register --min-frames)")
  bias = np.degrees(np.arctan2(rules.held_translation_m, depth))
  if (kept[0] or kept[1]) and bias > rules.max_held_bias_deg:
    return keep(f"the translation is held at the start, and with the edges at a median depth of "
                f"{depth:.1f} m a start {rules.held_translation_m:g} m off across the optical "
                f"axis would turn the best rotation by up to {bias:.1f} deg: calibrate frames "
                f"with farther edges, or enough frames that the translation is refined")
  caveat = ("; one frame is weak evidence: calibrate several frames of the rig together"
            if len(frame_costs) == 1 else "")
  if weak:
    return Verdict("unconstrained", f"unconstrained: {', '.join(weak)} (the edges hardly "
                   f"constrain it: kept at the start); cost {c0:.4f} -> {c1:.4f}{caveat}", T,
                   c0, c1, sigma, weak, subsets, frame_costs)
  return Verdict("improved", f"improved: cost {c0:.4f} -> {c1:.4f}{caveat}", T, c0, c1, sigma,
                 weak, subsets, frame_costs)


def _repeats(views: list[int], frame_costs: list) -> str:
  """The note ' (k repeat another's view)' where k of the frames were not distinct, else ''."""
  k = len(frame_costs) - len(views)
  return f" ({k} repeat another's view)" if k else ""


def _thumbnail(image: np.ndarray, factor: int = 8) -> np.ndarray:
  """Luma [h, w] in [0, 1] of an RGB image, area-downsampled by factor (image_edges')."""
  g = image_edges.grayscale(image)
  h, w = (g.shape[0] // factor) * factor, (g.shape[1] // factor) * factor
  return image_edges._downsample(g[:h, :w], factor)


def _distinct_views(result: Calibration, frames: Sequence[Frame], rules: CheckConfig
                    ) -> list[int]:
  """Indices (among the used frames) of the frames that do not repeat an earlier one's view:
  the same T_init (1 mm, 0.01 deg) and an image whose 1/8-scale grayscale differs from the
  earlier's by less than repeat_difference on average (a parked vehicle's frames of one
  camera: 0.002-0.010 on tri_dgp; distinct KITTI frames 0.21-0.32)."""
  used = np.flatnonzero(result.used)
  thumbnail = functools.cache(lambda f: _thumbnail(frames[f].image))  # only where compared
  kept: list[int] = []
  for k, f in enumerate(used):
    for j in kept:
      g = used[j]
      D = np.linalg.inv(np.asarray(frames[g].T_init)) @ np.asarray(frames[f].T_init)
      if (np.linalg.norm(D[:3, 3]) < 1e-3 and geodesic_deg(D[:3, :3]) < 1e-2
          and frames[f].image.shape == frames[g].image.shape
          and np.abs(thumbnail(f) - thumbnail(g)).mean() < rules.repeat_difference):
        break
    else:
      kept.append(k)
  return kept


def votes_needed(n: int, level: float) -> int:
  """Frames of n whose cost must fall: the fewest k with P(>= k of n | a coin) <= level, or n."""
  from scipy.stats import binom  # noqa: PLC0415
  return next((k for k in range(n + 1) if binom.sf(k - 1, n, 0.5) <= level), n)


def _corrected(D: np.ndarray, T_init: np.ndarray, keep_translation) -> np.ndarray:
  """D T_init,f [F, 4, 4], with each frame's start translation along the camera axes where
  keep_translation (a bool, or one per axis [3])."""
  T = D @ T_init
  keep = np.broadcast_to(np.asarray(keep_translation, bool), (3,))
  T[:, :3, 3] = np.where(keep, T_init[:, :3, 3], T[:, :3, 3])
  return T


def _translation_kept(sigma: dict[str, float], frames: int, subsets: dict,
                      rules: CheckConfig) -> np.ndarray:
  """Per camera axis [3], whether the start's translation is kept: with the halves' evidence
  (`subsets`), where a half's cost does not fall with it; without, where fewer than
  min_translation_frames frames were solved or the axis' sigma exceeds max_translation_sigma."""
  if subsets:
    return np.full(3, not all(subsets["translation_falls"]))
  if frames < rules.min_translation_frames:
    return np.ones(3, bool)
  return np.array([sigma[a] > rules.max_translation_sigma for a in ("t_x", "t_y", "t_z")])


def _halves(result: Calibration, frames: Sequence[Frame]) -> list[tuple[np.ndarray, _Problem]]:
  """The even and the odd used frames: (their indices, their problem) each."""
  kept = np.flatnonzero(result.used)
  return [(half, _problem(result, frames, half)) for half in (kept[0::2], kept[1::2])]


def _halves_prefer_translation(result: Calibration, halves: list, T_init: np.ndarray,
                               rules: CheckConfig) -> list[bool]:
  """Per half ((indices, _Problem) of the even and the odd used frames): does the result's
  translation lower that half's cost by min_decrease against the same rotation at the start
  translation? Halves of 6-7 rendered frames solved alone find minima of their own 0.1 m off
  where all 13 frames are within 1 cm, so their own minima cannot judge the translation;
  their costs can."""
  T_kept = _corrected(result.correction, T_init, True)
  falls = []
  for _, problem in halves:
    c_moved, c_kept = (problem.cost(T)[0] for T in (result.T_cam_scan, T_kept))
    falls.append(bool(c_moved < c_kept * (1.0 - rules.min_decrease)))
  return falls


def _subset_disagreement(frames: Sequence[Frame], result: Calibration, halves: list
                         ) -> dict[str, float]:
  """The even and the odd used frames (`halves`: (indices, _Problem) each) calibrated alone:
  their corrections' difference.

  A half's own search can miss its minimum (its multi-start is no wider than the joint one's):
  where the joint result costs that half less than the half's own result (both on the
  check's cost, `_problem`), the half's best known pose is the joint one, and its disagreement
  is no evidence against it.
  """
  D = []
  for half, problem in halves:  # by the joint's search, even for halves of 4
    own = solve.solve([frames[k] for k in half], [result.edges[k] for k in half],
                          result.canvas, result.config)
    T_own = result.T_cam_scan.copy()
    T_own[half] = own.T_cam_scan
    joint_cost, own_cost = (problem.cost(T)[0] for T in (result.T_cam_scan, T_own))
    D.append(result.correction if own.failed or joint_cost <= own_cost else own.correction)
  delta = D[0] @ np.linalg.inv(D[1])
  return {"rot_deg": float(geodesic_deg(delta[:3, :3])),
          "trans_m": float(np.linalg.norm(delta[:3, 3]))}


def _scale(depth: float) -> np.ndarray:
  """diag [6] scaling the twist's rotation by the points' median depth (rotation in metres)."""
  return np.array([1.0, 1.0, 1.0, 1.0 / depth, 1.0 / depth, 1.0 / depth])


def _keep_start_along(weak_vectors: np.ndarray, D: np.ndarray, depth: float) -> np.ndarray:
  """The correction D [4, 4] with its move taken out along the weak directions (scaled twist)."""
  if not len(weak_vectors):
    return D
  s = _scale(depth)
  delta = np.asarray(geo.se3_log(jnp.asarray(D, jnp.float32)), np.float64) / s
  delta -= weak_vectors @ (weak_vectors.T @ delta)
  return np.asarray(geo.se3_exp(jnp.asarray(delta * s, jnp.float32)), np.float64)


def _observability(H: np.ndarray, depth: float, rules: CheckConfig
                   ) -> tuple[dict[str, float], tuple[str, ...], np.ndarray]:
  """(per-axis sigma, dominant axes of the weak directions, those directions [6, k] in the
  scaled twist) of a Hessian [6, 6] (sigma at unit cost: scale it by the cost)."""
  S = np.diag(_scale(depth))  # scaled y = twist / scale: H_y = S H S
  values, vectors = np.linalg.eigh(S @ H @ S)
  top = max(float(values[-1]), 1e-30)
  low = [k for k in range(6) if values[k] < rules.weak_ratio * top]
  weak = tuple(dict.fromkeys(AXES[int(np.argmax(np.abs(vectors[:, k])))] for k in low))
  std = np.sqrt(np.maximum(2.0 * rules.cost_rise * np.diag(np.linalg.pinv(H, rcond=1e-12)), 0.0))
  sigma = {AXES[k].split()[0]: float(std[k] if k < 3 else np.degrees(std[k])) for k in range(6)}
  return sigma, weak, vectors[:, low]
