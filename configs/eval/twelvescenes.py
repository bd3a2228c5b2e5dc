r"""12-Scenes zero-shot relocalization against a depth map (paper Table 3; eval_protocols.md 2.4).

  --config configs/eval/twelvescenes.py                all 4 buildings / 12 rooms
  --config configs/eval/twelvescenes.py:apt1,office2   some buildings

The queries of each room are the frames of its first sequence (split.txt "sequence0"), as DSAC*/ACE
use them. Frames with an INF pose are skipped. The images are served at the depth's 640x480 with
the colour K scaled (fx and fy kept apart; DSAC* uses their mean, see
--config.sources.<room>.mean_focal), then scaled and cropped to the 392x518 aspect bucket. The
scan is the room's map, fused from every 10th remaining (training) frame at 2 cm. It gets a random
50,000-point budget per query and is not perturbed.
Computed: per room, the median camera-centre distance (cm) and geodesic rotation (deg), and the
recall at 5 cm/5 deg with failures counted as misses. Table 3 reports buildings ("scene-level
aggregation"). So the runner pools the errors of each building's rooms (`groups`, by
evaluation.metrics.pool_errors) and summarizes each building over its frames. The building
median is then the median over its frames, not a mean of room medians. The table's "mean over
scenes" is the mean over buildings, and "pooled" is all frames of all rooms. The paper's overall
53.6 % is not the mean of its four building recalls (50.4 %), so it is probably pooled.
"""

import ml_collections
from ml_collections import config_dict

BUILDINGS = {
    "apt1": ("kitchen", "living"),
    "apt2": ("bed", "kitchen", "living", "luke"),
    "office1": ("gates362", "gates381", "lounge", "manolis"),
    "office2": ("5a", "5b"),
}


def get_config(arg: str = "") -> ml_collections.ConfigDict:
  buildings = tuple(b for b in arg.split(",") if b) or tuple(BUILDINGS)
  unknown = sorted(set(buildings) - set(BUILDINGS))
  if unknown:
    raise ValueError(f"unknown 12-Scenes buildings {unknown}; expected some of {tuple(BUILDINGS)}")
  c = ml_collections.ConfigDict()
  c.name = "twelvescenes"
  c.root = "/data/12scenes"  # holds apt1/kitchen/, ...; --config.root=
  c.cache_dir = config_dict.placeholder(str)
  c.checkpoint = config_dict.placeholder(str)
  c.model = dict(preset="full", overrides={})
  c.grid_size = config_dict.placeholder(float)
  c.batch_size = 1
  c.max_samples = config_dict.placeholder(int)  # per room; None = all queries
  c.table = "relocalization"
  c.protocol = dict(
      name=c.name, perturbation="none", max_translation=0.0, max_yaw_deg=0.0,
      point_budget=50_000, voxel=config_dict.placeholder(float), repeat_points=False,
      image="model", crop_top=0, image_scale=1.0, image_hw=config_dict.placeholder(tuple),
      model_long_side=518, patch=14,
      translation="center_m", thresholds=((0.05, 5.0), (0.10, 5.0), (0.02, 2.0)))
  c.sources = {f"{b}_{room}": dict(kind="twelvescenes", root=c.get_ref("root"), room=f"{b}/{room}",
                                   split="test", cache_dir=c.get_ref("cache_dir"), mean_focal=False)
               for b in buildings for room in BUILDINGS[b]}
  c.groups = {b: tuple(f"{b}_{room}" for room in BUILDINGS[b]) for b in buildings}
  return c
