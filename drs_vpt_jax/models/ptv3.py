"""Sonata (PointTransformerV3 "v3m2") encoder in Flax Linen, on host-built structure.

The device does dense math only; every index comes from `ptv3_host.structure.pad_structure`
(int32, static shapes, zero-row sentinels). One cloud per call (vmap for batches). Per stage:
grid pooling (stage > 0), then blocks of
  x += LN(Dense(SubMConv3x3x3(x)))                       xCPE (SubmConv)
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

from drs_vpt_jax.models import sparse_conv
from drs_vpt_jax.models.attention import dot_product_attention
from drs_vpt_jax.utils.platform import by_platform, cpu_kernel_or_reference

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
  # The xCPE convolution on CPU over the neighbours that exist (models/sparse_conv.py, float32);
  # False: the dense [N, 27 C] form everywhere.
  sparse_cpe: bool = True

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


def _conv_as_one_matmul(x: Array, neighbours: Array, kernel: Array, bias: Array) -> Array:
  """[N, 27C] neighbour columns (zero row for missing neighbours) times [27C, C_out]."""
  cols = _with_zero_row(x)[neighbours].reshape(x.shape[0], -1)
  return jnp.dot(cols, kernel) + bias


def _conv_per_offset(x: Array, neighbours: Array, kernel: Array, bias: Array) -> Array:
  """The same sum, offset by offset: 27 [N, C] gathers and matmuls into one accumulator."""
  rows = _with_zero_row(x)
  weights = kernel.reshape(neighbours.shape[1], x.shape[1], -1)
  acc = jnp.zeros((x.shape[0], kernel.shape[1]), jnp.float32)
  for k in range(neighbours.shape[1]):
    acc = acc + jnp.dot(rows[neighbours[:, k]], weights[k], preferred_element_type=jnp.float32)
  return (acc + bias).astype(x.dtype)


class SubmConv(nn.Module):
  """Submanifold 3x3x3 convolution over the host-built 27-neighbour table (Sonata's xCPE conv).

  Params as nn.Dense over the [N, 27C] neighbour columns (kernel [27C, C_out], row k*C + c is
  offset k, channel c; upstream's spconv weights convert to it). On CPUs, float32, the
  neighbours that exist only (`sparse_conv`, a C++ kernel; derivatives by the dense form), else
  one gather and one matmul; on accelerators 27 gathers and matmuls into one accumulator
  (`utils.platform.by_platform`), which never materialises the [N, 27C] operand: at 65,536
  voxels and 384 channels that is 1.3 GiB in bf16 per block, which kept the `full` train step
  from fitting a 16 GiB TPU v5e.
  """
  features: int
  dtype: jnp.dtype = jnp.float32
  sparse_cpe: bool = True  # float32 on CPU: only the neighbours that exist (models/sparse_conv.py)

  @nn.compact
  def __call__(self, x: Array, neighbours: Array) -> Array:
    kernel = self.param("kernel", nn.initializers.lecun_normal(),
                        (neighbours.shape[1] * x.shape[1], self.features))
    bias = self.param("bias", nn.initializers.zeros, (self.features,))
    args = (x.astype(self.dtype), neighbours, kernel.astype(self.dtype), bias.astype(self.dtype))
    dense = lambda *a: by_platform(*a, cpu=_conv_as_one_matmul, default=_conv_per_offset)
    if self.sparse_cpe and jnp.dtype(self.dtype) == jnp.float32 and sparse_conv.available():
      return cpu_kernel_or_reference(sparse_conv.subm_conv_cpu, dense)(*args)
    return dense(*args)


class Block(nn.Module):
  channels: int
  heads: int
  drop_path: float
  mlp_ratio: int
  dtype: jnp.dtype
  query_block: int = 256
  attention: str = "auto"
  sparse_cpe: bool = True

  @nn.compact
  def __call__(self, x: Array, valid: Array, neighbours: Array, gather: Array,
               key_valid: Array, unpatch: Array, deterministic: bool = True) -> Array:
    c = self.channels
    dense = lambda n, name: nn.Dense(n, dtype=self.dtype, name=name)
    x = x + _ln("cpe_norm")(dense(c, "cpe_linear")(
        SubmConv(c, self.dtype, self.sparse_cpe, name="cpe_conv")(x, neighbours)))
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
                      c.attention, c.sparse_cpe, name=f"stage_{s}_block_{i}")(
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
