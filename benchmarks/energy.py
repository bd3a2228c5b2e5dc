r"""Where the learnt energy's minimum lies: cost sweeps about the truth and the drift per level.

  python benchmarks/energy.py --checkpoint out/train_long [--scenes 64] [--out DIR]

On the checkpoint's held-out scenes (its first eval source, as `benchmarks/basin.py`), with the
model's own pyramids, level intrinsics (`heads.pyramid.level_pixel_maps`) and alignment config:
  - sweep: each level's robust cost at exp(d e_k) T_gt for each of the six axes k of the left
    update (translation +-0.2 m, rotation +-2 deg, 21 steps), and where along it the cost is
    lowest (0 if the minimum is at the truth): of the sum the solver minimises ("sum", which
    falls wherever points leave the map) and of its mean per counted point ("mean");
  - drift: the refinement started at the truth, the pose error after each level.
Medians, 90th percentiles and worst scenes; JSON on stdout and in --out/energy.json.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os

import numpy as np

from basin import errors, load  # benchmarks/basin.py, next to this script

AXES = ("tx", "ty", "tz", "rx", "ry", "rz")  # the left update xi = (v, omega), camera frame
SPAN = (0.2, 0.2, 0.2, np.deg2rad(2.0), np.deg2rad(2.0), np.deg2rad(2.0))
STEPS = 21


def _stats(x: np.ndarray) -> dict[str, float]:
  return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)),
          "max": float(np.max(x))}


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--checkpoint", default="out/train_long")
  parser.add_argument("--scenes", type=int, default=64)
  parser.add_argument("--out", default=None, help="default: <checkpoint>/energy")
  args = parser.parse_args()

  import jax
  import jax.numpy as jnp

  from drs_vpt_jax import geometry as geo, train
  from drs_vpt_jax.align.gauss_newton import accumulate_normal_equations
  from drs_vpt_jax.align.types import PyramidLevel
  from drs_vpt_jax.models.heads.pyramid import level_pixel_maps
  from drs_vpt_jax.models.vit import PATCH, normalize

  cfg, model, params, step = load(args.checkpoint)
  config = model.config.align
  _, evals = train.build_pipelines(cfg, model.config)
  name, dataset = evals[0]
  batches = list(itertools.islice(iter(dataset), -(-args.scenes // cfg.eval.batch_size)))
  offsets = np.stack([np.eye(6)[k] * s for k, s in enumerate(SPAN)])[:, None] * np.linspace(
      -1, 1, STEPS)[None, :, None]  # [6, STEPS, 6]

  @jax.jit
  def run(p, b):
    out = model.apply({"params": p}, normalize(b["images"]), b["intrinsics"], b["scan"],
                      T_start=b["T_cam0_scan"])
    hw = b["images"].shape[2:4]
    maps = level_pixel_maps((hw[0] // PATCH, hw[1] // PATCH), len(out.pyramids.image_features))
    costs = []
    for level, pixel_map in enumerate(maps):
      pyr = out.pyramids
      lv = PyramidLevel(pyr.point_features[level], pyr.point_weights[level],
                        pyr.image_features[level], pyr.image_weights[level])
      K = geo.map_intrinsics(b["intrinsics"][:, 0], *pixel_map)

      def element(T, points, lvl, K):
        def cost(xi):
          ne = accumulate_normal_equations(geo.matmul(geo.se3_exp(xi), T), points, lvl, K,
                                           config)
          return jnp.stack([ne.cost, ne.cost / jnp.maximum(ne.num_valid, 1)])
        return jax.vmap(jax.vmap(cost))(jnp.asarray(offsets, T.dtype))
      costs.append(jax.vmap(element)(b["T_cam0_scan"], b["scan"]["coord_0"], lv, K))
    return jnp.stack(costs, 1), out.alignment.T_levels  # [B, L, 6, STEPS, 2], [L, B, 4, 4]

  argmins, drifts = [], []
  for batch in batches:
    costs, T_levels = jax.tree.map(np.asarray, run(params, jax.tree.map(jnp.asarray, batch)))
    best = np.argmin(costs, -2)  # [B, L, 6, 2]: of the sum, and of the mean per valid point
    argmins.append(np.linspace(-1, 1, STEPS)[best] * np.asarray(SPAN)[:, None])
    T_gt = np.asarray(batch["T_cam0_scan"], np.float64)
    drifts.append(np.stack([np.stack(errors(T.astype(np.float64), T_gt), -1) for T in T_levels],
                           1))  # [B, L, 2]
  argmins, drifts = np.concatenate(argmins), np.concatenate(drifts)
  units = [1.0] * 3 + [float(np.rad2deg(1.0))] * 3
  result = {"checkpoint": args.checkpoint, "step": step, "source": name,
            "scenes": len(argmins),
            "sweep_argmin": {f"{kind}/level_{l}": {
                axis: {"abs": _stats(np.abs(argmins[:, l, k, j]) * units[k]),
                       "signed_median": float(np.median(argmins[:, l, k, j]) * units[k])}
                for k, axis in enumerate(AXES)}
                for j, kind in enumerate(("sum", "mean")) for l in range(argmins.shape[1])},
            "units": "tx, ty, tz in m; rx, ry, rz in deg",
            "gt_drift": {f"level_{l}": {"rot_deg": _stats(drifts[:, l, 0]),
                                        "trans_m": _stats(drifts[:, l, 1])}
                         for l in range(drifts.shape[1])}}
  out = args.out or os.path.join(args.checkpoint, "energy")
  os.makedirs(out, exist_ok=True)
  with open(os.path.join(out, "energy.json"), "w") as f:
    json.dump(result, f, indent=1)
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
