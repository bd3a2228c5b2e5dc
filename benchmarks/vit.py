r"""DINOv2 forward speed on this machine, JAX vs HF transformers (torch) in one process.

  python benchmarks/vit.py [--reps 10] [--threads 0]

Measures ViT-S/14 at 518x518, batch 1, random weights converted from the HF model (so both
compute the same function): median forward ms of each, their ratio, JAX compile seconds, and the
FLOPs of ViT-L/14 at 518x518 and 392x518 (H x W) from the jitted HLO cost analysis (unblocked
attention, since XLA counts a loop body once). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
from timing import median_ms  # benchmarks/timing.py, next to this script




def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--reps", type=int, default=10)
  parser.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
  args = parser.parse_args()

  import jax
  import jax.numpy as jnp
  import torch
  import transformers

  from drs_vpt_jax.convert import dinov2 as convert_dinov2
  from drs_vpt_jax.models.vit import DinoV2, variant

  threads = args.threads or os.cpu_count()
  torch.set_num_threads(threads)
  hf = transformers.Dinov2Model(transformers.Dinov2Config(
      hidden_size=384, num_hidden_layers=12, num_attention_heads=6, image_size=518,
      patch_size=14, layerscale_value=1.0, layer_norm_eps=1e-6)).eval()
  params, report = convert_dinov2.convert({k: v.numpy() for k, v in hf.state_dict().items()})
  x = torch.randn(1, 3, 518, 518)
  images = jnp.asarray(x.permute(0, 2, 3, 1).numpy())

  model = DinoV2(report.config)
  forward = jax.jit(lambda p, im: model.apply({"params": p}, im)[0])
  start = time.perf_counter()
  compiled = forward.lower(params, images).compile()
  compile_s = time.perf_counter() - start
  jax_ms = median_ms(lambda: compiled(params, images).block_until_ready(), args.reps)
  with torch.no_grad():
    torch_ms = median_ms(lambda: hf(pixel_values=x), args.reps)
    ref = hf(pixel_values=x).last_hidden_state[:, 1:].numpy()
  got = np.asarray(compiled(params, images)).reshape(ref.shape)

  flops = {}
  large = DinoV2(variant("L"), query_block=10**6)  # unblocked: XLA counts a loop body once
  for h, w in ((518, 518), (392, 518)):
    shapes = jax.eval_shape(lambda: large.init(jax.random.key(0), jnp.zeros((1, h, w, 3))))
    cost = jax.jit(lambda p, im: large.apply(p, im)[0]).lower(
        shapes, jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    flops[f"{h}x{w}"] = float(cost["flops"])

  print(json.dumps({
      "benchmark": "vit", "date": time.strftime("%Y-%m-%d"),
      "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
      "threads": threads, "model": "ViT-S/14, 518x518, batch 1, float32",
      "jax_ms": jax_ms, "torch_ms": torch_ms, "jax_over_torch": jax_ms / torch_ms,
      "jax_compile_s": compile_s,
      "max_rel_err": float(np.abs(got - ref).max() / np.abs(ref).max()),
      "vit_l14_gflops": {k: v / 1e9 for k, v in flops.items()},
  }, indent=1))


if __name__ == "__main__":
  main()
