r"""DRS-VPT model size, FLOPs and the tiny preset's speed on this machine.

  python benchmarks/model.py [--reps 5] [--points 50000] [--skip-flops]

Prints JSON with
  - parameter counts per component of the `full` preset (no allocation: eval_shape), the part
    MapAnything V1 provides and what V1 holds beyond it (its geometric-input encoders);
  - FLOPs of one `full` forward at 4 views of 392 x 518 (H x W) and a scan of about --points
    level-0 voxels, from XLA's cost analysis of the lowered program with every loop removed
    (`drs_vpt.for_cost_analysis`: a loop body would be counted once), without the alignment; the
    scan is benchmarks/ptv3.py's densely sampled room surface; Sonata's xCPE both dense (as XLA
    counts it) and over the neighbours that exist (`sparse_conv.cpe_flops`: what a CPU runs);
  - the `tiny` preset's forward (with the 3 x 5 alignment) and forward + backward times: median
    ms over --reps after compilation, 2 views of 168 x 224 and 2,000 raw points.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
from timing import median_ms  # benchmarks/timing.py, next to this script
from ptv3 import room  # benchmarks/ptv3.py, next to this script

MAPANYTHING_PARTS = ("encoder", "dense_head", "dense_regressor", "pose_head", "scale_head",
                     "trunk/fusion_norm", "trunk/proj_embed", "trunk/scale_token", "trunk/norm",
                     "trunk/blocks")
V1_TOTAL = 563_335_382  # reference note mapanything.md 5.1




def _counts(config) -> dict:
  from drs_vpt_jax.models import drs_vpt
  shapes = drs_vpt.param_shapes(config)
  per: dict[str, int] = {}
  for path, shape in shapes.items():
    key = path[0]
    if key == "trunk":
      key += "/" + ("blocks" if path[1].startswith("pairs_") else path[1])
    per[key] = per.get(key, 0) + int(np.prod(shape))
  mapanything = sum(n for k, n in per.items() if k in MAPANYTHING_PARTS)
  return {"per_component": per, "total": sum(per.values()),
          "from_mapanything_v1": mapanything,
          "mapanything_v1_total": V1_TOTAL,
          "mapanything_v1_not_used": V1_TOTAL - mapanything}


def _flops(config, num_voxels: int) -> dict:
  import jax
  import jax.numpy as jnp

  from drs_vpt_jax.models import drs_vpt, sparse_conv
  from drs_vpt_jax.models.ptv3 import Sonata
  from drs_vpt_jax.models.ptv3_host.prepare import prepare_batch
  from drs_vpt_jax.models.trunk import Trunk
  from drs_vpt_jax.models.vit import DinoV2
  cost_config = drs_vpt.for_cost_analysis(config)
  points, grid = room(num_voxels)
  scan = prepare_batch([points], num_tokens=config.num_point_tokens, grid_size=grid,
                       normals=np.tile([0.0, 0.0, 1.0], (len(points), 1)))
  images = jax.ShapeDtypeStruct((1, 4, 392, 518, 3), jnp.float32)
  K = jax.ShapeDtypeStruct((1, 4, 3, 3), jnp.float32)
  params = {"params": drs_vpt.abstract_params(config)}
  scan = jax.tree.map(jnp.asarray, scan)
  model = drs_vpt.DRSVPT(cost_config)
  c = cost_config

  def gflops(fn, *args):
    cost = jax.jit(fn).lower(*args).cost_analysis()
    return float((cost[0] if isinstance(cost, list) else cost)["flops"]) / 1e9

  start = time.perf_counter()
  total = gflops(lambda p, im, k, s: model.apply(p, im, k, s, align=False), params, images, K, scan)
  p = params["params"]
  encoder = gflops(lambda q, im: DinoV2(c.encoder, query_block=c.query_block).apply(
      {"params": q}, im)[0], p["encoder"], jax.ShapeDtypeStruct((4, 392, 518, 3), jnp.float32))
  sonata = gflops(lambda q, s: Sonata(c.sonata).apply({"params": q}, s["feat"][0],
                                                      jax.tree.map(lambda x: x[0], s))[0],
                  p["sonata"], scan)
  cpe_dense, cpe_existing = sparse_conv.cpe_flops(
      [np.asarray(scan[f"neighbours_{s}"][0]) for s in range(len(c.sonata.depths))],
      c.sonata.channels, c.sonata.depths)
  t = config.num_point_tokens
  trunk = gflops(lambda q, im, pt: Trunk(c.trunk).apply(
      {"params": q}, im, pt, jnp.ones((1, t), bool), jnp.zeros(1)), p["trunk"],
      jax.ShapeDtypeStruct((1, 4, 28, 37, c.trunk.image_dim), jnp.float32),
      jax.ShapeDtypeStruct((1, t, c.trunk.point_dim), jnp.float32))
  return {"inputs": "4 views 392x518 (HxW), batch 1",
          "voxels": int(scan["size_0"][0]), "voxel_cap": int(scan["valid_0"].shape[1]),
          "point_tokens": t, "gflops_forward": total,
          "gflops_by_part": {"encoder": encoder, "sonata": sonata, "trunk": trunk,
                             "heads_fusion_pyramids": total - encoder - sonata - trunk},
          # On CPU (float32) the xCPE multiplies only the neighbours that exist.
          "gflops_sonata_cpe": {"dense": cpe_dense / 1e9, "existing_neighbours": cpe_existing / 1e9},
          "gflops_sonata_on_cpu": sonata - (cpe_dense - cpe_existing) / 1e9,
          "lower_s": time.perf_counter() - start}


def _tiny_speed(reps: int) -> dict:
  import jax
  import jax.numpy as jnp

  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.models.ptv3_host.prepare import prepare_batch
  config = drs_vpt.preset("tiny")
  images, K, _ = drs_vpt.example_inputs(config, batch=1, views=2, image_hw=(168, 224))
  rng = np.random.default_rng(0)
  points = rng.uniform(-2, 2, (2000, 3)) + np.array([0.0, 0.0, 5.0])
  scan = jax.tree.map(jnp.asarray, prepare_batch(
      [points], num_tokens=config.num_point_tokens, grid_size=0.1,
      normals=np.tile([0.0, 0.0, 1.0], (2000, 1))))
  params = drs_vpt.init_params(config, jax.random.key(0))
  model = drs_vpt.DRSVPT(config)

  def loss(p):
    out = model.apply(p, images, K, scan)
    return (jnp.mean(out.views.world_points**2) + jnp.mean(out.pyramids.point_features[-1]**2)
            + jnp.mean(out.alignment.T_cam_scan**2))

  forward = jax.jit(lambda p: model.apply(p, images, K, scan).alignment.T_cam_scan)
  backward = jax.jit(jax.value_and_grad(loss))
  out = {}
  for name, fn in (("forward", forward), ("forward_backward", backward)):
    start = time.perf_counter()
    jax.block_until_ready(fn(params))
    out[f"{name}_compile_s"] = time.perf_counter() - start
    out[f"{name}_ms"] = median_ms(lambda: jax.block_until_ready(fn(params)), reps)
  return out | {"inputs": "2 views 168x224, 2,000 raw points, batch 1",
                "voxels": int(scan["size_0"][0]),
                "params": int(sum(x.size for x in jax.tree.leaves(params)))}


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--reps", type=int, default=5)
  parser.add_argument("--points", type=int, default=50_000)
  parser.add_argument("--skip-flops", action="store_true")
  args = parser.parse_args()

  from drs_vpt_jax.models import drs_vpt
  full = drs_vpt.preset("full")
  result = {"benchmark": "model", "date": time.strftime("%Y-%m-%d"),
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
            "params_full": _counts(full)}
  if not args.skip_flops:
    result["flops_full"] = _flops(full, args.points)
  result["tiny"] = _tiny_speed(args.reps)
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
