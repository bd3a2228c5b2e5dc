"""Sonata (PointTransformerV3 "v3m2") encoder in Flax Linen, on host-built structure.

The device does dense math only; every index comes from `ptv3_host.structure.pad_structure`
(int32, static shapes, zero-row sentinels). One cloud per call (vmap for batches). Per stage:
grid pooling (stage > 0), then blocks of
  x += LN(Dense(SubMConv3x3x3(x)))                       xCPE: one [N, 27C] gather + matmul
  x += DropPath(Proj(PatchAttention(LN1(x))))            serialized patches of 1024, order i % 4
  x += DropPath(MLP(LN2(x)))                             4x, exact GELU
with LayerNorm eps 1e-5 everywhere (Sonata's). Padded rows are set to exactly zero after the
stem, every pooling and every block, so they can never leak into valid rows or become NaN.
The per-point output at every level-0 voxel concatenates all stages through the pooling maps
("1232": 48 + 96 + 192 + 384 + 512 channels, the linear-probing convention upstream, which keeps
per-voxel detail; "1088" is Sonata's README variant, stages 2-4 copied down from stage 2), and
a new Dense maps it to the model width (1024 in the paper).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax.models.attention import dot_product_attention

Array = jax.Array
NUM_ORDERS = 4


@dataclasses.dataclass(frozen=True)
class PTv3Config:
  in_channels: int = 9  # coord, colour, normal (see ptv3_host.features)
  channels: tuple[int, ...] = (48, 96, 192, 384, 512)
  depths: tuple[int, ...] = (3, 3, 3, 12, 3)
  heads: tuple[int, ...] = (3, 6, 12, 24, 32)
  mlp_ratio: int = 4
  drop_path: float = 0.3  # linear from 0 over all blocks
  out_dim: int = 1024
  upcast: str = "1232"  # or "1088"
  remat: bool = False
  dtype: jnp.dtype = jnp.float32  # compute dtype of matmuls; params and norms stay float32
  query_block: int = 256  # CPU attention blocking (models/attention.py)
  attention: str = "auto"  # models/attention.py: the kernel follows the compile platform

  @property
  def upcast_channels(self) -> int:
    return sum(self.channels) if self.upcast == "1232" else sum(self.channels[2:])


def _ln(name: str) -> nn.LayerNorm:
  return nn.LayerNorm(epsilon=1e-5, use_fast_variance=False, dtype=jnp.float32, name=name)


def _with_zero_row(x: Array) -> Array:
  return jnp.concatenate([x, jnp.zeros((1,) + x.shape[1:], x.dtype)], 0)


class DropPath(nn.Module):
  """Stochastic depth per point row (timm's DropPath on [N, C] point features)."""
  rate: float

  @nn.compact
  def __call__(self, x: Array, deterministic: bool) -> Array:
    if deterministic or self.rate == 0.0:
      return x
    keep = jax.random.bernoulli(self.make_rng("dropout"), 1.0 - self.rate, (x.shape[0], 1))
    return jnp.where(keep, x / (1.0 - self.rate), 0.0)


class Block(nn.Module):
  channels: int
  heads: int
  drop_path: float
  mlp_ratio: int
  dtype: jnp.dtype
  query_block: int = 256
  attention: str = "auto"

  @nn.compact
  def __call__(self, x: Array, valid: Array, neighbours: Array, gather: Array,
               key_valid: Array, unpatch: Array, deterministic: bool = True) -> Array:
    c = self.channels
    dense = lambda n, name: nn.Dense(n, dtype=self.dtype, name=name)
    # xCPE: submanifold 3x3x3 conv as one gather to [N, 27C] and a matmul.
    cols = _with_zero_row(x)[neighbours].reshape(x.shape[0], 27 * c)
    x = x + _ln("cpe_norm")(dense(c, "cpe_linear")(dense(c, "cpe_conv")(cols)))
    # Serialized patch attention.
    qkv = dense(3 * c, "qkv")(_ln("norm1")(x))
    p, k = gather.shape
    qkv = _with_zero_row(qkv)[gather].reshape(p, k, 3, self.heads, c // self.heads)
    # One cloud per call (vmapped over the batch): the patches are not the sharded batch.
    out = dot_product_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], key_valid,
                                query_block=self.query_block, implementation=self.attention,
                                batch_sharded=False)
    out = out.reshape(p * k, c)[unpatch]
    drop = DropPath(self.drop_path)
    x = x + drop(dense(c, "proj")(out), deterministic)
    h = nn.gelu(dense(self.mlp_ratio * c, "fc1")(_ln("norm2")(x)), approximate=False)
    x = x + drop(dense(c, "fc2")(h), deterministic)
    return jnp.where(valid[:, None], x, 0.0).astype(jnp.float32)


