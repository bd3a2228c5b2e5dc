r"""Train DRS-VPT.

  python -m drs_vpt_jax.train --config configs/mix.py:synthetic --workdir out/train_synthetic \
      [--config.train.steps=2000 --config.optim.lr=5e-4]

One process per host (`parallel.initialize()` joins them on multi-host runs). Per step: a
host-local batch from the Grain pipeline becomes a global batch sharded over ("data", "fsdp");
params are sharded by the config's regex rules (FSDP); the jitted step computes the paper's
loss through the unrolled alignment, clips, applies AdamW by parameter group, and skips the
update when the loss or the gradient is not finite (stopping after `nan_limit` in a row).
Every `log_every` steps: each loss term, grad norm, learning rate, steps/s, examples/s, FLOP/s
(and MFU if the config gives the chip's peak) go to workdir/metrics.jsonl, TensorBoard event
files and a progress line. Every `eval.every` steps and at the end: registration errors on the
held-out sources, of the raw scan-pose head and after each pyramid level. Checkpoints (state +
data iterator + config) every `checkpoint_every` steps; a restarted run resumes by itself.
`train.time_limit_s` ends a run after that much training time as if at its last step. With
`train.head_refit.examples`, the end-to-end steps are followed by a refit of the scan-pose head
alone on the trained trunk's outputs (head_refit.py), evaluated and saved as the run's last
step (train.steps + head_refit.steps).
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import sys
import time
from typing import Any

from absl import flags
import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec as P
from ml_collections import config_flags
import numpy as np
import optax

from drs_vpt_jax import geometry as geo
from drs_vpt_jax import head_refit, losses, parallel, plots, viz
from drs_vpt_jax.checkpoint import Checkpointer
from drs_vpt_jax.data import pipeline
from drs_vpt_jax.data.sources import make_source
from drs_vpt_jax.models import drs_vpt
from drs_vpt_jax.models.ptv3_host.prepare import ScanBuilder, worst_case_caps
from drs_vpt_jax.models.vit import normalize
from drs_vpt_jax.optim import OptimConfig, PackedTransformation, global_norm, make_optimizer
from drs_vpt_jax.utils import cli
from drs_vpt_jax.utils.config import replace_nested
from drs_vpt_jax.utils.progress import Progress

log = logging.getLogger("drs_vpt_jax.train")


def pipeline_and_builder(cfg, model_config: drs_vpt.DRSVPTConfig
                         ) -> tuple[pipeline.PipelineConfig, ScanBuilder]:
  """The config's pipeline settings and the model's scan preparation at fixed Sonata caps
  (`worst_case_caps(point_budget)`: every batch has one shape, the step compiles once)."""
  pipe = replace_nested(pipeline.PipelineConfig(batch_size=1), cfg.data.pipeline)
  return pipe, ScanBuilder(model_config.num_point_tokens, model_config.token_order,
                           cfg.data.grid_size,
                           caps=worst_case_caps(pipe.point_budget, stage_ratios=pipe.stage_ratios))


def build_pipelines(cfg, model_config: drs_vpt.DRSVPTConfig, shard_index: int | None = None,
                    shard_count: int | None = None):
  """(train IterDataset, [(name, eval IterDataset)]) for a host's shard (default this
  process's); every batch has the same shapes (fixed Sonata caps from the point budget), so
  the step compiles once."""
  pipe, builder = pipeline_and_builder(cfg, model_config)
  shard = dict(shard_index=jax.process_index() if shard_index is None else shard_index,
               shard_count=jax.process_count() if shard_count is None else shard_count)
  pipe = replace_nested(pipe, {"seed": cfg.seed})
  sources = {name: make_source(spec) for name, spec in cfg.data.sources.items()}
  train = pipeline.build_pipeline(sources, dict(cfg.data.weights), pipe, builder, **shard)
  eval_pipe = replace_nested(pipe, {"batch_size": cfg.eval.batch_size, "random_crop": False,
                                    "epochs": None, "num_workers": 0, "seed": cfg.seed + 1})
  evals = [(name, pipeline.build_pipeline({name: make_source(spec)}, None, eval_pipe, builder,
                                          **shard))
           for name, spec in cfg.eval.sources.items() if cfg.eval.batches > 0]
  return train, evals


def init_params(cfg, model_config, rng) -> dict:
  """Fresh params, overlaid with the converted checkpoints the config names (reported)."""
  from drs_vpt_jax.convert import combine  # noqa: PLC0415
  from drs_vpt_jax.convert.io import load_params  # noqa: PLC0415
  params = drs_vpt.init_params(model_config, rng)["params"]
  sources = {k: load_params(v)[0] for k, v in cfg.init.items() if v}
  if sources:
    params, provenance = combine.combine(jax.tree.map(np.asarray, params), **sources)
    print(f"initialised from {combine.summarize(params, provenance)}", flush=True)
  return params


def _directions(key: jax.Array, n: int, dtype) -> jax.Array:
  """n uniform unit vectors [n, 3]."""
  v = jax.random.normal(key, (n, 3), dtype)
  return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def ground_truth_starts(key: jax.Array, T_gt: jax.Array, fraction: float, max_rot_deg: float,
                        max_trans_m: float, near_fraction: float | jax.Array = 0.0,
                        near_rot_deg: float = 2.0, near_trans_m: float = 0.1
                        ) -> tuple[jax.Array, jax.Array]:
  """Refinement starts near the truth (PixLoc's training starts) for a `fraction` of the batch.

  T_gt [B, 4, 4] moved on the left (camera frame) by a rotation about a uniform axis by
  U(0, max_rot_deg) and a translation in a uniform direction of length U(0, max_trans_m); a
  `near_fraction` of them by U(0, near_rot_deg) and U(0, near_trans_m) instead (the wide range
  trains the basin, the near one the precision at the truth).
  Returns T_start [B, 4, 4] and use_start [B] bool (Bernoulli(fraction)).
  """
  k_use, k_near, k_axis, k_angle, k_dir, k_len = jax.random.split(key, 6)
  b, dtype = T_gt.shape[0], T_gt.dtype
  near = jax.random.bernoulli(k_near, near_fraction, (b, 1))
  max_angle = jnp.deg2rad(jnp.where(near, near_rot_deg, max_rot_deg))
  angle = max_angle * jax.random.uniform(k_angle, (b, 1), dtype)
  length = jnp.where(near, near_trans_m, max_trans_m) * jax.random.uniform(k_len, (b, 1), dtype)
  delta = geo.make_pose(geo.so3_exp(_directions(k_axis, b, dtype) * angle),
                        _directions(k_dir, b, dtype) * length)
  return geo.matmul(delta, T_gt), jax.random.bernoulli(k_use, fraction, (b,))


def refinement_starts(key: jax.Array, T_gt: jax.Array, step: jax.Array,
                      gt_starts: dict | None) -> dict[str, jax.Array]:
  """The model's `T_start` / `use_start` keywords for a batch at `step`: `gt_starts` holds
  `ground_truth_starts`' keywords and `near_from_step` (from that step on, every start in the
  near range: precision at the truth after the basin is learnt); {} when its fraction is 0."""
  kwargs = dict(gt_starts or {})
  near_from = kwargs.pop("near_from_step", None)
  if kwargs.get("fraction", 0) <= 0:
    return {}
  if near_from is not None:
    kwargs["near_fraction"] = jnp.where(step >= near_from, 1.0, kwargs.get("near_fraction", 0.0))
  T_start, use = ground_truth_starts(key, T_gt, **kwargs)
  return {"T_start": T_start, "use_start": use}


def make_train_step(model, tx: PackedTransformation, schedule, loss_config, gt_starts=None):
  """The jitted step's body (tx from `optim.make_optimizer`); gt_starts (`config.train.
  gt_starts`, see `refinement_starts`) starts that fraction of the refinements near the ground
  truth instead of at the head's pose."""
  def step(state, batch):
    rng, dropout = jax.random.split(jax.random.wrap_key_data(state["rng"]))
    starts = refinement_starts(jax.random.fold_in(dropout, 1), batch["T_cam0_scan"],
                               state["step"], gt_starts)

    def loss_fn(params):
      out = model.apply({"params": params}, normalize(batch["images"]), batch["intrinsics"],
                        batch["scan"], deterministic=False, rngs={"dropout": dropout}, **starts)
      return losses.total_loss(out, batch, loss_config)

    (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
    grad_norm = global_norm(tx, grads)
    ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm)  # the NaN guard: skip, keep the state
    with jax.named_scope("optimizer"):
      updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
    keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, old)
    new = {"step": state["step"] + 1,
           "params": keep(optax.apply_updates(state["params"], updates), state["params"]),
           "opt_state": keep(opt_state, state["opt_state"]), "rng": jax.random.key_data(rng)}
    return new, terms | {"loss": loss, "grad_norm": grad_norm, "update_ok": ok,
                         "lr": schedule(state["step"])}
  return step


def registration_errors(out, batch: dict) -> dict[str, jax.Array]:
  """Per element [B], for the raw head, each level and the prior (the unperturbed extrinsic,
  if the batch has it: what a model that learnt nothing would answer): rotation (degrees,
  geodesic), translation (m) and the reprojection error (px, the median over the voxels seen in
  view 0 under the ground truth: what the refinement is trained to reduce; a voxel that leaves
  the image or goes behind the camera counts as the image diagonal)."""
  T_gt, K, image_hw = batch["T_cam0_scan"], batch["intrinsics"][:, 0], batch["images"].shape[2:4]
  points, valid = batch["scan"]["coord_0"], batch["scan"]["valid_0"]
  uv_gt, seen = geo.project(geo.transform(T_gt, points), K, image_hw)
  seen = seen & valid
  poses = registration_poses(out, batch)
  del poses["truth"]
  errors = {}
  for name, T in poses.items():
    rot, trans = geo.pose_error(T, T_gt)
    uv, inside = geo.project(geo.transform(T, points), K, image_hw)
    diagonal = float(np.hypot(*image_hw))
    px = jnp.where(inside, jnp.minimum(jnp.linalg.norm(uv - uv_gt, axis=-1), diagonal), diagonal)
    px = jnp.where(seen, px, jnp.nan)
    errors[f"{name}/rot_deg"], errors[f"{name}/trans_m"] = jnp.rad2deg(rot), trans
    errors[f"{name}/reproj_px"] = jnp.nanmedian(px, axis=-1)
  return errors


def registration_poses(out, batch: dict) -> dict[str, jax.Array]:
  """T_cam0_scan [B, 4, 4] by name: the truth, the prior (if the batch has it), the raw head
  and each level."""
  poses = {"truth": batch["T_cam0_scan"]}
  if "T_cam0_scan_prior" in batch:
    poses["prior"] = batch["T_cam0_scan_prior"]
  return poses | {"head": out.T_init} | {
      f"level_{i}": T for i, T in enumerate(out.alignment.T_levels)}


def write_pictures(workdir: str, poses_fn, params, batches: list[dict], scenes: int = 4
                   ) -> list[str]:
  """curves.png (the run's metrics.jsonl) and, given held-out batches, registrations.png: the
  scan on view 0 of the first `scenes` of them at each pose of `poses_fn` (registration_poses),
  titled with its error. Returns the paths written."""
  paths = [plots.training_curves(os.path.join(workdir, "metrics.jsonl"),
                                 os.path.join(workdir, "curves.png"))]
  rows = []
  for batch in batches:
    if len(rows) >= scenes:
      break
    poses = jax.tree.map(np.asarray, poses_fn(params, jax.tree.map(jnp.asarray, batch)))
    rank = {"truth": 0, "prior": 1, "head": 2}  # jit returns dicts sorted by key
    poses = {k: poses[k] for k in sorted(poses, key=lambda k: (rank.get(k, 3), k))}
    for b in range(len(poses["truth"])):
      if len(rows) < scenes:
        rot, trans = (np.asarray(e) for e in geo.pose_error(
            jnp.stack([T[b] for T in poses.values()]), jnp.asarray(poses["truth"][b])))
        titles = {f"{name} {np.rad2deg(r):.1f} deg {t:.2f} m": T[b]
                  for (name, T), r, t in zip(poses.items(), rot, trans)}
        scan = batch["scan"]
        rows.append(viz.registration_row(batch["images"][b, 0],
                                         scan["coord_0"][b][scan["valid_0"][b]],
                                         batch["intrinsics"][b, 0], titles))
  if rows:
    paths.append(viz.save_png(os.path.join(workdir, "registrations.png"), viz.stack(rows)))
  return paths


def evaluate(eval_fn, params, evals) -> dict[str, float]:
  """Median, 90th percentile and worst errors per held-out source and pose (prior, raw head,
  each level); evals: (name, batches); eval_fn: (params, batch) -> (registration_errors,
  registration_poses)."""
  results = {}
  for name, batches in evals:
    collected: dict[str, list] = {}
    for batch in batches:
      for k, v in eval_fn(params, jax.tree.map(jnp.asarray, batch))[0].items():
        collected.setdefault(k, []).append(np.asarray(v))
    for k, v in collected.items():  # NaN: an element with no voxel in view (reproj_px)
      v = np.concatenate(v)
      results[f"eval/{name}/{k}_median"] = float(np.nanmedian(v))
      results[f"eval/{name}/{k}_p90"] = float(np.nanpercentile(v, 90))
      results[f"eval/{name}/{k}_max"] = float(np.nanmax(v))
  return results


def _summary_writer_class():
  """tensorboardX's SummaryWriter, imported without torch where nothing imported it yet:
  tensorboardX imports an installed torch only to accept torch tensors (2 s of a run's start
  with the torch extra, benchmarks/RESULTS.md "Test suite, sessions 29-30"), and the writer here
  is given floats."""
  hide = "torch" not in sys.modules
  if hide:
    sys.modules["torch"] = None  # `import torch` raises ImportError, which tensorboardX allows
  try:
    from tensorboardX import SummaryWriter  # noqa: PLC0415
  finally:
    if hide:
      del sys.modules["torch"]
  return SummaryWriter


class MetricWriter:
  """metrics.jsonl (one JSON object per logged step) and TensorBoard event files."""

  def __init__(self, workdir: str):
    self.jsonl = open(os.path.join(workdir, "metrics.jsonl"), "a")
    try:
      summary_writer = _summary_writer_class()
      self.tb = summary_writer(os.path.join(workdir, "tb")) if jax.process_index() == 0 else None
    except ImportError:
      self.tb = None
      log.warning("tensorboardX is not installed: metrics go to metrics.jsonl only")

  def write(self, step: int, metrics: dict[str, float]) -> None:
    if jax.process_index() != 0:
      return
    self.jsonl.write(json.dumps({"step": step} | metrics) + "\n")
    self.jsonl.flush()
    for k, v in metrics.items():
      if self.tb is not None:
        self.tb.add_scalar(k, v, step)

  def close(self) -> None:
    self.jsonl.close()
    if self.tb is not None:
      self.tb.close()


def step_flops(model_config, state, batch, loss_config) -> float:
  """FLOPs of forward + backward, from XLA's cost analysis of the loop-free program."""
  model = drs_vpt.DRSVPT(drs_vpt.for_cost_analysis(model_config))

  def loss_fn(params, batch):  # the batch is an argument: a global array cannot be closed over
    out = model.apply({"params": params}, normalize(batch["images"]), batch["intrinsics"],
                      batch["scan"])
    return losses.total_loss(out, batch, loss_config)[0]

  cost = jax.jit(jax.grad(loss_fn)).lower(state["params"], batch).cost_analysis()
  return float((cost[0] if isinstance(cost, list) else cost)["flops"])


def throughput(steps_per_s: float, cfg, flops: float) -> dict[str, float]:
  """steps/s, examples/s and, with FLOPs counted, FLOP/s (and the MFU if the config gives the
  chip's peak)."""
  rates = {"steps_per_s": steps_per_s,
           "examples_per_s": steps_per_s * cfg.data.pipeline.batch_size * jax.process_count()}
  if flops:
    rates["flops_per_s"] = steps_per_s * flops
  if flops and cfg.train.peak_flops_per_device:
    rates["mfu"] = rates["flops_per_s"] / (cfg.train.peak_flops_per_device * jax.device_count())
  return rates


def compile_step(step_fn, state: dict, batch: dict, cfg):
  """The jitted train step compiled before its first call, saying what and how long.

  Every process waits for the others' compiles before the first call: CPU collectives (gloo)
  give up connecting after a fixed timeout that a slower host's compile can exceed."""
  b, v, h, w = batch["images"].shape[:4]
  cache = jax.config.jax_compilation_cache_dir
  print(f"compiling the train step: {cfg.model.preset} preset, batch {b} x {v} view(s) of "
        f"{h} x {w}, {cfg.data.pipeline.point_budget} scan points, on {jax.device_count()} "
        f"{jax.devices()[0].platform} device(s). Seconds if the compile cache ({cache}) holds "
        "it; else minutes (tiny preset on 2 CPU cores: about 1 min)", flush=True)
  start = time.perf_counter()
  compiled = step_fn.lower(state, batch).compile()
  print(f"compiled in {time.perf_counter() - start:.0f} s", flush=True)
  parallel.barrier("train_step_compiled")
  return compiled


def make_state(params: Any, tx: optax.GradientTransformation, rng: jax.Array) -> dict:
  """The train state: step, params, optimizer state and the step's RNG key data.

  The optimizer state is built by one jitted program: eagerly, each of its zero moments is a
  program of its own (hundreds of compiles, about 10 s of a tiny run's start on a CPU)."""
  return {"step": jnp.zeros((), jnp.int32), "params": params,
          "opt_state": jax.jit(tx.init)(params), "rng": jax.random.key_data(rng)}


def state_shardings(state: dict, tx: PackedTransformation, mesh,
                    rules) -> dict:
  """NamedShardings of the train state: params by the FSDP rules, each Adam moment as its
  param (optax.tree_map_params; a packed vector of small params replicated, `optim.Packing`),
  counters and the RNG replicated."""
  replicated = NamedSharding(mesh, P())
  params = parallel.param_sharding(state["params"], mesh, rules)
  masked = lambda x: isinstance(x, optax.MaskedNode)  # a leaf outside its parameter group
  opt_state = optax.tree_map_params(tx.inner, lambda x, s: x if masked(x) else s,
                                    state["opt_state"], tx.packing.pack(params, lambda _: replicated),
                                    transform_non_params=lambda _: replicated, is_leaf=masked)
  return {"step": replicated, "params": params, "opt_state": opt_state, "rng": replicated}


def build_training(cfg, model_config: drs_vpt.DRSVPTConfig, mesh, params: Any):
  """(state, shardings, jitted step) for `params` (arrays, or ShapeDtypeStructs for
  ahead-of-time compilation): the optimizer by parameter group, the state's shardings and the
  step with the state donated. Trace it under `jax.set_mesh(mesh)` (attention kernels that XLA
  cannot partition run in shard_map over the mesh)."""
  model = drs_vpt.DRSVPT(model_config)
  loss_config = replace_nested(losses.LossConfig(), cfg.loss)
  tx, schedules = make_optimizer(replace_nested(OptimConfig(), cfg.optim), params,
                                 separate=[regex for regex, _ in cfg.mesh.rules])
  rng = jax.random.fold_in(jax.random.key(cfg.seed), 1)
  state = jax.eval_shape(lambda p: make_state(p, tx, rng), params) if isinstance(
      jax.tree.leaves(params)[0], jax.ShapeDtypeStruct) else make_state(params, tx, rng)
  shardings = state_shardings(state, tx, mesh, cfg.mesh.rules)
  step = jax.jit(make_train_step(model, tx, schedules["default"], loss_config,
                                 cfg.train.gt_starts.to_dict()),
                 out_shardings=(shardings, None), donate_argnums=0)
  return state, shardings, step


def resumed_or_fresh(cfg, model_config: drs_vpt.DRSVPTConfig, mesh, ckpt: Checkpointer,
                     data_iter) -> tuple[dict, dict, Any]:
  """(state, shardings, jitted step) of `build_training`: the newest readable checkpoint's
  state (the data iterator restored in place), else fresh params (`init_params`). A resume
  builds from the params' shapes alone (`drs_vpt.abstract_params`): the init program's load
  and run are seconds of every restart (benchmarks/RESULTS.md, "Test suite, sessions 29-30")."""
  if ckpt.steps():
    state, shardings, step_fn = build_training(cfg, model_config, mesh,
                                               drs_vpt.abstract_params(model_config))
    abstract = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
                            state, shardings)
    restored = ckpt.restore_latest(abstract, data_iter)
    if restored is not None:
      start, state, _ = restored
      log.info("resumed from step %d in %s", start, ckpt.directory)
      print(f"resumed from step {start}", flush=True)
      return state, shardings, step_fn
    print(f"no readable checkpoint in {ckpt.directory}: starting afresh", flush=True)
  params = init_params(cfg, model_config, jax.random.key(cfg.seed))
  return build_training(cfg, model_config, mesh, params)


def train(cfg, workdir: str) -> dict[str, float]:
  """Run (or resume) the training of `cfg` in `workdir`; returns the final evaluation."""
  mesh = parallel.make_mesh(cfg.mesh.data, cfg.mesh.fsdp)
  with jax.set_mesh(mesh):
    return _train(cfg, workdir, mesh)


def _train(cfg, workdir: str, mesh) -> dict[str, float]:
  local = cfg.data.pipeline.batch_size
  if local % jax.local_device_count():
    raise ValueError(f"data.pipeline.batch_size={local} (per host) must be a multiple of this "
                     f"host's {jax.local_device_count()} devices: the batch is sharded over all "
                     f"of them (e.g. --config=configs/mix.py:full_v5e on TPU v5e)")
  os.makedirs(workdir, exist_ok=True)
  model_config = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  model = drs_vpt.DRSVPT(model_config)
  loss_config = replace_nested(losses.LossConfig(), cfg.loss)
  train_data, evals = build_pipelines(cfg, model_config)
  # Every evaluation sees the same held-out batches: render and build them once.
  evals = [(name, list(itertools.islice(iter(dataset), cfg.eval.batches)))
           for name, dataset in evals]
  data_iter = iter(train_data)

  ckpt = Checkpointer(workdir, cfg.train.keep, cfg.train.keep_best,
                      best_metric="eval_loss_proxy")
  state, shardings, step_fn = resumed_or_fresh(cfg, model_config, mesh, ckpt, data_iter)
  parallel.barrier("train_start")  # every process restored and built its data
  state = jax.device_put(state, shardings)
  apply = lambda p, b: model.apply({"params": p}, normalize(b["images"]), b["intrinsics"],
                                   b["scan"])

  def evaluation(params, batch):  # one program for the evaluations and the pictures
    out = apply(params, batch)
    return registration_errors(out, batch), registration_poses(out, batch)

  eval_fn = jax.jit(evaluation)
  writer = MetricWriter(workdir)
  untrained_path = os.path.join(workdir, "eval_untrained.json")
  if evals and not os.path.isfile(untrained_path) and jax.process_index() == 0:
    print(f"evaluating the untrained model on {sum(len(b) for _, b in evals)} held-out batches "
          "(the first one compiles the evaluation program)", flush=True)
    untrained = evaluate(eval_fn, state["params"], evals)
    print(f"held-out registration, untrained:\n{report(as_untrained(untrained))}", flush=True)
    writer.write(0, untrained)
    with open(untrained_path, "w") as f:  # the baseline a trained model must beat
      json.dump(untrained, f, indent=1)
  config_json = json.loads(cfg.to_json())
  flops, bad_in_a_row, last_eval = None, 0, {}
  progress = Progress(int(state["step"]), cfg.train.steps)
  limit, last = cfg.train.get("time_limit_s"), cfg.train.steps
  limit = float("inf") if limit is None else limit  # 0: one step
  for step in range(int(state["step"]), cfg.train.steps):
    batch = parallel.global_batch(next(data_iter), mesh)
    if flops is None:
      step_fn = compile_step(step_fn, state, batch, cfg)
      flops = step_flops(model_config, state, batch, loss_config) if (
          cfg.train.count_flops) else 0.0
      progress.restart()
      started = time.perf_counter()
    state, metrics = step_fn(state, batch)
    bad_in_a_row = 0 if bool(metrics["update_ok"]) else bad_in_a_row + 1
    if bad_in_a_row >= cfg.train.nan_limit:
      raise FloatingPointError(f"{bad_in_a_row} non-finite steps in a row at step {step + 1}")
    done = step + 1
    if time.perf_counter() - started > limit:  # this step is the last: evaluate and save it
      print(f"train.time_limit_s={limit:g} reached at step {done}: stopping", flush=True)
      last = done
    if done % cfg.train.log_every == 0 or done == last:
      rate = progress.rate(done)
      scalars = {k: float(v) for k, v in metrics.items()} | throughput(rate, cfg, flops)
      writer.write(done, scalars)
      print(progress.line(done, f"loss {scalars['loss']:.4f}  reproj {scalars['reproj']:.3f}  "
                          f"rot {scalars['rot']:.3f}  grad {scalars['grad_norm']:.2f}  "
                          f"lr {scalars['lr']:.2e}", rate), flush=True)
    if evals and (done % cfg.eval.every == 0 or done == last):
      last_eval = evaluate(eval_fn, state["params"], evals)
      writer.write(done, last_eval)
      print(f"held-out registration at step {done}:\n{report(last_eval)}", flush=True)
    if done % cfg.train.checkpoint_every == 0 or done == last:
      ckpt.save(done, state, data_iter, config_json,
                metrics={"eval_loss_proxy": _loss_proxy(last_eval)})
    if done == last:
      break
  refit = replace_nested(head_refit.HeadRefitConfig(), cfg.train.head_refit)
  if refit.examples and int(state["step"]) == cfg.train.steps:
    state, last_eval = refit_stage(model, state, shardings, data_iter, mesh, refit, loss_config,
                                   lambda p: evaluate(eval_fn, p, evals) if evals else {})
    writer.write(int(state["step"]), last_eval | {"head_refit_steps": float(refit.steps)})
    ckpt.save(int(state["step"]), state, data_iter, config_json,
              metrics={"eval_loss_proxy": _loss_proxy(last_eval)})
  elif refit.examples and int(state["step"]) < cfg.train.steps:
    print(f"head refit skipped: it runs after the {cfg.train.steps} end-to-end steps",
          flush=True)
  if evals and not last_eval:  # resumed at the last step: evaluate what was restored
    last_eval = evaluate(eval_fn, state["params"], evals)
  ckpt.close()
  writer.close()
  if jax.process_index() == 0:
    poses_fn = lambda p, b: eval_fn(p, b)[1]
    for path in write_pictures(workdir, poses_fn, state["params"], evals[0][1] if evals else []):
      print(f"wrote {path}", flush=True)
  untrained = json.load(open(untrained_path)) if os.path.isfile(untrained_path) else {}
  return as_untrained(untrained) | last_eval


def _loss_proxy(results: dict[str, float]) -> float:
  """What keeps a checkpoint among the best: the held-out median translation errors' mean."""
  return float(np.mean([v for k, v in results.items() if k.endswith("trans_m_median")] or [0.0]))


def refit_stage(model, state: dict, shardings: dict, data_iter, mesh,
                config: head_refit.HeadRefitConfig, loss_config, evaluate_fn):
  """After the end-to-end steps: `head_refit.refit` on fresh training batches; the step
  counter moves on by the refit's steps. Returns (state, its evaluation)."""
  print(f"refitting the scan-pose head on the trunk's outputs for {config.examples} training "
        f"examples ({config.steps} steps of {config.batch}; head_refit.py)", flush=True)
  batches = (parallel.global_batch(next(data_iter), mesh) for _ in itertools.count())
  params, stats = head_refit.refit(model, state["params"], batches, config, loss_config)
  state = jax.device_put(state | {"params": params, "step": state["step"] + config.steps},
                         shardings)
  print(f"head refit: loss {stats['loss_first']:.4f} -> {stats['loss_last']:.4f} (cached in "
        f"{stats['cache_s']:.0f} s, fitted in {stats['fit_s']:.0f} s)", flush=True)
  return state, evaluate_fn(state["params"])


def as_untrained(results: dict[str, float]) -> dict[str, float]:
  """`evaluate`'s results keyed as the untrained model's (eval/untrained:<source>/...)."""
  return {k.replace("eval/", "eval/untrained:", 1): v for k, v in results.items()}


def report(results: dict[str, float]) -> str:
  """The held-out errors as a small table: one row per model (untrained / trained), source and
  pose (the raw scan-pose head, then after each pyramid level): median / p90 / worst."""
  rows = {}
  for k, v in results.items():
    _, source, pose_metric = k.split("/", 2)
    model, source = source.split(":") if ":" in source else ("trained", source)
    pose, metric = pose_metric.split("/")
    rows.setdefault((model, source, pose), {})[metric] = v
  cell = lambda m, metric, fmt: " / ".join(
      format(m.get(f"{metric}_{s}", float("nan")), fmt) for s in ("median", "p90", "max"))
  lines = [f"{'held-out registration error':35s} {'rot [deg]':>22s} {'trans [m]':>22s}"
           f" {'reproj [px]':>22s}   (median / p90 / worst)"]
  for (model, source, pose), m in sorted(rows.items(), key=lambda r: (r[0][0] != "untrained",
                                                                       r[0][1], r[0][2])):
    lines.append(f"  {model:>9s} {source:>10s} {pose:>10s}  {cell(m, 'rot_deg', '6.2f'):>22s} "
                 f"{cell(m, 'trans_m', '6.3f'):>22s} {cell(m, 'reproj_px', '6.1f'):>22s}")
  return "\n".join(lines)


def main(argv):
  del argv
  cli.quiet_logs()
  if not jax.config.jax_compilation_cache_dir:  # a rerun or a resumed run starts in seconds
    jax.config.update("jax_compilation_cache_dir", DEFAULT_CACHE)
  parallel.initialize()
  results = train(flags.FLAGS.config, flags.FLAGS.workdir)
  if results and jax.process_index() == 0:
    print(report(results), flush=True)


DEFAULT_CACHE = os.path.expanduser("~/.cache/drs_vpt_jax/xla")
FLAGS_HELP = """\
  --config FILE[:VARIANT]  the config file (default configs/mix.py:synthetic)
  --workdir DIR            checkpoints, metrics.jsonl, TensorBoard files, curves.png (default out/train)"""

if __name__ == "__main__":  # flags are defined here so that importing train defines none
  config_flags.DEFINE_config_file("config", "configs/mix.py:synthetic", "Training config.")
  flags.DEFINE_string("workdir", "out/train", "Checkpoints, metrics and logs.")
  cli.run(main, __doc__, "configs/mix.py:synthetic", FLAGS_HELP,
          "python -m drs_vpt_jax.train --config configs/mix.py:synthetic --workdir out/x "
          "--config.train.steps=3000 --config.optim.lr=5e-4")
