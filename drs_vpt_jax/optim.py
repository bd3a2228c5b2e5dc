"""The optimizer: AdamW by parameter group, warm-up + cosine, clipping, freezing.

As MapAnything V1's recipe (reference note 4.1): AdamW with betas (0.9, 0.95) and weight decay
0.05 except on biases, norm scales and other 1-D tensors (per layer: the trunk's scanned params
carry a leading layer axis), global-norm clipping at 1.0, a linear warm-up from 0 then a
half-cycle cosine down to `min_lr_ratio` of the peak. Groups are (regex, learning-rate
multiplier) pairs matched in order against '/'-joined param paths (e.g. Sonata, the trunk and the
new heads at different rates); a frozen group gets `optax.set_to_zero()`: no update and no Adam
moments, which is how DRS-VPT keeps DINOv2 fixed (`DinoV2(frozen=True)` also stops gradients
at the encoder's output).

Small params are updated packed (`Packing`): the params of at most `pack_max_size` elements
that share a group, a weight-decay flag and a dtype are one flat vector to the optimizer, with
one pair of Adam moments. Adam and the clipping are elementwise, so the update is the same (up
to the global norm's order of summation); XLA builds a few kernels for them instead of about
five per param, which was 40 % of the tiny train step's 4,669 CPU kernels
(benchmarks/RESULTS.md).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import re
from typing import Any, Callable, NamedTuple, Sequence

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
  pack_max_size: int = 65536  # params of at most this many elements are packed (0: none)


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


class Packing(NamedTuple):
  """Where each param sits in the optimizer's tree: {"vectors": {name: flat vector},
  "leaves": the other params, nested by path}. A vector concatenates the raveled params of one
  (group label, weight decay, dtype); `slots` holds per param leaf (vector name, offset) or
  (None, path)."""
  treedef: Any
  slots: tuple[tuple[str | None, Any], ...]
  shapes: tuple[tuple[int, ...], ...]

  def pack(self, tree: Any, combine: Callable | None = None) -> dict:
    """The optimizer's tree of a params-shaped tree; `combine(parts)` makes a vector of its
    params (default: concatenate them raveled)."""
    combine = combine or (lambda parts: jnp.concatenate([jnp.ravel(x) for x in parts]))
    parts, leaves = collections.defaultdict(list), {}
    for x, (name, where) in zip(self.treedef.flatten_up_to(tree), self.slots):
      if name is None:
        _insert(leaves, where, x)
      else:
        parts[name].append(x)
    vectors = {name: combine(p) for name, p in parts.items()}
    return ({"vectors": vectors} if vectors else {}) | ({"leaves": leaves} if leaves else {})

  def unpack(self, packed: dict) -> Any:
    """The params-shaped tree of an optimizer's tree (slices of the vectors)."""
    out = []
    for (name, where), shape in zip(self.slots, self.shapes):
      if name is None:
        out.append(_lookup(packed["leaves"], where))
      else:
        size = math.prod(shape)
        out.append(packed["vectors"][name][where:where + size].reshape(shape))
    return self.treedef.unflatten(out)


def _insert(tree: dict, path: str, x: Any) -> None:
  *parents, last = path.split("/")
  for k in parents:
    tree = tree.setdefault(k, {})
  tree[last] = x


def _lookup(tree: dict, path: str) -> Any:
  for k in path.split("/"):
    tree = tree[k]
  return tree


def make_packing(params: Any, labels: Any, decays: Any, max_size: int,
                 separate: Sequence[str] = ()) -> Packing:
  """Pack the params of at most max_size elements, except frozen ones and those whose path
  matches a regex of `separate` (the sharding rules: a packed vector is replicated)."""
  separate = [re.compile(r) for r in separate]
  flat, treedef = jax.tree_util.tree_flatten_with_path(params)
  offsets, slots = collections.Counter(), []
  for (path, x), label, decays_ in zip(flat, treedef.flatten_up_to(labels),
                                       treedef.flatten_up_to(decays)):
    p, size = param_path(path), math.prod(x.shape)
    if label == FROZEN or size > max_size or any(rx.search(p) for rx in separate):
      slots.append((None, p))
      continue
    name = f"{label}_{'decay' if decays_ else 'no_decay'}_{jnp.dtype(x.dtype).name}"
    slots.append((name, offsets[name]))
    offsets[name] += size
  return Packing(treedef, tuple(slots), tuple(tuple(x.shape) for _, x in flat))


class PackedTransformation(NamedTuple):
  """An optax transformation of params trees that runs `inner` on their packed form."""
  init: Callable
  update: Callable
  inner: optax.GradientTransformation
  packing: Packing


def packed(inner: optax.GradientTransformation, packing: Packing) -> PackedTransformation:
  def init(params):
    return inner.init(packing.pack(params))

  def update(grads, state, params=None):
    packed_params = None if params is None else packing.pack(params)
    updates, state = inner.update(packing.pack(grads), state, packed_params)
    return packing.unpack(updates), state

  return PackedTransformation(init, update, inner, packing)


def global_norm(tx: PackedTransformation, grads: Any) -> jax.Array:
  """The gradient's global norm, over the packed tree as the clipping sees it: XLA shares the
  packing's concatenations, where a norm per param would cost a reduction kernel each."""
  return optax.tree.norm(tx.packing.pack(grads))


def make_optimizer(config: OptimConfig, params: Any, separate: Sequence[str] = ()
                   ) -> tuple[PackedTransformation, dict[str, optax.Schedule]]:
  """(optimizer, {group: learning-rate schedule}) for a params tree (arrays or abstract).

  separate: regexes of params that keep their own Adam moments (the sharding rules' regexes,
  so that those moments are sharded as their params)."""
  schedules = {"default": schedule(config)} | {
      f"group_{i}": schedule(config, m) for i, (_, m) in enumerate(config.groups)}
  labels, decays = group_labels(params, config), decay_mask(params)
  packing = make_packing(params, labels, decays, config.pack_max_size, separate)
  adamw = lambda lr: optax.adamw(lr, b1=config.b1, b2=config.b2,
                                 weight_decay=config.weight_decay, mask=packing.pack(decays, all))
  transforms = {name: adamw(lr) for name, lr in schedules.items()} | {FROZEN: optax.set_to_zero()}
  inner = optax.chain(optax.clip_by_global_norm(config.clip_norm),
                      optax.multi_transform(transforms, packing.pack(labels, lambda p: p[0])))
  return packed(inner, packing), schedules
