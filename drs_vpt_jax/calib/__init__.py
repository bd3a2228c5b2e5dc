"""Targetless calibration (the classical mode): `align`'s Gauss-Newton engine driven by
hand-crafted edge features, no weights.

Targetless camera-LiDAR calibration refinement from a nearby initial guess: scan points on
depth discontinuities (occluding contours) should project onto image edges.

  image, per level (map size / image size in `level_scales`): grayscale, area-downsampled,
    Gaussian-smoothed Sobel magnitude thinned by non-maximum suppression; the strongest
    `edge_fraction` of pixels are edges (optionally not texture: `edge_map`'s surround
    suppression, off by default). The one-channel map is a truncated, lightly smoothed
    chamfer distance F_I = min(DT / tau, 1), DT the Euclidean distance (level pixels) to the
    nearest edge: linear near an edge, so a Gauss-Newton step moves a point by its distance,
    and flat beyond tau, so far clutter exerts no pull. Oriented (`orientation_weight`, on
    for fewer than RIG_FRAMES frames): two more channels, the doubled gradient direction of
    the nearest edge weighted by its nearness, so an edge point is drawn only to edges along
    its own contour (Shotton et al., "Multiscale categorical object recognition using contour
    fragments", PAMI 2008; Liu et al., "Fast directional chamfer matching", CVPR 2010).
  scan: for each point, the range jump to its k nearest viewing rays from the scan origin
    (k-NN on unit directions, so any unordered cloud works, not only ring-ordered sweeps), in
    the spirit of Levinson & Thrun (RSS 2013); from the camera's centre instead where far more
    points hide behind others seen from the origin, as in a sweep stored in the vehicle's
    frame (`scan_edges.viewpoint`). A jump counts when the point is in front of an
    adjacent neighbour (none nearer in about the same direction) by `min_jump` metres and
    `min_rel_jump` of its range, and the neighbour on the opposite side is not nearer by a
    comparable amount: occluding contours (one point wide) and thin poles pass, surfaces seen
    at grazing angles such as distant ground do not. Weight sqrt(min(jump, cap) / cap); only
    points seen from T_init (plus a margin), the `max_points` strongest; each with its
    contour's normal in the image (the range gradient across the rays, projected at T_init).

Residual per edge point: r = target - F_I(pi(K T P)), the target 0 on the chamfer channel and
the point's doubled normal on the orientation channels (`normalize_features` is off: the
channels are distances and directions, not descriptors). The objective has a narrow basin (about
half a degree) and rotation and translation trade off along a valley, so the search is
  - multi-start: a grid of rotations (`start_steps` x `start_spacing_deg`) crossed with a grid
    of shifts (`start_shift_steps` x `start_shift_m`) about T_init, all refined in one batched
    call, the lowest final cost wins;
  - staged: each stage is (level, free parameters); the others are held by a large damping.
    Depth (t_z) is held in the default stages (one or two frames barely observe it, and
    freed their translation wanders). FEW_FRAMES to RIG_FRAMES - 1 frames free all six after
    a rotation stage and run each start down the valley to the pooled minimum
    (`few_frame_search`: damping 0.1, 30 iterations a stage; three KITTI frames 0.48 -> 0.25
    deg); rigs of RIG_FRAMES frames or more search shifts too (`rig_search`).
Only a nearby initial guess converges (about 2 degrees / 20 cm at KITTI's focal length). One
frame constrains translation weakly, so expect little translation gain: on the shared KITTI
frames (benchmarks/classical_kitti.py) one frame's rotation error falls in 93-98 % of 1-2 deg /
10-20 cm perturbations (77-87 % on the plain chamfer map), to 0.45-0.60 deg at the median,
six frames' together in 100 %, while the median translation error stays about where it was. Rigs of
RIG_FRAMES frames or more (`rig_search`): rendered streets' rotation in 100 %, to 0.025-0.05
deg, and their translation to 3-8 mm.

Conventions: OpenCV camera (+x right, +y down, +z forward), T_cam_scan maps scan points into
the camera, K at the image's resolution, poses perturbed on the left (camera frame).

Modules, top down (each imports only those below it, and `align` never imports this package):
  demo         `make demo`: a rendered street calibrated, before and after;
  run          `register --mode classical`: calibrate, self-check, per-frame results;
  check        whether a result can be trusted (the cost test, votes, halves, observability);
  solve        `calibrate(frames, config)`: the multi-start, staged, multi-frame solve;
  starts       the start grid about the guess (and random perturbations for benchmarks);
  image_edges  F_I per level: edge maps, chamfer and orientation maps;
  scan_edges   depth-discontinuity points and their contour normals;
  config       ClassicalConfig, the stage kinds, input checks.
"""

from drs_vpt_jax.calib.check import CheckConfig, Verdict
from drs_vpt_jax.calib.config import ClassicalConfig
from drs_vpt_jax.calib.solve import Calibration, Frame, calibrate
