r"""Training configs: the paper's mix (`full`) and the embedded synthetic default (`synthetic`,
and its 2-hour version `synthetic_long` for `make train-long`).

  python -m drs_vpt_jax.train --config configs/mix.py:synthetic --workdir out/train_synthetic
  python -m drs_vpt_jax.train --config configs/mix.py:full --workdir gs://bucket/run \
      --config.init.mapanything=weights/ma_v1 --config.init.sonata=weights/sonata

`synthetic` is sized for a 2-core CPU (the tiny model, one 112 x 154 view, 1,500 points, scans
in their sensor's frame and an easy perturbation: yaw within 20 degrees and 1 m on the
camera's x-z plane, 1,500 steps in about 15 minutes, then 6 minutes of head refit) and, with no
pretrained weights here, trains the image encoder too (Sonata stays fixed and its random
features reach the point pyramid only, not the trunk's point tokens, see below); its
reprojection loss also counts each point's depth error (`depth_weight`, align/loss.py).
`full` is the paper's recipe: ViT-L + Sonata + the 24-block trunk initialised from MapAnything
V1 and Sonata, 4 views at 518 long side, 50k points, the wide-baseline perturbation, bf16
compute, FSDP over the trunk, the encoder and Sonata (params and Adam moments). `full_<chip>`
(e.g. `full_v5e`) is `full` with the per-host batch and FSDP size measured to fit that TPU chip
(TPU_RECIPES below; launch/README.md). Attention and other kernels follow the platform the
program is compiled for (models/attention.py), so no config names one.
"""

import ml_collections
from ml_collections import config_dict


def _base() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.model = dict(preset="full", overrides={})
  c.init = dict(mapanything=config_dict.placeholder(str), dinov2=config_dict.placeholder(str),
                sonata=config_dict.placeholder(str))
  c.data = dict(
      sources={}, weights={},
      pipeline=dict(batch_size=1, image_hw=(392, 518), point_budget=50_000, voxel=None,
                    perturbation="wide_baseline", max_translation=10.0, max_yaw_deg=180.0,
                    scan_frame="camera", random_crop=True, num_workers=4, skip_bad=True,
                    stage_ratios=config_dict.placeholder(tuple), read_threads=2, read_ahead=8),
      grid_size=config_dict.placeholder(float))  # None: adaptive (5 mm - 10 cm)
  c.eval = dict(sources={}, every=5000, batches=50, batch_size=1)
  c.optim = dict(lr=2e-4, warmup_steps=2000, total_steps=200_000, min_lr_ratio=1e-3,
                 weight_decay=0.05, clip_norm=1.0, frozen=[r"^encoder/"],
                 groups=[[r"^sonata/", 0.1], [r"^trunk/pairs_", 0.5]])
  c.loss = dict(criterion="l2", confidence_alpha=0.2, pointmap_weight=10.0, reproj_weight=1.0,
                scan_pose_weight=1.0,
                reprojection=dict(clamp=50.0, gate=True, success_factor=3.0, min_points=10,
                                  depth_weight=0.0))
  c.mesh = dict(data=-1, fsdp=1, rules=())
  c.train = dict(steps=200_000, log_every=50, checkpoint_every=2000, keep=3, keep_best=1,
                 nan_limit=20, peak_flops_per_device=config_dict.placeholder(float),
                 # FLOP/s and MFU in the logs: counting costs one more trace of the model
                 # before the first step (about 10 s for the tiny preset on a CPU).
                 count_flops=True,
                 # Wall-clock seconds of training (from the first step) after which the run
                 # ends as at its last step (evaluation, checkpoint, pictures); None: no limit.
                 time_limit_s=config_dict.placeholder(float),
                 gt_starts=dict(fraction=0.0, max_rot_deg=15.0, max_trans_m=1.0,
                                near_fraction=0.0, near_rot_deg=2.0, near_trans_m=0.1,
                                # From this step on every start in the near range; None: never.
                                near_from_step=config_dict.placeholder(int)),
                 # After the end-to-end steps: the scan-pose head alone refitted on the trunk's
                 # outputs for `examples` training examples (drs_vpt_jax/head_refit.py); 0: none.
                 head_refit=dict(examples=0, steps=6000, batch=64, lr=3e-3))
  return c


