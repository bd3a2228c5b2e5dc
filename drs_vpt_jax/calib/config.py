"""The classical calibration's settings, stage kinds and input checks."""

from __future__ import annotations

import dataclasses

import numpy as np

from drs_vpt_jax.align.types import AlignConfig
from drs_vpt_jax.align.robust import RobustKernel

RIG_FRAMES = 8  # frames from which a rig's translation is solved and checked (by halves)
FEW_FRAMES = 3  # frames from which the search frees all six parameters (`few_frame_search`)
FROZEN = 1e4  # Marquardt damping that holds a parameter (relative to its Hessian diagonal)
# Free components of the twist (v_x, v_y, v_z, omega_x, omega_y, omega_z) per kind of stage.
FREE = {"rot": (0, 0, 0, 1, 1, 1), "xy": (1, 1, 0, 0, 0, 0), "rot+xy": (1, 1, 0, 1, 1, 1),
        "all": (1, 1, 1, 1, 1, 1)}


@dataclasses.dataclass(frozen=True)
class ClassicalConfig:
  """Settings of the classical mode (hashable: one compilation per config and image size)."""
  level_scales: tuple[float, ...] = (0.5, 1.0)  # map size / image size, each 1 / integer
  edge_sigma: tuple[float, ...] = (1.0, 1.0)  # Gaussian smoothing before Sobel, level px
  edge_fraction: tuple[float, ...] = (0.1, 0.1)  # share of image pixels that are edges
  tau: tuple[float, ...] = (3.0, 3.0)  # chamfer truncation, level px
  # Texture suppression (`edge_map`): an edge must exceed this x its surround's mean gradient
  # (0: off); the surround's outer sigma is `surround_ratio` x edge_sigma. Off by default: 3
  # helped kitti_object (median 0.49 -> 0.33 deg, three frames) and broke the held-out
  # kitti_object_more (0.43 -> 1.27 deg), whose depth edges lie in foliage, which it removes.
  surround_inhibition: float = 0.0
  surround_ratio: float = 5.0
  dt_smoothing: float = 0.7  # Gaussian smoothing of the chamfer map, level px
  # Oriented chamfer (`orientation_map`): an edge point is drawn only to image edges whose
  # gradient runs along its contour's normal; this weight x (cos 2 phi, sin 2 phi) are two more
  # channels of the point's target (0: off, one channel). Every channel is scaled by
  # `channel_scale`, so that a point on an edge along its contour or far from any edge costs
  # what it costs on the chamfer map alone (the self-check's thresholds keep their meaning).
  # 1 (chosen on kitti_object among 0.5-2): single KITTI frames improved rotation in 93-98 %
  # of trials instead of 77-87 %, the worst result 1.36-2.20 deg instead of 2.55-3.27
  # (benchmarks/RESULTS.md, "Classical mode, the oriented chamfer"). Rigs (`rig_search`) turn
  # it off.
  orientation_weight: float = 1.0
  # (level index, free parameters) in order; see FREE. t_z is held: a few frames barely
  # observe it (rigs of RIG_FRAMES frames or more solve it: `rig_search`).
  stages: tuple[tuple[int, str], ...] = ((0, "rot"), (0, "rot+xy"), (1, "rot+xy"))
  num_iters: int = 10  # Gauss-Newton iterations per stage
  robust: RobustKernel = RobustKernel("cauchy", 0.3)  # on r in [0, 1]
  damping: float = 1.0  # Marquardt lambda of the free parameters
  # Starts: rotations by i * spacing about the camera axes (x pitch, y yaw, z roll), |i| <=
  # steps (75: leaving roll to the local iterations lost 10 % of the three-frame KITTI
  # trials), each with every shift by i * start_shift_m along the camera axes, |i| <=
  # start_shift_steps (none by default; `rig_search`: 27).
  start_spacing_deg: float = 0.75
  start_steps: tuple[int, int, int] = (2, 2, 1)
  start_shift_m: float = 0.1
  start_shift_steps: tuple[int, int, int] = (0, 0, 0)
  max_points: int = 3000  # edge-point budget per frame
  neighbours: int = 8  # k of the k-NN on viewing rays
  max_neighbour_deg: float = 1.0  # farther rays are not neighbours
  min_jump: float = 0.5  # metres
  min_rel_jump: float = 0.1  # of the point's range
  max_ramp: float = 0.3  # opposite neighbour nearer by more than this x jump: a slope, no edge
  jump_cap: float = 5.0  # metres
  contour_shift: float = 0.5  # edge points moved this share toward the background ray
  range_limits: tuple[float, float] = (1.0, 80.0)  # metres from the viewpoint
  # Contour rays start at the camera's centre instead of the scan origin where from the origin
  # this many times more points hide behind others (`scan_edges.viewpoint`; 0: always the
  # origin). On the shared DGP scene, whose sweeps are in the vehicle frame, fewer edge points
  # lie on the road (CAMERA_01 58 -> 25 %), and the cost rises away from the truth instead of
  # falling; the self-check then asks for CheckConfig.off_sensor_min_frames distinct frames
  # (one CAMERA_05 frame accepted 2 of 30 trials worse). KITTI and rendered streets keep the
  # origin (benchmarks/RESULTS.md, "Classical mode: where the contour rays start").
  viewpoint_ratio: float = 3.0
  view_margin: float = 0.05  # share of the image size kept around the view at T_init
  min_edge_points: int = 50  # fewer: no refinement, failed
  # Start results this far from the winner (frame 0) are another minimum (`Calibration.rival`).
  rival_apart_deg: float = 0.3
  rival_apart_m: float = 0.05
  canvas_multiple: int = 32  # maps are padded to multiples of this (shared shapes)
  border: float = 2.0  # level px

  def __post_init__(self):
    n = len(self.level_scales)
    if n == 0 or not len(self.edge_sigma) == len(self.edge_fraction) == len(self.tau) == n:
      raise ValueError("level_scales, edge_sigma, edge_fraction and tau need one entry per level")
    if not self.stages:
      raise ValueError("stages must not be empty")
    for level, free in self.stages:
      if not 0 <= level < n or free not in FREE:
        raise ValueError(f"stage ({level}, {free!r}): level must index level_scales and free "
                         f"be one of {sorted(FREE)}")

  def rig_search(self) -> ClassicalConfig:
    """This config searching and solving the translation too: for rigs of RIG_FRAMES frames
    or more, whose even and odd halves can vouch for it (`calib.check`). All six
    parameters free from the first stage, 9 start rotations x 27 start shifts: holding the
    translation while the rotation converges let the rotation absorb a 10-20 cm offset and
    stop 0.3-0.9 deg off on rendered rigs whose true pose had the lower cost
    (benchmarks/RESULTS.md, "Classical mode, shifted starts"). On the plain chamfer map
    (`orientation_weight` 0): a rig's frames do not share the wrong minima the orientation
    guards a few frames against, and the plain map is the more precise (13 rendered streets:
    0.02 against 0.11 deg median)."""
    return dataclasses.replace(self, stages=tuple((level, "all") for level, _ in self.stages),
                               start_steps=(1, 1, 0), start_shift_steps=(1, 1, 1),
                               orientation_weight=0.0)

  def few_frame_search(self) -> ClassicalConfig:
    """This config for FEW_FRAMES to RIG_FRAMES - 1 frames: all six parameters free after the
    first stage, damping 0.1 and 30 iterations a stage, so that every start runs down the valley
    a 10-20 cm translation error and the rotation it turns form to the pooled minimum. With
    the default stages the search stopped where it entered the valley, the rotation absorbing
    the start's translation (three kitti_object frames: 0.48 deg median; with the translation
    at the truth 0.15); run to the minimum, every start of that rig ends at the same pose, 0.25
    deg / 0.10 m from KITTI's calibration (benchmarks/RESULTS.md, "Classical mode, the few-
    frame search"). The translation of that minimum is reported only per axis where the
    self-check's sigma pins it. One or two frames keep the default: freed, their translation
    wandered (rendered streets' single frames 0.14 -> 0.26 m, 3 of 60 accepted worse)."""
    return dataclasses.replace(self, stages=((self.stages[0][0], "rot"),) + tuple(
        (level, "all") for level, _ in self.stages[1:]), damping=0.1, num_iters=30)

  @property
  def frees_all_six(self) -> bool:
    """Whether the last stage solves all six parameters (`few_frame_search`, `rig_search`)."""
    return FREE[self.stages[-1][1]] == FREE["all"]

  @property
  def channels(self) -> int:
    """D of F_I and the points' targets: the chamfer map, and the orientation's two."""
    return 3 if self.orientation_weight > 0 else 1

  @property
  def channel_scale(self) -> float:
    """1 / sqrt(1 + orientation_weight^2): the factor of every channel of F_I and targets."""
    return float(1.0 / np.sqrt(1.0 + self.orientation_weight ** 2))

  def align_config(self) -> AlignConfig:
    return AlignConfig(num_iters=self.num_iters, robust=self.robust, border=self.border,
                       min_points=10, normalize_features=False)


