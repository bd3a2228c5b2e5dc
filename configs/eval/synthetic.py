r"""Synthetic held-out benchmark: the harness's CPU smoke test, for configs/mix.py:synthetic.

The samples are the 64 held-out scenes (seeds from 1,000,000) that `make train` evaluates,
with the scene settings of configs/mix.py:synthetic: one 112x154 view, a 16-beam LiDAR in
streets and a 3-view map cloud in rooms, each in its sensor's frame. The perturbation is the
one that model trained on: the wide-baseline recipe, reduced to U(-1, 1) m on camera x and z and
yaw U(-20, 20] deg, applied in the sensor's frame (the rig's extrinsic perturbed), seeded by the
sample index. Training's evaluation draws its perturbations from the pipeline's seed instead,
so the two medians of one checkpoint differ by the sampling of 64 draws, not by the scenes. The scan is
subsampled to 1,500 points. The image is already in the 112x154 aspect bucket at long side 154,
so it is left as is. With the tiny model this runs on a 2-core CPU in about a minute.
Computed: as the outdoor benchmarks (RTE = |t(inv(T_est) T_gt)|, geodesic and Euler-sum RRE, mean
and median over all pairs, failures at the unmoved scan's error). Acc is at thresholds scaled to
the easy perturbation, (0.1 m, 2 deg) and (0.25 m, 5 deg), and at the outdoor (2 m, 5 deg).
No baseline reports this set.
"""

import ml_collections

from drs_vpt_jax.evaluation.protocols import benchmark_config

SCENES = dict(num_views=1, image_hw=(112, 154), lidar_beams=16, lidar_steps=512, map_views=3,
              map_hw=(45, 60))


def get_config(arg: str = "") -> ml_collections.ConfigDict:
  if arg:
    raise ValueError(f"unknown variant {arg!r}; the synthetic benchmark has none")
  c = benchmark_config(
      "synthetic", None, "wide_baseline",  # no root: the scenes are rendered
      lambda *_: {"heldout": dict(kind="synthetic", scenes=SCENES, split="heldout", size=64)},
      max_translation=1.0, max_yaw_deg=20.0, scan_frame="sensor", point_budget=1500, voxel=None, image="model",
      model_long_side=154, thresholds=((0.1, 2.0), (0.25, 5.0), (2.0, 5.0)))
  c.model = dict(preset="tiny", overrides={"encoder_frozen": False, "sonata_frozen": True,
                                           "align": {"batch_mode": "vmap"}})
  c.grid_size, c.batch_size = 0.1, 2
  return c
