"""The scan-pose head refitted on the trained trunk's outputs (a stage after training).

Trained end to end, the scan-pose head of the synthetic runs stays far above what the trunk's
outputs allow: on `make train-long`'s trunk the run's own head, one batch of 2 per step, is at
0.91x / 0.65x the prior (held-out medians), and the same head refitted here at 0.58x / 0.51x
(0.52x / 0.47x on 256 held-out scenes, 0.48x / 0.43x on 512 unseen training-split ones;
benchmarks/RESULTS.md, "Head refit" and "Issue 36, session 27"). It caches, for
`examples` fresh training examples, the trunk's point outputs (what `scan_pose_head` reads) with
the pose's ground truth and both scene scales of the loss (z of the truth, z~ of the
predictions), then trains only `scan_pose_head`, from its trained weights, with the model's
own L_rot + L_translation (`losses.pose_terms`) for `steps` AdamW steps of `batch` cached
examples. Everything else, the refinement included, is unchanged; the refinement then starts
from the refitted head's pose. Not in the paper (which trains everything jointly, on
pretrained features and far more data).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Iterator

import jax
import jax.numpy as jnp
from jax.experimental import multihost_utils
import numpy as np
import optax

from drs_vpt_jax import losses
from drs_vpt_jax.models import drs_vpt
from drs_vpt_jax.models.heads.pose import PoseHead
from drs_vpt_jax.models.vit import normalize

HEAD = "scan_pose_head"


@dataclasses.dataclass(frozen=True)
class HeadRefitConfig:
  examples: int = 0  # cached training examples; 0: no refit
  steps: int = 6000
  batch: int = 64
  lr: float = 3e-3
  seed: int = 0


def trunk_outputs(model: drs_vpt.DRSVPT, params: Any, batch: dict) -> dict[str, jax.Array]:
  """What the scan-pose head's loss needs, per example: the trunk's point outputs `points`
  [B, T, C] and `valid` [B, T], the scan pose's ground truth `quat_gt` [B, 4] and `t_gt`
  [B, 3] (metric), and the loss's scene scales `z` and `z_pred` [B]."""
  out, state = model.apply(
      {"params": params}, normalize(batch["images"]), batch["intrinsics"], batch["scan"],
      align=False, capture_intermediates=lambda m, _: m.name == "trunk",
      mutable=["intermediates"])
  trunk = state["intermediates"]["trunk"]["__call__"][0]
  gt = losses.GroundTruth(batch)
  z = losses.scene_scale(gt.world, gt.valid, gt.scan_points, gt.scan_valid)
  z_pred = losses.scene_scale(out.views.world_points, gt.valid, out.scan.points_tilde,
                              gt.scan_valid)
  return {"points": trunk.points, "valid": batch["scan"]["token_valid"],
          "quat_gt": gt.scan_quat, "t_gt": gt.scan_t, "z": z, "z_pred": z_pred}


def cache(outputs_fn, params: Any, batches: Iterator[dict], examples: int
          ) -> dict[str, np.ndarray]:
  """`outputs_fn(params, batch)` over global batches until `examples` rows, on the host."""
  rows, count = [], 0
  while count < examples:
    out = multihost_utils.process_allgather(outputs_fn(params, next(batches)), tiled=True)
    rows.append(out)
    count += len(out["z"])
  return {k: np.concatenate([r[k] for r in rows])[:examples] for k in rows[0]}


def fit(head: PoseHead, head_params: Any, data: dict[str, np.ndarray], config: HeadRefitConfig,
        loss_config: losses.LossConfig) -> tuple[Any, dict[str, float]]:
  """`head_params` trained on the cached `data` (from `cache`); returns them and the mean
  loss of the first and the last 100 steps."""
  data = jax.tree.map(jnp.asarray, data)
  tx = optax.adamw(optax.warmup_cosine_decay_schedule(
      0.0, config.lr, min(100, config.steps // 10), config.steps, config.lr / 20))

  def loss_fn(p, rows):
    quat, t_tilde = head.apply({"params": p}, rows["points"], rows["valid"])
    rot, translation = losses.pose_terms(quat, t_tilde, rows["quat_gt"], rows["t_gt"],
                                         rows["z_pred"], rows["z"], loss_config)
    return jnp.mean(rot + translation)

  # The cache is an argument: closed over, it would be a constant of the program (hundreds of
  # MB in the executable and in the compile cache).
  @jax.jit
  def step(p, opt, data, idx):
    loss, grads = jax.value_and_grad(loss_fn)(p, jax.tree.map(lambda x: x[idx], data))
    updates, opt = tx.update(grads, opt, p)
    return optax.apply_updates(p, updates), opt, loss

  rng, opt, trace = np.random.default_rng(config.seed), tx.init(head_params), []
  size = len(data["z"])
  for _ in range(config.steps):
    head_params, opt, loss = step(head_params, opt, data,
                                  rng.choice(size, min(config.batch, size), replace=False))
    trace.append(loss)
  trace = np.asarray(jax.device_get(trace))
  return head_params, {"loss_first": float(np.mean(trace[:100])),
                       "loss_last": float(np.mean(trace[-100:]))}


def refit(model: drs_vpt.DRSVPT, params: Any, batches: Iterator[dict],
          config: HeadRefitConfig, loss_config: losses.LossConfig
          ) -> tuple[Any, dict[str, float]]:
  """`params` with `scan_pose_head` refitted on `config.examples` examples of `batches`
  (global batches of training data); returns them and the stage's statistics."""
  start = time.perf_counter()
  outputs = jax.jit(lambda p, b: trunk_outputs(model, p, b))
  data = cache(outputs, params, batches, config.examples)
  cached = time.perf_counter()
  head = PoseHead(model.config.pose_width)
  head_params, stats = fit(head, jax.device_get(params[HEAD]), data, config, loss_config)
  fitted = jax.tree.map(lambda new, old: jax.device_put(new.astype(old.dtype), old.sharding),
                        head_params, params[HEAD])
  stats |= {"cache_s": cached - start, "fit_s": time.perf_counter() - cached}
  return params | {HEAD: fitted}, stats
