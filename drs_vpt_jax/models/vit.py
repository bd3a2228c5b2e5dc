"""DINOv2 vision transformers (ViT-S/B/L/g, patch 14, optional 4 registers) in Flax Linen.

Architecture as the torch-hub models (reference note pixloc_dinov2.md part B): patch conv
14 x 14 with bias, class token, learned position table for a 37 x 37 grid (resampled exactly
as upstream, `pos_embed.py`), registers inserted after the position embedding, pre-norm
blocks with LayerNorm(eps 1e-6), fused qkv with bias, LayerScale, exact-erf GELU MLP (SwiGLU
for g), final LayerNorm. Input: images [B, H, W, 3], ImageNet-normalised (`normalize`), H and
W multiples of 14. Output: final-normed patch tokens [B, H/14, W/14, C].

Blocks are a Python loop (`blocks_{i}`), not nn.scan: the encoder is frozen in DRS-VPT, so
there is no backward pass to fit in memory, and per-block names keep checkpoint conversion and
intermediate taps direct.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from drs_vpt_jax.models.attention import dot_product_attention
from drs_vpt_jax.models.pos_embed import GRID, resample_patch_embedding

PATCH = 14
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class ViTConfig:
  width: int
  depth: int
  heads: int
  mlp_hidden: int
  swiglu: bool = False
  registers: int = 0
  layerscale: bool = True  # ls1/ls2 gammas (DINOv2); MapAnything V1's trunk has none


VARIANTS = {
    "S": ViTConfig(384, 12, 6, 1536),
    "B": ViTConfig(768, 12, 12, 3072),
    "L": ViTConfig(1024, 24, 16, 4096),
    "g": ViTConfig(1536, 40, 24, 4096, swiglu=True),
}


def variant(name: str) -> ViTConfig:
  """'S', 'B', 'L', 'g', optionally with '_reg4' (e.g. 'L_reg4')."""
  base, _, reg = name.partition("_")
  if base not in VARIANTS or reg not in ("", "reg4"):
    raise ValueError(f"unknown DINOv2 variant {name!r}; expected one of "
                     f"{sorted(VARIANTS)} optionally followed by '_reg4'")
  return dataclasses.replace(VARIANTS[base], registers=4 if reg else 0)


def normalize(images_uint8: jax.Array) -> jax.Array:
  """uint8 [..., 3] RGB -> float32 ImageNet-normalised."""
  x = images_uint8.astype(jnp.float32) / 255.0
  return (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


def layer_norm(name: str) -> nn.LayerNorm:
  """LayerNorm(eps 1e-6) computed in float32, as DINOv2 and MapAnything."""
  return nn.LayerNorm(epsilon=1e-6, use_fast_variance=False, dtype=jnp.float32, name=name)


class Attention(nn.Module):
  """Fused-qkv self-attention; qkv rows [q; k; v], each head-major (PyTorch's layout)."""
  heads: int
  query_block: int = 256
  dtype: jnp.dtype = jnp.float32
  implementation: str = "auto"  # models/attention.py

  @nn.compact
  def __call__(self, x: jax.Array, key_mask: jax.Array | None = None) -> jax.Array:
    """x [B, N, C], key_mask [B, N] (True = real token) -> [B, N, C]."""
    b, n, c = x.shape
    qkv = nn.Dense(3 * c, dtype=self.dtype, name="qkv")(x).reshape(b, n, 3, self.heads, -1)
    out = dot_product_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], key_mask,
                                query_block=self.query_block, implementation=self.implementation)
    return nn.Dense(c, dtype=self.dtype, name="proj")(out.reshape(b, n, c))


class Mlp(nn.Module):
  hidden: int
  swiglu: bool = False
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    c = x.shape[-1]
    dense = lambda n, name: nn.Dense(n, dtype=self.dtype, name=name)
    if self.swiglu:  # DINOv2's SwiGLUFFNFused: w12 -> silu(x1) * x2 -> w3
      x1, x2 = jnp.split(dense(2 * self.hidden, "w12")(x), 2, axis=-1)
      return dense(c, "w3")(nn.silu(x1) * x2)
    return dense(c, "fc2")(nn.gelu(dense(self.hidden, "fc1")(x), approximate=False))


class Block(nn.Module):
  """Pre-norm transformer block: x += [LS](Attn(LN(x))); x += [LS](MLP(LN(x)))."""
  config: ViTConfig
  query_block: int = 256
  dtype: jnp.dtype = jnp.float32
  implementation: str = "auto"

  @nn.compact
  def __call__(self, x: jax.Array, key_mask: jax.Array | None = None) -> jax.Array:
    c = self.config
    gamma = lambda name: (self.param(name, nn.initializers.ones, (c.width,))
                          if c.layerscale else 1.0)
    attn = Attention(c.heads, self.query_block, self.dtype, self.implementation, name="attn")
    mlp = Mlp(c.mlp_hidden, c.swiglu, self.dtype, name="mlp")
    x = x + gamma("ls1") * attn(layer_norm("norm1")(x), key_mask)
    return (x + gamma("ls2") * mlp(layer_norm("norm2")(x))).astype(jnp.float32)


class DinoV2(nn.Module):
  """DINOv2 encoder. `frozen` stops gradients at its output (DRS-VPT keeps it fixed).

  query_block: queries per block of the CPU attention path (`models/attention.py`).
  attention: the attention implementation (`models/attention.py`; "auto" follows the platform).
  dtype: compute dtype of the matmuls and attention (bf16 on accelerators, as MapAnything runs
  the encoder under autocast); params, LayerNorms and the residual stream stay float32.
  """
  config: ViTConfig
  frozen: bool = True
  query_block: int = 256
  dtype: jnp.dtype = jnp.float32
  attention: str = "auto"

  @nn.compact
  def __call__(self, images: jax.Array, layers: Sequence[int] = ()
               ) -> tuple[jax.Array, dict[int, jax.Array]]:
    """images [B, H, W, 3] normalised -> (patch tokens [B, h, w, C], {i: block i output})."""
    c = self.config
    b, height, width, _ = images.shape
    if height % PATCH or width % PATCH:
      raise ValueError(f"image size {height}x{width} is not a multiple of the patch size {PATCH}")
    h, w = height // PATCH, width // PATCH
    x = nn.Conv(c.width, (PATCH, PATCH), strides=PATCH, padding="VALID", name="patch_embed")(images)
    x = x.reshape(b, h * w, c.width)
    cls = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, c.width))
    table = self.param("pos_embed", nn.initializers.normal(0.02), (1, 1 + GRID * GRID, c.width))
    pos = jnp.concatenate([table[0, :1], resample_patch_embedding(
        table[0, 1:], (h, w), antialias=c.registers > 0)], 0)
    x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, c.width)), x], 1) + pos[None]
    if c.registers:
      reg = self.param("register_tokens", nn.initializers.normal(1e-6), (1, c.registers, c.width))
      x = jnp.concatenate([x[:, :1], jnp.broadcast_to(reg, (b, c.registers, c.width)), x[:, 1:]], 1)
    taps = {}
    for i in range(c.depth):
      x = Block(c, self.query_block, self.dtype, self.attention, name=f"blocks_{i}")(x)
      if i in layers:
        taps[i] = x[:, 1 + c.registers:].reshape(b, h, w, c.width)
    tokens = layer_norm("norm")(x)[:, 1 + c.registers:].reshape(b, h, w, c.width)
    if self.frozen:
      tokens, taps = jax.lax.stop_gradient((tokens, taps))
    return tokens, taps
