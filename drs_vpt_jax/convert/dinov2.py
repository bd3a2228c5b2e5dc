"""DINOv2 checkpoints -> Flax params of `drs_vpt_jax.models.vit.DinoV2`.

Three source layouts, detected from the key names:
  - "hub": torch-hub `dinov2_vit{s,b,l,g}14[_reg4]_pretrain.pth` (`blocks.{i}.attn.qkv`, ...);
  - "hf": transformers `Dinov2Model` / `Dinov2WithRegistersModel` state dicts or safetensors,
    with either the 4.x names (`attention.attention.query`, `layer_scale1.lambda1`, as on the
    HF hub) or the 5.x names (`attention.q_proj`, ...); an optional `dinov2.` prefix;
  - "mapanything": MapAnything V1's `encoder.model.*` sub-tree (hub layout under a prefix);
    tensors outside the sub-tree are counted, not converted.
Accounting is strict: every source tensor in scope is used exactly once or is `mask_token`
(dropped: only used for masked-image pretraining); every Flax param is filled with the shape the
module expects; anything else raises with the names.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Callable

from flax import traverse_util
import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax.convert.io import KeyAccountant, fill
from drs_vpt_jax.utils.tree import flat_shapes
from drs_vpt_jax.models.vit import DinoV2, VARIANTS, ViTConfig

MAPANYTHING_PREFIX = "encoder.model."
HEAD_DIM = 64  # every DINOv2 variant


@dataclasses.dataclass
class Report:
  layout: str
  config: ViTConfig
  num_params: int
  dropped: tuple[str, ...]
  outside_scope: int  # source tensors not in the converted sub-tree (MapAnything)


def detect_layout(tensors: dict[str, np.ndarray]) -> str:
  if any(k.startswith(MAPANYTHING_PREFIX) for k in tensors):
    return "mapanything"
  if "blocks.0.attn.qkv.weight" in tensors:
    return "hub"
  if any(re.match(r"^(dinov2\.)?embeddings\.cls_token$", k) for k in tensors):
    return "hf"
  raise ValueError("not a DINOv2 checkpoint: found neither torch-hub keys (blocks.0.attn.qkv.*), "
                   "HF keys (embeddings.cls_token) nor MapAnything keys (encoder.model.*)")


def _to_hub_names(tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  """Rename an HF state dict to hub names; q/k/v become one qkv, SwiGLU gate/up one w12."""
  rules = [
      (r"^embeddings\.cls_token$", "cls_token"), (r"^embeddings\.mask_token$", "mask_token"),
      (r"^embeddings\.position_embeddings$", "pos_embed"),
      (r"^embeddings\.register_tokens$", "register_tokens"),
      (r"^embeddings\.patch_embeddings\.projection\.", "patch_embed.proj."),
      (r"^encoder\.layer\.(\d+)\.attention\.(attention\.)?(query|q_proj)\.", r"blocks.\1.attn.q."),
      (r"^encoder\.layer\.(\d+)\.attention\.(attention\.)?(key|k_proj)\.", r"blocks.\1.attn.k."),
      (r"^encoder\.layer\.(\d+)\.attention\.(attention\.)?(value|v_proj)\.", r"blocks.\1.attn.v."),
      (r"^encoder\.layer\.(\d+)\.attention\.(output\.dense|o_proj)\.", r"blocks.\1.attn.proj."),
      (r"^encoder\.layer\.(\d+)\.layer_scale(\d)\.lambda1$", r"blocks.\1.ls\2.gamma"),
      (r"^encoder\.layer\.(\d+)\.mlp\.weights_in\.", r"blocks.\1.mlp.w12."),
      (r"^encoder\.layer\.(\d+)\.mlp\.weights_out\.", r"blocks.\1.mlp.w3."),
      (r"^encoder\.layer\.(\d+)\.mlp\.gate_proj\.", r"blocks.\1.mlp.gate."),
      (r"^encoder\.layer\.(\d+)\.mlp\.up_proj\.", r"blocks.\1.mlp.up."),
      (r"^encoder\.layer\.(\d+)\.mlp\.down_proj\.", r"blocks.\1.mlp.w3."),
      (r"^encoder\.layer\.(\d+)\.", r"blocks.\1."),
      (r"^layernorm\.", "norm."),
  ]
  out, fused = {}, {}
  for key, value in tensors.items():
    name = re.sub(r"^dinov2\.", "", key)
    for pattern, repl in rules:
      if re.match(pattern, name):
        name = re.sub(pattern, repl, name)
        break
    m = re.match(r"^(blocks\.\d+\.(attn|mlp))\.(q|k|v|gate|up)\.(weight|bias)$", name)
    if m:
      fused.setdefault((m[1], m[4], m[2]), {})[m[3]] = value
    else:
      out[name] = value
  for (prefix, kind, block), parts in fused.items():
    order = ("q", "k", "v") if block == "attn" else ("gate", "up")
    if set(parts) != set(order):
      raise KeyError(f"{prefix}: expected {order} projections, found {sorted(parts)}")
    out[f"{prefix}.{'qkv' if block == 'attn' else 'w12'}.{kind}"] = np.concatenate(
        [parts[p] for p in order], 0)
  return out


def infer_config(tensors: dict[str, np.ndarray]) -> ViTConfig:
  """Variant from hub-named tensors: width from the class token, depth from the blocks."""
  width = tensors["cls_token"].shape[-1]
  depth = 1 + max(int(m[1]) for k in tensors if (m := re.match(r"^blocks\.(\d+)\.", k)))
  swiglu = "blocks.0.mlp.w12.weight" in tensors
  hidden = tensors["blocks.0.mlp.w3.weight" if swiglu else "blocks.0.mlp.fc1.weight"].shape[
      1 if swiglu else 0]
  registers = tensors["register_tokens"].shape[1] if "register_tokens" in tensors else 0
  known = {v.width: v for v in VARIANTS.values()}
  heads = known[width].heads if width in known else width // HEAD_DIM
  return ViTConfig(width, depth, heads, hidden, swiglu, registers)


def _param_rules(config: ViTConfig) -> dict[tuple[str, ...], tuple[str, Callable]]:
  """Flax param path -> (hub source name, transform)."""
  same = lambda x: x
  linear = lambda x: x.T
  rules = {("cls_token",): ("cls_token", same), ("pos_embed",): ("pos_embed", same),
           ("patch_embed", "kernel"): ("patch_embed.proj.weight", lambda x: x.transpose(2, 3, 1, 0)),
           ("patch_embed", "bias"): ("patch_embed.proj.bias", same),
           ("norm", "scale"): ("norm.weight", same), ("norm", "bias"): ("norm.bias", same)}
  if config.registers:
    rules[("register_tokens",)] = ("register_tokens", same)
  mlp = ("w12", "w3") if config.swiglu else ("fc1", "fc2")
  for i in range(config.depth):
    b, src = f"blocks_{i}", f"blocks.{i}."
    rules[(b, "ls1")] = (src + "ls1.gamma", same)
    rules[(b, "ls2")] = (src + "ls2.gamma", same)
    for norm in ("norm1", "norm2"):
      rules[(b, norm, "scale")] = (src + norm + ".weight", same)
      rules[(b, norm, "bias")] = (src + norm + ".bias", same)
    for module, names in (("attn", ("qkv", "proj")), ("mlp", mlp)):
      for name in names:
        rules[(b, module, name, "kernel")] = (f"{src}{module}.{name}.weight", linear)
        rules[(b, module, name, "bias")] = (f"{src}{module}.{name}.bias", same)
  return rules


def expected_shapes(config: ViTConfig) -> dict[tuple[str, ...], tuple[int, ...]]:
  """Flax param shapes of DinoV2(config), without allocating them."""
  return flat_shapes(jax.eval_shape(lambda: DinoV2(config).init(
      jax.random.key(0), jnp.zeros((1, 14, 14, 3))))["params"])


def convert(tensors: dict[str, np.ndarray], config: ViTConfig | None = None
            ) -> tuple[dict, Report]:
  """Source tensors (any layout) -> (Flax params dict, report)."""
  layout = detect_layout(tensors)
  outside = 0
  if layout == "mapanything":
    scoped = {k[len(MAPANYTHING_PREFIX):]: v for k, v in tensors.items()
              if k.startswith(MAPANYTHING_PREFIX)}
    outside = len(tensors) - len(scoped)
    tensors = scoped
  elif layout == "hf":
    tensors = _to_hub_names(tensors)
  config = config or infer_config(tensors)
  accountant = KeyAccountant(tensors, dropped=("mask_token",))
  flat = fill(_param_rules(config), accountant, expected_shapes(config),
              f"DINOv2 ({layout} layout)")
  num = sum(v.size for v in flat.values())
  return traverse_util.unflatten_dict(flat), Report(layout, config, num, accountant.dropped, outside)
