r"""Full-size DRS-VPT on one accelerator: forward, train step and `Registrar` latency, memory, MFU.

  python benchmarks/device_model.py [--reps 5] [--points 50000] [--peak-tflops 989]

The `full` preset computing in bf16 (float32 params, norms, heads and alignment), batch 1 of
4 views at 392 x 518 and benchmarks/ptv3.py's room scan with about --points level-0 voxels.
Attention is "auto" (models/attention.py: cuDNN's fused kernel for bf16 on NVIDIA GPUs, the
Pallas splash kernel on TPUs), with XLA's as the fallback if that fails (printed).
  - forward: the whole model with the 3 x 5 alignment;
  - train step: train.make_train_step (the paper's loss through the unrolled alignment, AdamW
    by parameter group, DINOv2 frozen, NaN guard) on a 1-device mesh;
  - registrar: `Registrar.register` end to end (host preparation at the point bucket, device,
    copies back), skipped if the time left is short;
  - MFU: the loop-free FLOPs (XLA cost analysis) of the forward without alignment and of the
    train step's forward + backward, over the median times and the chip's dense bf16 peak.
Prints JSON; benchmarks/device_model.sh runs it with a time limit.
"""

from __future__ import annotations

import argparse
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

  from drs_vpt_jax import losses, train
  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.models.ptv3_host.prepare import prepare_batch
  from drs_vpt_jax.optim import OptimConfig, make_optimizer
  from drs_vpt_jax.registrar import Registrar

  started = time.perf_counter()
  base = drs_vpt.preset(args.preset).with_compute_dtype(jnp.bfloat16)
  points, grid = room(args.points)
  scan = jax.tree.map(jnp.asarray, prepare_batch(
      [points], num_tokens=base.num_point_tokens, grid_size=grid,
      normals=np.tile([0.0, 0.0, 1.0], (len(points), 1))))
  images, K, _ = drs_vpt.example_inputs(base, batch=1, views=4, image_hw=(392, 518))
  params = drs_vpt.init_params(base, jax.random.key(0))
  rng = np.random.default_rng(0)
  batch = {"images": jnp.asarray(rng.integers(0, 255, images.shape), jnp.uint8), "intrinsics": K,
           "depth": jnp.full(images.shape[:4], 5.0), "has_depth": jnp.ones(1, bool),
           "T_cam0_cami": jnp.broadcast_to(jnp.eye(4), (1, 4, 4, 4)),
           "T_cam0_scan": jnp.eye(4)[None], "is_metric": jnp.ones(1, bool), "scan": scan}

  def flops(config):
    cfg = drs_vpt.for_cost_analysis(config)
    fn = lambda p: drs_vpt.DRSVPT(cfg).apply(p, images, K, scan, align=False)
    cost = jax.jit(fn).lower(params).cost_analysis()
    return float((cost[0] if isinstance(cost, list) else cost)["flops"])

  def run(config):
    model = drs_vpt.DRSVPT(config)
    forward = jax.jit(lambda p: model.apply(p, images, K, scan).T_cam0_scan)
    tx, schedules = make_optimizer(OptimConfig(frozen=(r"^encoder/",)), params["params"])
    state = train.make_state(params["params"], tx, jax.random.key(1))
    step = jax.jit(train.make_train_step(model, tx, schedules["default"], losses.LossConfig()))
    out = {}
    start = time.perf_counter()
    jax.block_until_ready(forward(params))
    out["forward_compile_s"] = time.perf_counter() - start
    out["forward_ms"] = median_ms(lambda: jax.block_until_ready(forward(params)), args.reps)
    start = time.perf_counter()
    jax.block_until_ready(step(state, batch))
    out["train_step_compile_s"] = time.perf_counter() - start
    out["train_step_ms"] = median_ms(lambda: jax.block_until_ready(step(state, batch)), args.reps)
    out["train_step_gflops"] = train.step_flops(config, state, batch, losses.LossConfig()) / 1e9
    return out

  def registrar(config):
    reg = Registrar(config, params["params"], grid_size=grid, max_points=4 * args.points)
    frames = np.asarray(batch["images"][0])
    start = time.perf_counter()
    reg.register(frames, np.asarray(K[0]), points)
    out = {"registrar_compile_s": time.perf_counter() - start,
           "registrar_host_ms": median_ms(lambda: reg.prepare(frames, np.asarray(K[0]), points),
                                          args.reps),
           "registrar_ms": median_ms(lambda: reg.register(frames, np.asarray(K[0]), points),
                                     args.reps)}
    return out | {"registrar_bucket": reg.prepare(frames, np.asarray(K[0]), points).bucket}

  result = {"benchmark": "device_model", "date": time.strftime("%Y-%m-%d"),
            "device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
            "preset": args.preset, "inputs": "4 views 392x518, batch 1, bf16 compute",
            "voxels": int(scan["size_0"][0]), "point_tokens": base.num_point_tokens}
  emit = lambda part, d: print(json.dumps({"part": part} | d), flush=True)  # a run cut short
  emit("setup", result)                                                     # keeps each part
  for impl in ("auto", "xla"):
    config = base.with_attention(impl)
    try:
      result |= run(config) | {"attention": impl}
      emit("forward_and_train_step", {k: result[k] for k in result if "_ms" in k or "_s" in k})
      break
    except Exception as e:  # noqa: BLE001 (cuDNN refuses some shapes/masks: fall back)
      result[f"attention_{impl}_error"] = f"{type(e).__name__}: {str(e)[:300]}"
      emit(f"attention_{impl}_failed", {"error": result[f"attention_{impl}_error"]})
  if "forward_ms" in result and time.perf_counter() - started < 300:
    result |= registrar(config)
    emit("registrar", {k: v for k, v in result.items() if k.startswith("registrar")})
  stats = jax.devices()[0].memory_stats() or {}
  result["peak_memory_gib"] = stats.get("peak_bytes_in_use", 0) / 2**30
  f = flops(base)
  result["gflops_forward_no_align"] = f / 1e9
  if "forward_ms" in result:
    peak = args.peak_tflops * 1e12
    result["mfu_forward"] = f / (result["forward_ms"] / 1e3) / peak
    result["mfu_train_step"] = result["train_step_gflops"] * 1e9 / (
        result["train_step_ms"] / 1e3) / peak
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
