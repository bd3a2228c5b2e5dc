r"""Alignment demo: refine a perturbed pose on a synthetic problem and draw the result.

  python -m drs_vpt_jax.align.demo --config=configs/align.py --out=out/align_demo \
      [--config.demo.rot_deg=5 --config.demo.trans_m=0.8 --config.align.num_iters=5]

Builds a scan and a 3-level feature pyramid (1/4, 1/2, 1 of 392x518) whose ground-truth
pose is known, perturbs the pose, runs the coarse-to-fine Gauss-Newton refinement (5
iterations per level), prints the error after each level and writes a before/after overlay
(scan points coloured by their feature residual over a PCA image of the finest features).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

from absl import flags
import jax
from ml_collections import config_flags
import numpy as np

from drs_vpt_jax import geometry as geo
from drs_vpt_jax import viz
from drs_vpt_jax.align import synthetic
from drs_vpt_jax.align.configs import configs_from_dict
from drs_vpt_jax.align.types import AlignConfig
from drs_vpt_jax.align.refine import refine
from drs_vpt_jax.utils import cli

_CONFIG = config_flags.DEFINE_config_file("config", "configs/align.py",
                                          "Alignment config file (run from the repository root).")
_OUT = flags.DEFINE_string("out", "out/align_demo", "Output directory.")


def run(out_dir: str, seed: int, points: int, dim: int, image_hw: tuple[int, int],
        rot_deg: float, trans_m: float, config: AlignConfig = AlignConfig()) -> dict:
  """Run the demo; returns (and writes to out_dir/result.json) the per-level errors.

  Translation offsets are in metres; the scene spans depths of 4 to 12 m.
  """
  problem = synthetic.make_problem(seed, num_points=points, dim=dim, image_hw=image_hw,
                                   corr_px=(4.0, 4.0, 4.0))
  T_init = synthetic.perturb(problem.T_gt, rot_deg, trans_m, np.random.default_rng(seed + 1))
  # The synthetic point features are exact samples of unit-norm maps (see synthetic.py).
  config = dataclasses.replace(config, normalize_features=False)
  iters = config.num_iters
  fn = jax.jit(lambda T, P, levels, K: refine(T, P, levels, K, image_hw, config))
  fn(T_init, problem.points, problem.levels, problem.K).T_cam_scan.block_until_ready()
  start = time.perf_counter()
  out = fn(T_init, problem.points, problem.levels, problem.K)
  out.T_cam_scan.block_until_ready()
  seconds = time.perf_counter() - start

  rows = []
  for name, T in [("init", T_init)] + [(f"level {i}", T) for i, T in enumerate(out.T_levels)]:
    rot, trans = geo.pose_error(T, problem.T_gt)
    rows.append({"stage": name, "rot_deg": float(np.rad2deg(rot[0])),
                 "trans_m": float(trans[0])})
  print(f"{'stage':>8} {'map':>9} {'rot [deg]':>12} {'trans [m]':>12} {'cost first->last':>24}")
  for i, row in enumerate(rows):
    size = "" if i == 0 else "x".join(map(str, problem.levels[i - 1].image_features.shape[1:3]))
    cost = "" if i == 0 else "{:.3g} -> {:.3g}".format(*np.asarray(out.trace.cost[i - 1, 0])[[0, -1]])
    print(f"{row['stage']:>8} {size:>9} {row['rot_deg']:12.5f} {row['trans_m']:12.6f} {cost:>24}")
  print(f"refinement: {seconds * 1e3:.1f} ms ({len(out.T_levels)} levels x {iters} iterations, "
        f"{points} points, failed={bool(out.failed[0])})")

  image = _overlay(problem, T_init, out.T_cam_scan, rows)
  result = {"levels": rows, "refine_ms": seconds * 1e3, "failed": bool(out.failed[0]),
            "png": viz.save_png(os.path.join(out_dir, "overlay.png"), image)}
  with open(os.path.join(out_dir, "result.json"), "w") as f:
    json.dump(result, f, indent=2)
  print(f"wrote {result['png']}")
  return result


def _overlay(problem, T_init, T_refined, rows) -> np.ndarray:
  """Finest-level features (PCA) with scan points coloured by their feature residual |r|
  (blue 0 to red 1.5): misaligned points light up, aligned ones go blue."""
  finest = problem.levels[-1]
  image_map = finest.image_features[0]
  background = (0.6 * viz.feature_pca_rgb(np.asarray(image_map))).astype(np.uint8)
  views = []
  shown = slice(0, 1500)
  for T in (T_init, T_refined):
    p_cam = geo.transform(T[0], problem.points[0, shown])
    uv, valid = geo.project(p_cam, problem.K[0], problem.image_hw)
    sampled, _ = geo.bilinear_sample(image_map, uv)
    residual = np.linalg.norm(np.asarray(finest.point_features[0, shown] - sampled), axis=-1)
    views.append(viz.overlay_points(background, np.asarray(uv), residual, np.asarray(valid),
                                    radius=2, value_range=(0.0, 1.5),
                                    depth=np.asarray(p_cam[:, 2])))
  return viz.panel(views, [
      f"initial: {rows[0]['rot_deg']:.2f} deg, {rows[0]['trans_m']:.3f} m",
      f"refined: {rows[-1]['rot_deg']:.5f} deg, {rows[-1]['trans_m']:.6f} m"])


def main(argv):
  del argv
  cfg = _CONFIG.value
  align_config, _ = configs_from_dict(cfg)
  d = cfg.demo
  run(_OUT.value, d.seed, d.points, d.dim, (d.height, d.width), d.rot_deg, d.trans_m,
      align_config)


if __name__ == "__main__":
  cli.run(main, __doc__, "configs/align.py",
          "  --out DIR                output directory (default out/align_demo)",
          "python -m drs_vpt_jax.align.demo --config=configs/align.py --out=out/align_demo "
          "--config.demo.rot_deg=5 --config.align.num_iters=10")
