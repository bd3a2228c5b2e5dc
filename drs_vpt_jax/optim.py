"""The optimizer: AdamW by parameter group, warm-up + cosine, clipping, freezing.

As MapAnything V1's recipe (reference note 4.1): AdamW with betas (0.9, 0.95) and weight decay
0.05 except on biases, norm scales and other 1-D tensors (per layer: the trunk's scanned params
carry a leading layer axis), global-norm clipping at 1.0, a linear warm-up from 0 then a
half-cycle cosine down to `min_lr_ratio` of the peak. Groups are (regex, learning-rate
multiplier) pairs matched in order against '/'-joined param paths (e.g. Sonata, the trunk and the
new heads at different rates); a frozen group gets `optax.set_to_zero()`: no update and no Adam
moments, which is how DRS-VPT keeps DINOv2 fixed (`DinoV2(frozen=True)` also stops gradients
at the encoder's output).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import optax

FROZEN = "frozen"
NO_DECAY_NAMES = ("bias", "scale", "gate", "scale_token", "cls_token", "pos_embed",
                  "register_tokens", "damping_logit")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  lr: float = 2e-4
  warmup_steps: int = 1000
  total_steps: int = 100_000
  min_lr_ratio: float = 1e-3
  b1: float = 0.9
  b2: float = 0.95
  weight_decay: float = 0.05
  clip_norm: float = 1.0
  groups: tuple[tuple[str, float], ...] = ()  # (regex, lr multiplier), first match wins
  frozen: tuple[str, ...] = (r"^encoder/",)  # regexes of frozen params


def param_path(path) -> str:
  """'a/b/c' for a jax tree path of dict keys / attributes / indices."""
  parts = []
  for k in path:
    parts.append(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))))
  return "/".join(parts)


def param_labels(params: Any, rules: Sequence[tuple[str, str]], default: str) -> Any:
  """Label each leaf with the first (regex, label) whose regex matches its path (re.search)."""
  compiled = [(re.compile(r), label) for r, label in rules]

  def label(path, _):
    p = param_path(path)
    return next((lab for rx, lab in compiled if rx.search(p)), default)

  return jax.tree_util.tree_map_with_path(label, params)


def with_frozen(tx: optax.GradientTransformation, params: Any,
                frozen: Sequence[str]) -> optax.GradientTransformation:
  """`tx` on every param except those whose path matches a regex in `frozen`."""
  labels = param_labels(params, [(r, FROZEN) for r in frozen], "train")
  return optax.multi_transform({"train": tx, FROZEN: optax.set_to_zero()}, labels)


def schedule(config: OptimConfig, multiplier: float = 1.0) -> optax.Schedule:
  """Linear warm-up from 0, then a half-cycle cosine to min_lr_ratio of the peak."""
  peak = config.lr * multiplier
  warmup = config.warmup_steps
  decay = max(1, config.total_steps - warmup)

  def lr(step):
    step = jnp.asarray(step, jnp.float32)
    progress = jnp.clip((step - warmup) / decay, 0.0, 1.0)
    cosine = config.min_lr_ratio + (1 - config.min_lr_ratio) * 0.5 * (1 + jnp.cos(jnp.pi * progress))
    return peak * jnp.where(step < warmup, step / max(warmup, 1), cosine)

  return lr


def decay_mask(params: Any) -> Any:
  """True where weight decay applies: kernels of two or more dimensions per layer."""
  def decays(path, leaf):
    p = param_path(path)
    per_layer = leaf.ndim - (1 if "/pairs_" in "/" + p else 0)
    return per_layer >= 2 and p.split("/")[-1] not in NO_DECAY_NAMES

  return jax.tree_util.tree_map_with_path(decays, params)


def group_labels(params: Any, config: OptimConfig) -> Any:
  rules = [(r, FROZEN) for r in config.frozen] + [(r, f"group_{i}")
                                                  for i, (r, _) in enumerate(config.groups)]
  return param_labels(params, rules, "default")


def make_optimizer(config: OptimConfig, params: Any
                   ) -> tuple[optax.GradientTransformation, dict[str, optax.Schedule]]:
  """(optimizer, {group: learning-rate schedule}) for a params tree."""
  schedules = {"default": schedule(config)} | {
      f"group_{i}": schedule(config, m) for i, (_, m) in enumerate(config.groups)}
  mask = decay_mask(params)
  adamw = lambda lr: optax.adamw(lr, b1=config.b1, b2=config.b2,
                                 weight_decay=config.weight_decay, mask=mask)
  transforms = {name: adamw(lr) for name, lr in schedules.items()} | {FROZEN: optax.set_to_zero()}
  tx = optax.chain(optax.clip_by_global_norm(config.clip_norm),
                   optax.multi_transform(transforms, group_labels(params, config)))
  return tx, schedules
