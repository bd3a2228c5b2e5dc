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

from drs_vpt_jax.evaluation.protocols import benchmark_config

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
  return benchmark_config(
      "twelvescenes", "/data/12scenes", "relocalization",  # root holds apt1/kitchen/, ...
      lambda root, cache: {f"{b}_{room}": dict(kind="twelvescenes", root=root,
                                               room=f"{b}/{room}", split="test",
                                               cache_dir=cache, mean_focal=False)
                           for b in buildings for room in BUILDINGS[b]},
      groups={b: tuple(f"{b}_{room}" for room in BUILDINGS[b]) for b in buildings},
      perturbation="none", max_translation=0.0, max_yaw_deg=0.0, point_budget=50_000,
      voxel=None, image="model", translation="center_m",
      thresholds=((0.05, 5.0), (0.10, 5.0), (0.02, 2.0)))
