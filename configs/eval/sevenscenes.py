r"""7-Scenes relocalization against a depth map (paper Table 2; eval_protocols.md 2.3).

  --config configs/eval/sevenscenes.py                 all seven scenes
  --config configs/eval/sevenscenes.py:chess,stairs    a subset

The queries are every frame of the official TestSplit.txt sequences, one image each (640x480,
scaled and cropped to the 392x518 aspect bucket). The scan is the scene's map: the depth of every
10th TrainSplit.txt frame, fused into 2 cm voxel centroids in the world frame
(data/readers/sevenscenes.py, depth_maps.MapConfig; cached under cache_dir). The map gets a random 50,000-point budget per
query, seeded by the query index. It is not perturbed: the model gets no initial pose, and the
world frame is the map's.
The ground truth is the dataset's KinectFusion ("dSLAM") poses with the depth intrinsics (focal
585), not ACE's RGB-registered variant and not the SfM pseudo-GT.
Computed, per scene: the median camera-centre distance |c_est - c_gt| (center_m, in cm in the
table) and the median geodesic rotation error, as DSAC*/ACE. Also the recall at 5 cm/5 deg (and
ACE's 10 cm/5 deg and 2 cm/2 deg), with failures counted as misses. The table has one column per
scene plus the mean over scenes (the papers' "average" recall) and all frames pooled. Both recalls
are given because the paper does not say which one it reports.
Differences: DSAC* takes the upper median (sorted[n // 2]); np.median averages the two middle
values for an even n.
"""

import ml_collections

from drs_vpt_jax.evaluation.protocols import benchmark_config

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")


def get_config(arg: str = "") -> ml_collections.ConfigDict:
  scenes = tuple(s for s in arg.split(",") if s) or SCENES
  unknown = sorted(set(scenes) - set(SCENES))
  if unknown:
    raise ValueError(f"unknown 7-Scenes scenes {unknown}; expected some of {SCENES}")
  return benchmark_config(
      "sevenscenes", "/data/7scenes", "relocalization",  # root holds chess/, fire/, ...
      lambda root, cache: {s: dict(kind="sevenscenes", root=root, scene=s, split="test",
                                   cache_dir=cache) for s in scenes},
      perturbation="none", max_translation=0.0, max_yaw_deg=0.0, point_budget=50_000,
      voxel=None, image="model", translation="center_m",
      thresholds=((0.05, 5.0), (0.10, 5.0), (0.02, 2.0)))