def _full(c: ml_collections.ConfigDict) -> None:
  c.model.overrides = {"dtype": "bfloat16", "sonata": {"dtype": "bfloat16", "remat": True},
                       "trunk": {"dtype": "bfloat16", "remat": "dots_no_batch"},
                       "align": {"batch_mode": "vmap"}}
  root = "/data"  # each dataset's root; override per cluster (--config.data.sources.kitti.root=)
  c.data.sources = {
      # Every source gives 4 views (a batch holds one view count): connected covisible sets
      # with one reference scan (paper, "Multi-View Sampling"; python -m
      # drs_vpt_jax.data.precompute fills their covisibility cache before training).
      "kitti": dict(kind="kitti_odometry", root=f"{root}/kitti_odometry",
                    sequences=["00", "01", "02", "03", "04", "05", "06", "07", "08"],
                    num_views=4),
      "nuscenes": dict(kind="nuscenes", root=f"{root}/nuscenes", version="v1.0-trainval",
                       num_views=4),
      # Full 360-degree sweeps against every ring / surround camera (paper, "Datasets").
      "argoverse2": dict(kind="argoverse2", root=f"{root}/argoverse2/sensor/train",
                         cameras=["ring_front_center", "ring_front_left", "ring_front_right",
                                  "ring_side_left", "ring_side_right", "ring_rear_left",
                                  "ring_rear_right"], num_views=4),
      "pandaset": dict(kind="pandaset", root=f"{root}/pandaset",
                       cameras=["front_camera", "front_left_camera", "front_right_camera",
                                "left_camera", "right_camera", "back_camera"], num_views=4),
      # "Sparse LiDAR returns within the camera frustums" (paper): the undistorted sweeps
      # cropped to each camera's frustum grown by 10 %.
      "oxford_spires": dict(kind="oxford_spires", root=f"{root}/oxford_spires",
                            calibration=f"{root}/oxford_spires/sensor.yaml",
                            cameras=["cam0", "cam1", "cam2"], frustum_margin=0.1,
                            num_views=4),
      "grandtour": dict(kind="grandtour", root=f"{root}/grandtour", lidar="hesai",
                        cameras=["hdr_front", "hdr_left", "hdr_right"], num_views=4),
      # SfM points as up-to-scale scans (paper): not metric, no scale loss.
      "megadepth": dict(kind="megadepth", root=f"{root}/megadepth", num_views=4),
      # Laser-scan depth as MapAnything's WAI processing leaves it (rendered from the scan mesh
      # for ScanNet++); the scan is the map fused from the scene's depth. kind="eth3d" and
      # kind="scannetpp" read the releases themselves (against the laser scans).
      "eth3d": dict(kind="wai", root=f"{root}/wai/eth3d", num_views=4, threshold=0.025),
      "scannetpp": dict(kind="wai", root=f"{root}/wai/scannetppv2", num_views=4),
      # Object videos: the depth of each video fused into its scan (small scenes, paper).
      "wildrgbd": dict(kind="wildrgbd", root=f"{root}/wildrgbd", num_views=4),
      "sevenscenes": dict(kind="sevenscenes", root=f"{root}/7scenes", scene="redkitchen",
                          split="train", num_views=4),
      "synthetic": dict(kind="synthetic", scenes=dict(num_views=4, image_hw=(392, 518)),
                        size=1_000_000),
  }
  # The paper gives no per-dataset weights: these weigh the driving sweeps (the low-overlap
  # case the paper targets) above the rest.
  c.data.weights = {"kitti": 3.0, "nuscenes": 3.0, "argoverse2": 3.0, "pandaset": 2.0,
                    "oxford_spires": 1.0, "grandtour": 1.0, "megadepth": 1.0, "eth3d": 0.5,
                    "scannetpp": 1.0, "wildrgbd": 0.5, "sevenscenes": 1.0, "synthetic": 1.0}
  c.data.pipeline.batch_size = 2  # per host
  # Sonata's stage caps at the measured LiDAR bounds (prepare.LIDAR_STAGE_RATIOS): 65,536 rows
  # at every stage would hold 3.5x more rows than any shared KITTI sweep pools to.
  c.data.pipeline.stage_ratios = (1.0, 1.0, 0.5, 0.25, 0.125)
  c.mesh = dict(data=-1, fsdp=8, rules=((r"^trunk/pairs_.*kernel$", "fsdp"),
                                        (r"^encoder/blocks_.*kernel$", "fsdp"),
                                        (r"^sonata/.*kernel$", "fsdp")))
  c.eval.sources = {"kitti_09": dict(kind="kitti_odometry", root=f"{root}/kitti_odometry",
                                     sequences=["09", "10"])}


