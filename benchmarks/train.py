r"""Train-step speed of a training config on this machine, and the FLOPs of a step.

  python benchmarks/train.py [--config configs/mix.py:synthetic] [--steps 10] [--full-flops]
      [--set train.x=y ...]

Builds the config's model, optimizer and data pipeline exactly as train.py does, then reports:
compile seconds of the train step, median step seconds after compilation (data loading
excluded: the batches are fetched first), examples/s, the host's peak resident memory, the
step's FLOPs (forward + backward, loop-free cost analysis) and, with --full-flops, the FLOPs of a
`full` step at 4 views 392 x 518 + 48k voxels (lowered only, never run). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time

import numpy as np


def load_config(spec: str, overrides: list[str]):
  """The config of `FILE[:VARIANT]` with `a.b=value` overrides (typed as the field)."""
  import importlib.util
  path, _, variant = spec.partition(":")
  module_spec = importlib.util.spec_from_file_location("config", path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  cfg = module.get_config(variant) if variant else module.get_config()
  for item in overrides:
    key, value = item.split("=", 1)
    node = cfg
    *parents, leaf = key.split(".")
    for p in parents:
      node = node[p]
    node[leaf] = type(node[leaf])(value) if node[leaf] is not None else value
  return cfg


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--config", default="configs/mix.py:synthetic")
  parser.add_argument("--steps", type=int, default=10)
  parser.add_argument("--full-flops", action="store_true")
  parser.add_argument("--set", nargs="*", default=[], help="config overrides a.b=value")
  args = parser.parse_args()

  import jax

  from drs_vpt_jax import losses, parallel, train
  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.optim import OptimConfig, make_optimizer
  from drs_vpt_jax.utils.config import replace_nested

  cfg = load_config(args.config, args.set)
  model_config = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  model = drs_vpt.DRSVPT(model_config)
  mesh = parallel.make_mesh(cfg.mesh.data, cfg.mesh.fsdp)
  loss_config = replace_nested(losses.LossConfig(), cfg.loss)
  data, _ = train.build_pipelines(cfg, model_config)
  it = iter(data)
  batches = [parallel.global_batch(next(it), mesh) for _ in range(args.steps + 1)]
  params = drs_vpt.init_params(model_config, jax.random.key(0))["params"]
  tx, schedules = make_optimizer(replace_nested(OptimConfig(), cfg.optim), params)
  state = train.make_state(params, tx, jax.random.key(1))
  step = jax.jit(train.make_train_step(model, tx, schedules["default"], loss_config),
                 donate_argnums=0)
  start = time.perf_counter()
  state, _ = step(state, batches[0])
  jax.block_until_ready(state)
  compile_s = time.perf_counter() - start
  times = []
  for b in batches[1:]:
    start = time.perf_counter()
    state, metrics = step(state, b)
    jax.block_until_ready(metrics)
    times.append(time.perf_counter() - start)
  step_s = float(np.median(times))
  flops = train.step_flops(model_config, state, batches[0], loss_config)
  result = {"benchmark": "train", "date": time.strftime("%Y-%m-%d"), "config": args.config,
            "overrides": args.set,
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
            "batch_size": cfg.data.pipeline.batch_size, "compile_s": compile_s,
            "step_s_median": step_s, "examples_per_s": cfg.data.pipeline.batch_size / step_s,
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
            "gflops_per_step": flops / 1e9, "gflops_per_s": flops / step_s / 1e9}
  if args.full_flops:
    result["full_gflops_per_step"] = _full_flops() / 1e9
  print(json.dumps(result, indent=1))


def _full_flops() -> float:
  """Forward + backward FLOPs of `full` at 4 views 392x518 + the 48k-voxel room, lowered only
  (train.step_flops: the paper's loss, the loop-free program)."""
  import jax
  import jax.numpy as jnp

  from drs_vpt_jax import losses, train
  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.models.ptv3_host.prepare import prepare_batch
  from ptv3 import room  # benchmarks/ptv3.py
  config = drs_vpt.preset("full")
  points, grid = room(50_000)
  scan = jax.tree.map(jnp.asarray, prepare_batch(
      [points], num_tokens=config.num_point_tokens, grid_size=grid,
      normals=np.tile([0.0, 0.0, 1.0], (len(points), 1))))
  batch = {"images": jax.ShapeDtypeStruct((1, 4, 392, 518, 3), jnp.uint8),
           "intrinsics": jnp.broadcast_to(jnp.asarray([[300.0, 0, 259], [0, 300.0, 196],
                                                       [0, 0, 1]]), (1, 4, 3, 3)),
           "depth": jnp.ones((1, 4, 392, 518)), "has_depth": jnp.ones(1, bool),
           "T_cam0_cami": jnp.broadcast_to(jnp.eye(4), (1, 4, 4, 4)),
           "T_cam0_scan": jnp.eye(4)[None], "is_metric": jnp.ones(1, bool), "scan": scan}
  params = drs_vpt.abstract_params(config)
  return train.step_flops(config, {"params": params}, batch, losses.LossConfig())


if __name__ == "__main__":
  main()
