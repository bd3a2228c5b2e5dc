r"""Where a training step's time goes: host data, and the step's parts by ablation.

  python benchmarks/step_parts.py [--config configs/mix.py:synthetic] [--steps 6]
      [--set data.pipeline.batch_size=4 ...]

Host side (per example, median seconds): `render` (the source's item: ray casting, or the scene
cache's read), `example` (perturbation, resize, point budget, Sonata structure) and the
batch's `collate`. Device side (median step seconds after compilation, the same batches for
every variant), each a jitted train step of the config with one thing changed:
  - `step`: the config's step (forward, backward, clip, AdamW);
  - `forward`: its loss only, no gradient;
  - `no_refinement`: the step without the unrolled alignment and L_reproj;
  - `encoder_frozen`: the step with the image encoder's gradient stopped;
  - `half_trunk`: the step with half the trunk's blocks;
and the forward alone of Sonata (`sonata_forward`, one scan at a time as the model runs it).
Differences between them give the table in benchmarks/RESULTS.md. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from train import load_config  # benchmarks/train.py, next to this script


def _host_parts(cfg, model_config, n: int) -> dict[str, float]:
  """Median seconds per example of the source read, the example transform, and the collate."""
  from drs_vpt_jax import train
  from drs_vpt_jax.data import pipeline
  from drs_vpt_jax.data.sources import make_source
  pipe, builder = train.pipeline_and_builder(cfg, model_config)
  (spec,) = cfg.data.sources.values()
  source = make_source(spec)
  to_example = pipeline.ToExample(pipe, builder)
  times = {"render": [], "example": []}
  examples = []
  for i in range(n):
    start = time.perf_counter()
    sample = source[i]
    times["render"].append(time.perf_counter() - start)
    start = time.perf_counter()
    examples.append(to_example.random_map((sample, 0, i, 0), np.random.default_rng(i)))
    times["example"].append(time.perf_counter() - start)
  start = time.perf_counter()
  pipeline.Collate(builder)(examples[:pipe.batch_size])
  collate = (time.perf_counter() - start) / pipe.batch_size
  return {k: float(np.median(v)) for k, v in times.items()} | {"collate": collate}


def _step_variant(cfg, batches, variant: str) -> float:
  """Median seconds of one step variant over `batches` (the first call compiles)."""
  import jax
  from drs_vpt_jax import losses
  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.models.vit import normalize
  from drs_vpt_jax.utils.config import replace_nested
  overrides = cfg.model.overrides.to_dict()
  if variant == "encoder_frozen":
    overrides["encoder_frozen"] = True
  model_config = drs_vpt.preset(cfg.model.preset, overrides)
  if variant == "half_trunk":
    model_config = replace_nested(model_config, {"trunk": {
        "depth": model_config.trunk.depth // 2,
        "taps": tuple(t // 2 for t in model_config.trunk.taps)}})
  model = drs_vpt.DRSVPT(model_config)
  loss_config = replace_nested(losses.LossConfig(), cfg.loss)
  params = drs_vpt.init_params(model_config, jax.random.key(0))["params"]
  apply = lambda p, b, align: model.apply({"params": p}, normalize(b["images"]),
                                          b["intrinsics"], b["scan"], align=align)
  if variant == "forward":
    run = jax.jit(lambda p, b: losses.total_loss(apply(p, b, True), b, loss_config)[0])
    call = lambda b: run(params, b)
  elif variant == "no_refinement":
    def loss_fn(p, b):
      terms = losses.geometry_losses(apply(p, b, False), losses.GroundTruth(b), loss_config)
      return sum(jax.numpy.mean(v) for k, v in terms.items() if k != "scene_scale")
    run = jax.jit(jax.grad(loss_fn))
    call = lambda b: run(params, b)
  else:
    step, first = train_step(cfg, model, params)
    state = [first]

    def call(b):
      state[0], metrics = step(state[0], b)
      return metrics
  jax.block_until_ready(call(batches[0]))
  times = []
  for b in batches[1:]:
    start = time.perf_counter()
    jax.block_until_ready(call(b))
    times.append(time.perf_counter() - start)
  return float(np.median(times))


def train_step(cfg, model, params):
  """(the config's jitted train step (state, batch) -> (state, metrics), its first state)."""
  import jax
  from drs_vpt_jax import losses, train
  from drs_vpt_jax.optim import OptimConfig, make_optimizer
  from drs_vpt_jax.utils.config import replace_nested
  tx, schedules = make_optimizer(replace_nested(OptimConfig(), cfg.optim), params)
  loss_config = replace_nested(losses.LossConfig(), cfg.loss)
  step = jax.jit(train.make_train_step(model, tx, schedules["default"], loss_config,
                                       cfg.train.gt_starts.to_dict()), donate_argnums=0)
  return step, train.make_state(params, tx, jax.random.key(1))


def _sonata_forward(cfg, batches) -> float:
  import jax
  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.models.ptv3 import Sonata
  model_config = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  sonata = Sonata(model_config.sonata)
  one = jax.tree.map(lambda x: x[0], batches[0]["scan"])
  params = jax.jit(sonata.init)(jax.random.key(0), one["feat"], one)
  run = jax.jit(jax.vmap(lambda s: sonata.apply(params, s["feat"], s)[0]))
  jax.block_until_ready(run(batches[0]["scan"]))
  times = []
  for b in batches[1:]:
    start = time.perf_counter()
    jax.block_until_ready(run(b["scan"]))
    times.append(time.perf_counter() - start)
  return float(np.median(times))


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--config", default="configs/mix.py:synthetic")
  parser.add_argument("--steps", type=int, default=6)
  parser.add_argument("--set", nargs="*", default=[], help="config overrides a.b=value")
  parser.add_argument("--variants", nargs="*",
                      default=["step", "forward", "no_refinement", "encoder_frozen",
                               "half_trunk"])
  args = parser.parse_args()

  import jax
  from drs_vpt_jax import parallel, train
  from drs_vpt_jax.models import drs_vpt
  cfg = load_config(args.config, args.set)
  model_config = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  host = _host_parts(cfg, model_config, 2 * cfg.data.pipeline.batch_size)
  print(json.dumps({"host_s_per_example": host}), flush=True)
  mesh = parallel.make_mesh(cfg.mesh.data, cfg.mesh.fsdp)
  data, _ = train.build_pipelines(cfg, model_config)
  it = iter(data)
  batches = [jax.tree.map(jax.numpy.asarray, next(it)) for _ in range(args.steps + 1)]
  del mesh
  result = {"benchmark": "step_parts", "date": time.strftime("%Y-%m-%d"),
            "config": args.config, "overrides": args.set,
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
            "batch_size": cfg.data.pipeline.batch_size, "host_s_per_example": host,
            "step_s": {}}
  for variant in args.variants:
    result["step_s"][variant] = _step_variant(cfg, batches, variant)
    print(json.dumps({variant: result["step_s"][variant]}), flush=True)
  result["step_s"]["sonata_forward"] = _sonata_forward(cfg, batches)
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