class GridPool(nn.Module):
  """Dense, then segment max over each coarse voxel's children, LayerNorm, GELU."""
  channels: int
  dtype: jnp.dtype

  @nn.compact
  def __call__(self, x: Array, cluster: Array, valid: Array) -> Array:
    y = nn.Dense(self.channels, dtype=self.dtype, name="proj")(x).astype(jnp.float32)
    pooled = jax.ops.segment_max(y, cluster, num_segments=valid.shape[0])  # -1 rows dropped
    pooled = jnp.where(valid[:, None], pooled, 0.0)  # empty segments are -inf
    out = nn.gelu(_ln("norm")(pooled), approximate=False)
    return jnp.where(valid[:, None], out, 0.0)


class Sonata(nn.Module):
  config: PTv3Config = PTv3Config()

  @nn.compact
  def __call__(self, feat: Array, structure: dict[str, Array], deterministic: bool = True
               ) -> tuple[Array, list[Array]]:
    """feat [N_0, in_channels] at level-0 voxels -> (per-voxel features [N_0, out_dim],
    per-stage features [N_s, C_s]). `structure`: one cloud's `pad_structure` arrays."""
    c = self.config
    stages = len(c.depths)
    valid0 = structure["valid_0"]
    x = nn.Dense(c.channels[0], name="stem_linear")(feat)
    x = jnp.where(valid0[:, None], nn.gelu(_ln("stem_norm")(x), approximate=False), 0.0)
    rates = np.linspace(0.0, c.drop_path, sum(c.depths)).tolist()
    block_cls = nn.remat(Block, static_argnums=(7,)) if c.remat else Block
    outputs, b = [], 0
    for s in range(stages):
      valid = structure[f"valid_{s}"]
      if s:
        x = GridPool(c.channels[s], c.dtype, name=f"down_{s}")(
            x, structure[f"cluster_{s - 1}"], valid)
      for i in range(c.depths[s]):
        slot = i % NUM_ORDERS
        x = block_cls(c.channels[s], c.heads[s], rates[b], c.mlp_ratio, c.dtype, c.query_block,
                      c.attention, name=f"stage_{s}_block_{i}")(
            x, valid, structure[f"neighbours_{s}"], structure[f"gather_{s}"][slot],
            structure[f"key_valid_{s}"][slot], structure[f"unpatch_{s}"][slot], deterministic)
        b += 1
      outputs.append(x)
    per_voxel = upcast(outputs, structure, c.upcast)
    out = nn.Dense(c.out_dim, name="out_proj")(per_voxel)
    return jnp.where(valid0[:, None], out, 0.0), outputs


def upcast(outputs: list[Array], structure: dict[str, Array], mode: str) -> Array:
  """Stage features gathered back to level-0 voxels through the pooling maps, concatenated."""
  if mode not in ("1232", "1088"):
    raise ValueError(f"upcast must be '1232' or '1088', got {mode!r}")
  first = 0 if mode == "1232" else 2
  index = jnp.where(structure["valid_0"], jnp.arange(outputs[0].shape[0]), -1)
  parts = []
  for s, f in enumerate(outputs):
    if s:  # follow the pooling map one stage down; -1 stays -1
      index = jnp.where(index >= 0, structure[f"cluster_{s - 1}"][jnp.maximum(index, 0)], -1)
    if s >= first:
      parts.append(jnp.where((index >= 0)[:, None], f[jnp.maximum(index, 0)], 0.0))
  return jnp.concatenate(parts, -1)


def to_raw_points(per_voxel: Array, raw_to_voxel: Array) -> Array:
  """Features at the raw scan points [raw_cap, C] through the grid-sampling inverse map."""
  return _with_zero_row(per_voxel)[raw_to_voxel]
