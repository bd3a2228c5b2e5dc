"""The small synthetic training set-up shared by the training tests and their subprocesses."""

import os
import sys

import jax
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def small_config(batch_size: int = 2):
  """configs/mix.py:synthetic at one 56 x 70 view and 300 points, and its model config."""
  sys.path.insert(0, os.path.join(ROOT, "configs"))
  import mix
  from drs_vpt_jax.models import drs_vpt
  cfg = mix.get_config("synthetic")
  cfg.data.sources.synthetic.scenes.image_hw = (56, 70)
  cfg.data.pipeline.image_hw = (56, 70)
  cfg.data.pipeline.point_budget = 300
  cfg.data.pipeline.batch_size = batch_size
  return cfg, drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())


def hosts_batch(cfg, model_config, shards) -> dict:
  """The first training batches (NumPy) of the given hosts' data shards out of two,
  concatenated: what a data-parallel step over those hosts sees as its global batch."""
  from drs_vpt_jax import train
  batches = []
  for k in shards:
    data, _ = train.build_pipelines(cfg, model_config, k, 2)
    batches.append(next(iter(data)))
  return jax.tree.map(lambda *x: np.concatenate(x), *batches)


def small_setup(batch_size: int = 2, rules=()):
  """(config, model config, fresh train state, un-jitted train step); the params that the
  sharding rules [(regex, axis)] match keep their own Adam moments (optim.make_optimizer)."""
  from drs_vpt_jax import losses, train
  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.optim import OptimConfig, make_optimizer
  from drs_vpt_jax.utils.config import replace_nested
  cfg, model_config = small_config(batch_size)
  params = drs_vpt.init_params(model_config, jax.random.key(0))["params"]
  tx, schedules = make_optimizer(replace_nested(OptimConfig(), cfg.optim), params,
                                 separate=[regex for regex, _ in rules])
  state = train.make_state(params, tx, jax.random.key(1))
  step = train.make_train_step(drs_vpt.DRSVPT(model_config), tx, schedules["default"],
                               losses.LossConfig())
  return cfg, model_config, state, step


def summary(loss, grad_norm, params) -> dict:
  """What the processes compare: the loss, the gradient norm and per-leaf sums of |param|."""
  leaves = [np.asarray(x.addressable_data(0)) for x in jax.tree.leaves(params)]
  return {"loss": float(loss.addressable_data(0)),
          "grad_norm": float(grad_norm.addressable_data(0)),
          "params": [float(np.abs(x).sum()) for x in leaves]}


def two_process_step(state, step, cfg, model_config) -> dict:
  """The train step on a data=2 mesh of one device in each of two processes, each reading its
  own data shard: {processes, devices} and the summary of the new state."""
  from jax.sharding import NamedSharding, PartitionSpec as P
  from drs_vpt_jax import parallel, train
  batch = hosts_batch(cfg, model_config, [jax.process_index()])
  mesh = parallel.make_mesh(data=2)
  # device_put onto a mesh of both processes checks that the value is the same on each, with
  # one collective per leaf: both must arrive (gloo's connect timeout is fixed).
  parallel.barrier("batch_ready")
  replicated = NamedSharding(mesh, P())
  state, batch = jax.device_put(state, replicated), parallel.global_batch(batch, mesh)
  with jax.set_mesh(mesh):  # traced and compiled as train.py does (all compile, then run)
    new, metrics = train.compile_step(jax.jit(step, out_shardings=(replicated, replicated)),
                                      state, batch, cfg)(state, batch)
  return {"processes": jax.process_count(), "devices": len(mesh.devices.flat)} | summary(
      metrics["loss"], metrics["grad_norm"], new["params"])
