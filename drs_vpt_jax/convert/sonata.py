"""Sonata checkpoint (`sonata.pth`: {"config", "state_dict"}) -> Flax params of `ptv3.Sonata`.

Key layout of the released encoder (453 tensors; reference note sonata_ptv3.md section 2):
`embedding.stem.{linear,norm}`, `embedding.mask_token` (pretraining only: dropped),
`enc.enc{s}.down.{proj, norm.0}` for s >= 1, and per block `enc.enc{s}.block{i}.`
`cpe.0` (spconv [Cout, 3, 3, 3, Cin] -> [27 Cin, Cout], offset 9 (dx+1) + 3 (dy+1) + (dz+1)),
`cpe.1`, `cpe.2`, `norm1.0`, `attn.qkv`, `attn.proj`, `norm2.0`, `mlp.0.fc1`, `mlp.0.fc2`.
`out_proj` (to the model width) is new in DRS-VPT and keeps its initialisation. A stem with
9 inputs converts to a model with fewer `in_channels` by keeping its first columns (e.g. 6 to
drop the normals), which is how SpatialLM adapted Sonata.
"""

from __future__ import annotations

import dataclasses

from flax import traverse_util
import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax.convert.io import KeyAccountant, fill
from drs_vpt_jax.utils.tree import flat_shapes
from drs_vpt_jax.models.ptv3 import PTv3Config, Sonata

NEW_PARAMS = (("out_proj", "kernel"), ("out_proj", "bias"))


def _rules(config: PTv3Config) -> dict[tuple[str, ...], tuple[str, callable]]:
  same = lambda x: x
  linear = lambda x: x.T
  stem = lambda x: x[:, :config.in_channels].T
  conv = lambda x: x.transpose(1, 2, 3, 4, 0).reshape(-1, x.shape[0])
  rules = {("stem_linear", "kernel"): ("embedding.stem.linear.weight", stem),
           ("stem_linear", "bias"): ("embedding.stem.linear.bias", same),
           ("stem_norm", "scale"): ("embedding.stem.norm.weight", same),
           ("stem_norm", "bias"): ("embedding.stem.norm.bias", same)}

  def dense(path, src, kernel_fn=linear):
    rules[path + ("kernel",)] = (src + ".weight", kernel_fn)
    rules[path + ("bias",)] = (src + ".bias", same)

  def norm(path, src):
    rules[path + ("scale",)] = (src + ".weight", same)
    rules[path + ("bias",)] = (src + ".bias", same)

  for s, depth in enumerate(config.depths):
    if s:
      dense((f"down_{s}", "proj"), f"enc.enc{s}.down.proj")
      norm((f"down_{s}", "norm"), f"enc.enc{s}.down.norm.0")
    for i in range(depth):
      b, src = (f"stage_{s}_block_{i}",), f"enc.enc{s}.block{i}."
      dense(b + ("cpe_conv",), src + "cpe.0", conv)
      dense(b + ("cpe_linear",), src + "cpe.1")
      norm(b + ("cpe_norm",), src + "cpe.2")
      norm(b + ("norm1",), src + "norm1.0")
      dense(b + ("qkv",), src + "attn.qkv")
      dense(b + ("proj",), src + "attn.proj")
      norm(b + ("norm2",), src + "norm2.0")
      dense(b + ("fc1",), src + "mlp.0.fc1")
      dense(b + ("fc2",), src + "mlp.0.fc2")
  return rules


def config_from_checkpoint(upstream: dict, base: PTv3Config = PTv3Config()) -> PTv3Config:
  """PTv3Config from a sonata.pth "config" entry (PointTransformerV3 constructor kwargs)."""
  if upstream.get("enc_mode") is False:
    raise ValueError("checkpoint has a decoder (enc_mode=False); only the encoder is supported")
  pick = lambda key, default: tuple(upstream[key]) if key in upstream else default
  return dataclasses.replace(base, in_channels=int(upstream.get("in_channels", base.in_channels)),
                             channels=pick("enc_channels", base.channels),
                             depths=pick("enc_depths", base.depths),
                             heads=pick("enc_num_head", base.heads),
                             drop_path=float(upstream.get("drop_path", base.drop_path)))


def convert(state_dict: dict[str, np.ndarray], config: PTv3Config = PTv3Config(),
            init_params: dict | None = None) -> tuple[dict, int]:
  """Sonata tensors -> (Flax params, number of converted values). A "state_dict" entry of a
  full `sonata.pth` dict is unwrapped; new params come from `init_params` (or a fresh init)."""
  tensors = state_dict.get("state_dict", state_dict)
  tensors = {k.removeprefix("module."): np.asarray(v) for k, v in tensors.items()}
  if init_params is None:
    init_params = jax.tree.map(np.asarray, _init(config))
  flat = {tuple(k.key for k in path): leaf for path, leaf in
          jax.tree_util.tree_flatten_with_path(init_params)[0]}
  accountant = KeyAccountant(tensors, dropped=("embedding.mask_token",))
  out = fill(_rules(config), accountant, flat_shapes(init_params), "Sonata", new=NEW_PARAMS)
  count = sum(v.size for v in out.values())
  return traverse_util.unflatten_dict({path: out.get(path, v) for path, v in flat.items()}), count


def _init(config: PTv3Config) -> dict:
  """Parameters of Sonata(config) on a tiny dummy structure (shapes do not depend on N)."""
  from drs_vpt_jax.models.ptv3_host import structure as st  # noqa: PLC0415
  coord = np.random.default_rng(0).uniform(0, 1, (64, 3))
  s = st.build_structure(coord, 0.05, st.order_permutations(0, len(config.depths)),
                         patch_size=16)
  caps = tuple([64] * len(config.depths))
  padded = st.pad_structure(s, caps, raw_cap=64, patch_size=16)
  return Sonata(config).init(jax.random.key(0), jnp.zeros((64, config.in_channels)),
                             jax.tree.map(jnp.asarray, padded))["params"]