def _synthetic(c: ml_collections.ConfigDict) -> None:
  # No pretrained weights here: the image encoder trains. Sonata stays at its random
  # initialisation (its backward would be 2/3 of the CPU step; its random features still
  # describe local geometry, and the fusion, trunk and point pyramid above it train).
  # The trunk's point tokens from Sonata's inputs (coord / scale, normal) instead of its random
  # features (DRSVPTConfig.point_tokens; the paper's "sonata" needs its pretrained weights):
  # the 8-scene overfit's head 0.56x / 0.92x -> 0.26x / 0.40x the prior (benchmarks/RESULTS.md).
  c.model = dict(preset="tiny", overrides={"encoder_frozen": False, "sonata_frozen": True,
                                           "detach_start": True, "point_tokens": "input",
                                           "align": {"batch_mode": "vmap"}})
  scenes = dict(num_views=1, image_hw=(112, 154), lidar_beams=16, lidar_steps=512,
                map_views=3, map_hw=(45, 60))
  # Scenes are rendered once into the scene cache (data/scene_cache.py) and then read: a
  # resumed run, a second run and `make train-long`'s later epochs never ray cast again.
  cache = "~/.cache/drs_vpt_jax/scenes"
  c.data.sources = {"synthetic": dict(kind="synthetic", scenes=scenes, split="train",
                                      size=100_000, cache=cache)}
  c.data.weights = {"synthetic": 1.0}
  c.data.pipeline.update(batch_size=2, image_hw=(112, 154), point_budget=1500, max_translation=1.0,
                         max_yaw_deg=20.0, scan_frame="sensor", random_crop=False, num_workers=0)
  c.data.grid_size = 0.1
  c.eval = dict(sources={"heldout": dict(kind="synthetic", scenes=scenes, split="heldout",
                                         size=64, cache=cache)},
                every=500, batches=32, batch_size=2)
  # The paper's pixel loss rewards pushing a misaligned scan away from the camera (its image
  # shrinks, and every residual with it); the depth term removes that drift (align/loss.py).
  c.loss.reprojection.depth_weight = 1.0
  c.optim = dict(lr=1e-3, warmup_steps=100, total_steps=1500, min_lr_ratio=0.05,
                 weight_decay=0.05, clip_norm=1.0, frozen=[], groups=[])
  # The unrolled solver's gradient from a far-off start swamped the head's own terms (the
  # head then learnt nothing, benchmarks/RESULTS.md): the head learns from its terms, the
  # refinement from L_reproj, half of it started near the truth (PixLoc's training starts).
  c.train.update(steps=1500, log_every=25, checkpoint_every=500, keep=2)
  c.train.gt_starts.fraction = 0.5
  # The head alone refitted on the trained trunk's outputs (head_refit.py; about 6 minutes): on
  # the 64 held-out scenes 0.94x / 0.82x -> 0.86x / 0.51x the prior (benchmarks/RESULTS.md).
  c.train.head_refit.examples = 4000