def check_inputs(image: np.ndarray, K: np.ndarray, points: np.ndarray, T_init: np.ndarray
                 ) -> None:
  """ValueError naming the input that makes no sense for the classical mode."""
  if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 16:
    raise ValueError(f"image must be an H x W x 3 RGB array (H, W >= 16), got shape {image.shape}")
  if image.dtype != np.uint8:
    raise ValueError(f"image must be uint8 RGB, got dtype {image.dtype}")
  if (K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0
      or not np.allclose(K[2], [0, 0, 1])):
    raise ValueError(f"K must be a finite pinhole 3x3 with fx, fy > 0 and last row 0 0 1, got "
                     f"{np.round(K, 3).tolist()}")
  if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
    raise ValueError(f"points must be a non-empty N x 3 array, got shape {points.shape}")
  if not np.all(np.isfinite(points)):
    raise ValueError(f"points has {int(np.sum(~np.isfinite(points).all(1)))} non-finite rows")
  R = T_init[:3, :3] if T_init.shape == (4, 4) else None
  if (R is None or not np.all(np.isfinite(T_init)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4)
      or np.linalg.det(R) <= 0 or not np.allclose(T_init[3], [0, 0, 0, 1])):
    raise ValueError(f"T_init must be a finite rigid 4x4 pose, got {np.round(T_init, 4).tolist()}")
