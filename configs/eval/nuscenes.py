r"""nuScenes wide-baseline benchmark (paper Tables 1 and 4; eval_protocols.md 2.2).

  --config configs/eval/nuscenes.py             ±10 m x-z + yaw (CorrI2P, the paper)
  --config configs/eval/nuscenes.py:yaw_only    yaw only (published CoFiI2P / TrafficLoc)

Table 4 (KITTI -> nuScenes) is the same benchmark evaluated with a model trained without nuScenes.
The data is the official v1.0-test split (150 scenes), CAM_FRONT only, with night scenes dropped
(description contains "night"). There is one pair per keyframe sample: the CAM_FRONT keyframe
image and its LIDAR_TOP keyframe, plus 3 sweeps each way at stride 4. Each sweep loses its ego box
(|x| < 0.8, |y| < 2.7 m) and moves into the keyframe LiDAR frame (data/readers/nuscenes.py). The
cloud is voxelized at 0.3 m and subsampled to 40,960 points (CorrI2P; CoFiI2P uses 0.2 m and 20,480).
It is perturbed as in KITTI, seeded by the sample index. The image drops its top 100 rows, is
scaled by 0.2 to 160x320, and is then scaled and cropped to 154x322 for the 14-px patches.
Computed: the same as configs/eval/kitti_odometry.py (RTE, geodesic and Euler-sum RRE, mean and
median over all pairs, Acc at 2 m/5 deg and 5 m/10 deg).
Differences from the baselines:
  - The sample set is not the baselines'. They walk all sample_data (sweeps included) with
    frame_skip 2 and may pair a LiDAR frame with a camera frame up to 10 m away; CorrI2P picks
    that camera frame at random. Here the pairs are synchronised keyframes only.
  - The baselines' filters (>= 45,000 points after the voxel, > 6,000 points in the image) and the
    18 hard-coded night tokens are not applied.
  - Metric and aggregation differences: as for KITTI.
"""

import ml_collections

from drs_vpt_jax.evaluation.protocols import benchmark_config


def get_config(arg: str = "") -> ml_collections.ConfigDict:
  if arg not in ("", "yaw_only"):
    raise ValueError(f"unknown variant {arg!r}; expected '' or 'yaw_only'")
  return benchmark_config(
      "nuscenes" + (f"_{arg}" if arg else ""), "/data/nuscenes",  # v1.0-test/, samples/, sweeps/
      "wide_baseline",
      lambda root, _: {"test": dict(kind="nuscenes", root=root, version="v1.0-test",
                                    camera="CAM_FRONT", lidar="LIDAR_TOP", exclude_night=True,
                                    accumulate=3, skip=4, ego_box=(0.8, 2.7))},
      max_translation=0.0 if arg == "yaw_only" else 10.0, point_budget=40_960, voxel=0.3,
      image="protocol", crop_top=100, image_scale=0.2, image_hw=(160, 320))
