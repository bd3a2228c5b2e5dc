r"""KITTI odometry wide-baseline benchmark (paper Table 1 and the ablations; eval_protocols.md 2.1).

  --config configs/eval/kitti_odometry.py            ±10 m x-z + yaw (CorrI2P / VP2P, the paper)
  --config configs/eval/kitti_odometry.py:yaw_only   yaw only, t = 0 (published CoFiI2P/TrafficLoc)

The pairs are sequences 09 and 10 × cameras P2 (image_2) and P3 (image_3). Every frame is used
once per camera, with none skipped: four sources (09_P2, 09_P3, 10_P2, 10_P3), about 5,584 pairs.
The scan is the full 360-degree Velodyne sweep, voxelized at 0.1 m in its own frame, then
subsampled to 40,960 points (CorrI2P / VP2P; CoFiI2P and TrafficLoc use 20,480; the paper
ablates 5k-50k: --config.protocol.point_budget=). The scan is then moved into the rectified camera
frame and perturbed by t = (U(-10, 10), 0, U(-10, 10)) m and yaw U(-180, 180] deg about camera y.
Each offset is seeded by the sample index within its source. The image is resized by 0.5, then
centre-cropped to 160x512 with K adjusted, then scaled and cropped to 154x518 for the ViT's 14-px
patches.
Computed (evaluation.metrics): RTE = |t(inv(T_est) T_gt)| and RRE as both the geodesic angle and
CorrI2P's Euler-sum('xzy'). Mean and median are over all pairs, and a failure counts with the
error of the unmoved scan. Acc is given at (2 m, 5 deg) and (5 m, 10 deg). There are rows per
source, the mean over sources, and all pairs pooled; the pooled row is the table's number.
Differences from the baselines:
  - CorrI2P / VP2P print the mean ± std with the Euler-sum RRE and no median. CorrI2P drops
    the last incomplete batch (5,568 pairs).
  - CoFiI2P reports the mean ± std over successful pairs only. TrafficLoc reports mean and median
    over the pairs with t < 5 m and r < 10 deg, with the geodesic RRE. The summaries' *_success
    stats are the comparable numbers.
  - Their yaw is drawn from U(-2pi, 2pi) with Python's `random`, so the angles are the same modulo
    2pi but the draws differ.
  - Their K scaling is c * s, against (c + 0.5) s - 0.5 here. Their resampling is cv2 bilinear;
    here it is Lanczos. They do not crop to a multiple of 14.
"""

import ml_collections

from drs_vpt_jax.evaluation.protocols import benchmark_config

SEQUENCES = ("09", "10")
CAMERAS = (2, 3)


def get_config(arg: str = "") -> ml_collections.ConfigDict:
  if arg not in ("", "yaw_only"):
    raise ValueError(f"unknown variant {arg!r}; expected '' or 'yaw_only'")
  return benchmark_config(
      "kitti_odometry" + (f"_{arg}" if arg else ""), "/data/kitti_odometry",  # ROOT/sequences/NN
      "wide_baseline",
      lambda root, _: {f"{seq}_P{cam}": dict(kind="kitti_odometry", root=root, sequences=(seq,),
                                             cameras=(cam,))
                       for seq in SEQUENCES for cam in CAMERAS},
      max_translation=0.0 if arg == "yaw_only" else 10.0, point_budget=40_960, voxel=0.1,
      image="protocol", image_scale=0.5, image_hw=(160, 512))
