"""MapAnything V1 checkpoints -> Flax params of the DRS-VPT parts it holds.

Sources (reference note mapanything.md 5.2-5.4): the hub `model.safetensors` (804 tensors; DPT
as `dense_head.0.*` / `dense_head.1.*`, the `layer_rn` convs as `input_process.{i}.1`) or a
training `.pth` state dict (880 tensors: the same plus aliases `dpt_feature_head.*`,
`dpt_regressor_head.*`, `scratch.layer{i+1}_rn.*`, `scratch.layer_rn.{i}.*`). Aliases are
folded onto the hub names after checking that they hold the same values.

Converted: `encoder.model.*` (via convert/dinov2.py), `fusion_norm_layer`, `scale_token`,
`info_sharing.*` (24 blocks stacked into the trunk's scan segments; qkv kept fused, its rows
[q; k; v] head-major as upstream), `dense_head.{0,1}`, `pose_head`, `scale_head`.
Dropped, by name: the six geometric-input encoders DRS-VPT does not use, and the constant
`info_sharing.view_pos_table` (checked to equal the base-frame vector).
"""

from __future__ import annotations

import dataclasses
import re

from flax import traverse_util
import numpy as np

from drs_vpt_jax.convert import dinov2
from drs_vpt_jax.convert.io import KeyAccountant, fill
from drs_vpt_jax.models.trunk import TrunkConfig, base_frame_embedding

GEOMETRIC_ENCODERS = ("ray_dirs_encoder", "depth_encoder", "depth_scale_encoder",
                      "cam_rot_encoder", "cam_trans_encoder", "cam_trans_scale_encoder")
VIEW_POS_TABLE = "info_sharing.view_pos_table"
_ALIASES = [(r"^dpt_feature_head\.", "dense_head.0."), (r"^dpt_regressor_head\.", "dense_head.1."),
            (r"^dense_head\.0\.scratch\.layer(\d)_rn\.",
             lambda m: f"dense_head.0.input_process.{int(m.group(1)) - 1}.1."),
            (r"^dense_head\.0\.scratch\.layer_rn\.(\d)\.", r"dense_head.0.input_process.\1.1.")]

_same = lambda x: x
_linear = lambda x: x.T
_conv = lambda x: x.transpose(2, 3, 1, 0)  # (out, in, kh, kw) -> (kh, kw, in, out)
_conv_transpose = lambda x: x.transpose(0, 2, 3, 1)  # (in, out, k, k) -> (in, k, k, out)
_conv1x1_as_dense = lambda x: x[:, :, 0, 0].T


@dataclasses.dataclass
class Report:
  num_params: int  # converted values (encoder included)
  num_tensors: int  # source tensors used
  aliases: int  # alias names folded onto hub names
  dropped: tuple[str, ...]  # source tensors deliberately left out


def canonical_names(tensors: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], int]:
  """Fold training-checkpoint aliases onto the hub names; (tensors, number folded)."""
  out: dict[str, np.ndarray] = {}
  folded = 0
  for name in sorted(tensors):  # hub names sort before their dpt_* aliases
    canonical = name
    for pattern, repl in _ALIASES:
      canonical = re.sub(pattern, repl, canonical)
    if canonical in out:
      if not np.array_equal(out[canonical], tensors[name]):
        raise ValueError(f"{name} is an alias of {canonical} but holds different values")
      folded += 1
      continue
    out[canonical] = tensors[name]
  return out, folded


def _dense(rules, path, src, kernel_fn=_linear):
  rules[path + ("kernel",)] = (src + ".weight", kernel_fn)
  rules[path + ("bias",)] = (src + ".bias", _same)


def _norm(rules, path, src):
  rules[path + ("scale",)] = (src + ".weight", _same)
  rules[path + ("bias",)] = (src + ".bias", _same)


def trunk_block_sources(config: TrunkConfig) -> dict[tuple[str, str], tuple[int, ...]]:
  """(segment module, 'global' | 'local') -> upstream block indices, stacked in this order."""
  out, start = {}, 0
  for k, length in enumerate(config.segments):
    pairs = range(start, start + length)
    out[(f"pairs_{k}", "global")] = tuple(2 * p for p in pairs)
    out[(f"pairs_{k}", "local")] = tuple(2 * p + 1 for p in pairs)
    start += length
  return out


