r"""Full-size DRS-VPT on one accelerator: forward and train-step time, peak memory, MFU.

  python benchmarks/device_model.py [--reps 5] [--points 50000] [--peak-tflops 989]

The `full` preset computing in bf16 (float32 params, norms, heads and alignment), batch 1 of
4 views at 392 x 518 and benchmarks/ptv3.py's room scan with about --points level-0 voxels.
Attention uses cuDNN's fused kernel when it accepts the inputs, else XLA's (printed).
  - forward: the whole model with the 3 x 5 alignment;
  - train step: value_and_grad of a stand-in loss touching every output family (the paper's
    loss lives in drs_vpt_jax/losses.py once written) plus AdamW, DINOv2 frozen;
  - MFU: FLOPs of the forward without alignment (XLA cost analysis of the loop-free program)
    x 1 or x 3 (forward + backward), over the median time and the chip's dense bf16 peak.
Prints JSON; benchmarks/device_model.sh runs it with a time limit.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
from timing import median_ms  # benchmarks/timing.py, next to this script
from ptv3 import room  # benchmarks/ptv3.py, next to this script




def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--reps", type=int, default=5)
  parser.add_argument("--points", type=int, default=50_000)
  parser.add_argument("--preset", default="full", help="'tiny' for a quick check on CPU")
  parser.add_argument("--peak-tflops", type=float, default=989.0, help="dense bf16 (H100/H200)")
  args = parser.parse_args()

  import jax
  import jax.numpy as jnp
  import optax

  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.models.ptv3_host.prepare import prepare_batch
  from drs_vpt_jax.optim import with_frozen

  base = drs_vpt.preset(args.preset).with_compute_dtype(jnp.bfloat16)
  points, grid = room(args.points)
  scan = jax.tree.map(jnp.asarray, prepare_batch(
      [points], num_tokens=base.num_point_tokens, grid_size=grid,
      normals=np.tile([0.0, 0.0, 1.0], (len(points), 1))))
  images, K, _ = drs_vpt.example_inputs(base, batch=1, views=4, image_hw=(392, 518))
  params = drs_vpt.init_params(base, jax.random.key(0))

  def flops(config):
    cfg = drs_vpt.for_cost_analysis(config)
    fn = lambda p: drs_vpt.DRSVPT(cfg).apply(p, images, K, scan, align=False)
    cost = jax.jit(fn).lower(params).cost_analysis()
    return float((cost[0] if isinstance(cost, list) else cost)["flops"])

  def run(config):
    model = drs_vpt.DRSVPT(config)
    forward = jax.jit(lambda p: model.apply(p, images, K, scan).T_cam0_scan)

    def loss(p):
      out = model.apply(p, images, K, scan)
      return (jnp.mean(out.views.world_points**2) + jnp.mean(jnp.log(out.views.confidence))
              + jnp.mean(out.scan.points_tilde**2) + jnp.mean(out.T_cam0_scan**2))

    tx = with_frozen(optax.adamw(1e-4, b1=0.9, b2=0.95, weight_decay=0.05), params,
                     [r"^params/encoder/"])
    opt = tx.init(params)

    @jax.jit
    def step(p, o):
      value, grads = jax.value_and_grad(loss)(p)
      updates, o = tx.update(grads, o, p)
      return optax.apply_updates(p, updates), o, value

    out = {}
    start = time.perf_counter()
    jax.block_until_ready(forward(params))
    out["forward_compile_s"] = time.perf_counter() - start
    out["forward_ms"] = median_ms(lambda: jax.block_until_ready(forward(params)), args.reps)
    start = time.perf_counter()
    jax.block_until_ready(step(params, opt))
    out["train_step_compile_s"] = time.perf_counter() - start
    out["train_step_ms"] = median_ms(lambda: jax.block_until_ready(step(params, opt)), args.reps)
    return out

  result = {"benchmark": "device_model", "date": time.strftime("%Y-%m-%d"),
            "device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
            "preset": args.preset, "inputs": "4 views 392x518, batch 1, bf16 compute",
            "voxels": int(scan["size_0"][0]), "point_tokens": base.num_point_tokens}
  for impl in ("cudnn", None):
    config = dataclasses.replace(base, trunk=dataclasses.replace(base.trunk, attention_impl=impl))
    try:
      result |= run(config)
      result["attention"] = (impl or "xla") if jax.default_backend() == "gpu" else "cpu"
      break
    except Exception as e:  # noqa: BLE001 (cuDNN refuses some shapes/masks: fall back)
      result[f"attention_{impl}_error"] = f"{type(e).__name__}: {str(e)[:300]}"
  stats = jax.devices()[0].memory_stats() or {}
  result["peak_memory_gib"] = stats.get("peak_bytes_in_use", 0) / 2**30
  f = flops(base)
  result["gflops_forward_no_align"] = f / 1e9
  if "forward_ms" in result:
    peak = args.peak_tflops * 1e12
    result["mfu_forward"] = f / (result["forward_ms"] / 1e3) / peak
    result["mfu_train_step"] = 3 * f / (result["train_step_ms"] / 1e3) / peak
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