def _synthetic_long(c: ml_collections.ConfigDict) -> None:
  """`synthetic` for `make train-long` (about 1 h 40 min on 2 quiet CPU cores at 1.9 steps/s,
  measured 2026-12-24, then about 20 minutes of head refit; resumable): 10,000 training
  scenes, each rendered once into the scene cache and seen about twice with fresh
  perturbations, 6.7x the steps, half of the ground-truth starts near the truth, then 1,500
  steps at the schedule's last learning rate with every ground-truth start near it;
  evaluations every 2,000 steps; then the scan-pose head refitted on the trunk's outputs."""
  _synthetic(c)
  c.data.sources.synthetic.size = 10_000
  c.optim.update(total_steps=10_000, warmup_steps=300)
  c.train.update(steps=11_500, checkpoint_every=500, keep=2)
  # Half of the ground-truth starts within 2 deg / 0.1 m: the wide ones alone trained the basin
  # but left the energy flat at the truth (2.45 deg / 0.139 m drift after 10,000 steps; 1,500
  # steps of near starts took it to 1.14 deg / 0.036 m, benchmarks/RESULTS.md); the mixture
  # alone still left 1.66 deg at step 10,000, so the last 1,500 steps start all of them near.
  c.train.gt_starts.near_fraction = 0.5
  c.train.gt_starts.near_from_step = 10_000
  # The head trained end to end stays at 0.93x / 0.60x the prior where the same head refitted
  # on its trunk's outputs reaches 0.45x / 0.42x (512 unseen scenes; about 20 more minutes;
  # settings chosen on those scenes, benchmarks/RESULTS.md "Head refit").
  c.train.head_refit.examples = 16_000
  c.eval.every = 2_000


# `full` per TPU chip, from ahead-of-time compiles of its train step (python -m drs_vpt_jax.aot;
# benchmarks/RESULTS.md, "Ahead-of-time TPU compiles"): devices per host (as the topology lists
# them), the per-device batch that fits, the trunk's remat policy and the FSDP axis size (a
# divisor of the slice's devices). In comments: XLA's assigned HBM per device.
TPU_RECIPES = {
    # 16 GiB: batch 1 10.7 (dots_no_batch), batch 2 15.6 (dots_no_batch, too tight), 13.8 (full).
    "v5e": dict(devices_per_host=4, per_device_batch=2, remat="full", fsdp=8),
    # 95 GiB (v5p:2x2x1, 4 devices of one megacore chip each): batch 1 11.2, batch 4 38.0.
    "v5p": dict(devices_per_host=4, per_device_batch=4, remat="dots_no_batch", fsdp=4),
    # 32 GiB: batch 1 16.3.
    "v6e": dict(devices_per_host=4, per_device_batch=1, remat="dots_no_batch", fsdp=8),
    # 16 GiB per TensorCore (v4:2x2x1 lists 8): batch 1 11.6.
    "v4": dict(devices_per_host=8, per_device_batch=1, remat="dots_no_batch", fsdp=8),
}


def _on_tpu(chip: str):
  def apply(c: ml_collections.ConfigDict) -> None:
    _full(c)
    recipe = TPU_RECIPES[chip]
    c.data.pipeline.batch_size = recipe["devices_per_host"] * recipe["per_device_batch"]
    c.mesh.fsdp = recipe["fsdp"]
    c.model.overrides.trunk.remat = recipe["remat"]
  return apply


def get_config(arg: str = "synthetic") -> ml_collections.ConfigDict:
  c = _base()
  variants = {"full": _full, "synthetic": _synthetic, "synthetic_long": _synthetic_long} | {
      f"full_{chip}": _on_tpu(chip) for chip in TPU_RECIPES}
  if arg not in variants:
    raise ValueError(f"unknown variant {arg!r}; expected one of {sorted(variants)}")
  variants[arg](c)
  c.variant = arg
  return c