def trunk_rules(config: TrunkConfig) -> dict:
  rules = {("trunk", "scale_token"): ("scale_token", _same)}
  _norm(rules, ("trunk", "fusion_norm"), "fusion_norm_layer")
  _norm(rules, ("trunk", "norm"), "info_sharing.norm")
  _dense(rules, ("trunk", "proj_embed"), "info_sharing.proj_embed")
  layers = [("norm1", "scale", "norm1.weight", _same), ("norm1", "bias", "norm1.bias", _same),
            ("norm2", "scale", "norm2.weight", _same), ("norm2", "bias", "norm2.bias", _same)]
  for module in ("attn/qkv", "attn/proj", "mlp/fc1", "mlp/fc2"):
    src = module.replace("/", ".")
    layers += [(module, "kernel", src + ".weight", _linear), (module, "bias", src + ".bias", _same)]
  for (segment, kind), blocks in trunk_block_sources(config).items():
    for module, leaf, src, fn in layers:
      path = ("trunk", segment, kind) + tuple(module.split("/")) + (leaf,)
      rules[path] = (tuple(f"info_sharing.self_attention_blocks.{b}.{src}" for b in blocks), fn)
  return rules


def head_rules() -> dict:
  rules: dict = {}
  src = "dense_head.0."
  for i in range(4):
    _dense(rules, ("dense_head", f"proj_{i}"), f"{src}input_process.{i}.0.0", _conv)
    rules[("dense_head", f"layer_rn_{i}", "kernel")] = (f"{src}input_process.{i}.1.weight", _conv)
  for i in (0, 1):
    _dense(rules, ("dense_head", f"resample_{i}"), f"{src}input_process.{i}.0.1", _conv_transpose)
  _dense(rules, ("dense_head", "resample_3"), f"{src}input_process.3.0.1", _conv)
  for n in (1, 2, 3, 4):
    block = ("dense_head", f"refinenet{n}")
    for u in ((1, 2) if n < 4 else (2,)):
      for j in (1, 2):
        _dense(rules, block + (f"rcu{u}", f"conv{j}"),
               f"{src}scratch.refinenet{n}.resConfUnit{u}.conv{j}", _conv)
    _dense(rules, block + ("out_conv",), f"{src}scratch.refinenet{n}.out_conv", _conv)
  for name, upstream in (("conv1", "conv1"), ("conv2", "conv2.0"), ("conv3", "conv2.2")):
    _dense(rules, ("dense_regressor", name), f"dense_head.1.{upstream}", _conv)
  _dense(rules, ("pose_head", "proj"), "pose_head.proj", _conv1x1_as_dense)
  for i in range(2):
    for j in range(3):
      _dense(rules, ("pose_head", f"res_{i}_{j}"), f"pose_head.res_conv.{i}.res_conv{j + 1}",
             _conv1x1_as_dense)
  _dense(rules, ("pose_head", "mlp_0"), "pose_head.more_mlps.0")
  _dense(rules, ("pose_head", "mlp_1"), "pose_head.more_mlps.2")
  _dense(rules, ("pose_head", "fc_t"), "pose_head.fc_t")
  _dense(rules, ("pose_head", "fc_rot"), "pose_head.fc_rot")
  _dense(rules, ("scale_head", "proj"), "scale_head.proj")
  for i in range(2):
    _dense(rules, ("scale_head", f"mlp_{i}"), f"scale_head.mlp.{i}.0")
  _dense(rules, ("scale_head", "output_proj"), "scale_head.output_proj")
  return rules


def convert(tensors: dict[str, np.ndarray], shapes: dict[tuple[str, ...], tuple[int, ...]],
            trunk: TrunkConfig = TrunkConfig()) -> tuple[dict, Report]:
  """MapAnything V1 tensors -> (params {encoder, trunk, dense_head, dense_regressor, pose_head,
  scale_head}, report). `shapes`: the DRS-VPT param shapes (drs_vpt.param_shapes); the trunk's
  new point-branch params are absent from the result (see convert/combine.py)."""
  tensors, aliases = canonical_names(tensors)
  encoder, enc_report = dinov2.convert(
      {k: v for k, v in tensors.items() if k.startswith(dinov2.MAPANYTHING_PREFIX)})
  rest = {k: v for k, v in tensors.items() if not k.startswith(dinov2.MAPANYTHING_PREFIX)}
  if VIEW_POS_TABLE in rest and not np.allclose(
      np.asarray(rest[VIEW_POS_TABLE]).reshape(-1), np.asarray(base_frame_embedding(trunk.dim))):
    raise ValueError(f"{VIEW_POS_TABLE} is not the constant [0, 1, 0, 1, ...] of MapAnything V1")
  dropped = tuple(k for k in rest if k.split(".")[0] in GEOMETRIC_ENCODERS or k == VIEW_POS_TABLE)
  accountant = KeyAccountant(rest, dropped=dropped)
  rules = trunk_rules(trunk) | head_rules()
  flat = fill(rules, accountant, {p: s for p, s in shapes.items() if p in rules},
              "MapAnything V1")
  params = traverse_util.unflatten_dict(flat) | {"encoder": encoder}
  num = enc_report.num_params + sum(v.size for v in flat.values())
  num_tensors = len(accountant.used) + len(tensors) - len(rest) - len(enc_report.dropped)
  return params, Report(num, num_tensors, aliases, accountant.dropped + enc_report.dropped)
