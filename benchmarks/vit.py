r"""DINOv2 forward speed on this machine, JAX vs HF transformers (torch) in one process.

  python benchmarks/vit.py [--reps 5] [--threads 0] [--variants S,L] [--attention auto,blocked]
  XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
    taskset -c 0 python benchmarks/vit.py --threads 1

Per variant (ViT-S/14, ViT-L/14) at 518 x 518, batch 1, float32, random weights converted from
the HF model (so both compute the same function): the median forward ms of torch and of JAX
with each attention implementation (`models/attention.py`: "auto" is the fused CPU kernel, the
XLA query-blocked path is "blocked"), their ratios and largest error, and one layer's attention
alone ([1, 1370, heads, 64]: the kernels against torch's `scaled_dot_product_attention`). Also
the FLOPs of ViT-L/14 at 518 x 518 and 392 x 518 (H x W) from the jitted HLO cost analysis
(XLA's unblocked attention: XLA counts a loop body once and cannot see into a custom call).
Torch and the JAX paths are timed in turn within each repetition (`timing.interleaved_ms`),
so a shared VM's drifting speed affects their ratio little.
`--threads` sets torch's threads; set XLA's with XLA_FLAGS as above. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
from timing import interleaved_ms  # benchmarks/timing.py, next to this script

VARIANTS = {"S": dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6),
            "L": dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16)}


def layer_attention(heads: int, impls: list[str], reps: int) -> dict:
  """ms of one layer's attention at 518 x 518 (1,370 tokens, head width 64), each path."""
  import jax
  import torch

  from drs_vpt_jax.models.attention import dot_product_attention
  rng = np.random.default_rng(0)
  q, k, v = (rng.normal(size=(1, 1370, heads, 64)).astype(np.float32) for _ in range(3))
  fns = {}
  for impl in impls:
    f = jax.jit(lambda q, k, v, impl=impl: dot_product_attention(q, k, v, implementation=impl))
    fns[f"attention_{impl}_ms"] = lambda f=f: f(q, k, v).block_until_ready()
  tq, tk, tv = (torch.from_numpy(x).transpose(1, 2).contiguous() for x in (q, k, v))
  fns["attention_torch_ms"] = lambda: torch.nn.functional.scaled_dot_product_attention(tq, tk, tv)
  return interleaved_ms(fns, reps)


def variant_row(name: str, impls: list[str], reps: int) -> dict:
  import jax
  import jax.numpy as jnp
  import torch
  import transformers

  from drs_vpt_jax.convert import dinov2 as convert_dinov2
  from drs_vpt_jax.models.vit import DinoV2
  hf = transformers.Dinov2Model(transformers.Dinov2Config(
      image_size=518, patch_size=14, layerscale_value=1.0, layer_norm_eps=1e-6,
      **VARIANTS[name])).eval()
  params, report = convert_dinov2.convert({k: v.numpy() for k, v in hf.state_dict().items()})
  x = torch.randn(1, 3, 518, 518)
  images = jnp.asarray(x.permute(0, 2, 3, 1).numpy())
  with torch.no_grad():
    ref = hf(pixel_values=x).last_hidden_state[:, 1:].numpy()
  row, fns = {"model": f"ViT-{name}/14"}, {}
  for impl in impls:
    model = DinoV2(report.config, attention=impl)
    forward = jax.jit(lambda p, im, model=model: model.apply({"params": p}, im)[0])
    start = time.perf_counter()
    compiled = forward.lower(params, images).compile()
    row[f"jax_{impl}_compile_s"] = time.perf_counter() - start
    got = np.asarray(compiled(params, images)).reshape(ref.shape)
    row[f"jax_{impl}_max_rel_err"] = float(np.abs(got - ref).max() / np.abs(ref).max())
    fns[f"jax_{impl}_ms"] = lambda c=compiled: c(params, images).block_until_ready()
  with torch.no_grad():
    row |= interleaved_ms(fns | {"torch_ms": lambda: hf(pixel_values=x)}, reps)
  for impl in impls:
    row[f"jax_{impl}_over_torch"] = row[f"jax_{impl}_ms"] / row["torch_ms"]
  return row | layer_attention(VARIANTS[name]["num_attention_heads"], impls, reps)


def vit_l_flops() -> dict:
  import jax
  import jax.numpy as jnp

  from drs_vpt_jax.models.vit import DinoV2, variant
  flops = {}
  large = DinoV2(variant("L"), attention="xla")
  for h, w in ((518, 518), (392, 518)):
    shapes = jax.eval_shape(lambda: large.init(jax.random.key(0), jnp.zeros((1, h, w, 3))))
    cost = jax.jit(lambda p, im: large.apply(p, im)[0]).lower(
        shapes, jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    flops[f"{h}x{w}"] = float(cost["flops"]) / 1e9
  return flops


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--reps", type=int, default=5)
  parser.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
  parser.add_argument("--variants", default="S,L")
  parser.add_argument("--attention", default="auto,blocked",
                      help="JAX attention implementations (models/attention.py)")
  args = parser.parse_args()
  import torch
  threads = args.threads or os.cpu_count()
  torch.set_num_threads(threads)
  impls = args.attention.split(",")
  print(json.dumps({
      "benchmark": "vit", "date": time.strftime("%Y-%m-%d"),
      "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
      "torch_threads": threads, "xla_flags": os.environ.get("XLA_FLAGS", ""),
      "inputs": "518x518, batch 1, float32",
      "rows": [variant_row(name, impls, args.reps) for name in args.variants.split(",")],
      "vit_l14_gflops": vit_l_flops(),
  }, indent=1))


if __name__ == "__main__":
  main()
