"""The cross-modal alternating-attention trunk (paper: "Cross-modal Attention").

MapAnything V1's multi-view transformer (reference note mapanything.md 1.3-1.5) with a point
cloud branch. Token layout, per scene:

    [view 0 patches | ... | view V-1 patches | point tokens (T, masked) | scale token]

  - image tokens: DINOv2 patch tokens -> `fusion_norm` (MapAnything's fusion LayerNorm; its
    output is also DPT hook 0) -> `proj_embed` 1024 -> 768; view 0 gets the base-frame
    embedding, MapAnything's constant sinusoid row 0 = [0, 1, 0, 1, ...];
  - point tokens: Sonata features -> `point_norm` -> `point_proj` 1024 -> 768, plus the embedded
    scene-scale term log(s) through a zero-initialised per-channel gate `scale_gate` (and,
    off in the paper, `point_input_embed` of extra per-token inputs);
  - the scale token: a learned 1024-vector through `proj_embed` (as MapAnything);
  - `depth` pre-norm blocks (no LayerScale, no positional encoding), alternating global
    attention over every token (padded point tokens masked as keys) and local attention inside
    each view and, with the same weights, inside the cloud; the scale token skips local blocks;
  - the shared final `norm` after the tap blocks (11 and 17 in V1) and after the last block.

Blocks run as `nn.scan` over (global, local) pairs, one scan per segment between taps, with
the remat policy from the config. Padded point tokens are exactly zero after every block.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from drs_vpt_jax.models.vit import Block, ViTConfig, layer_norm

Array = jax.Array

REMAT_POLICIES = {
    "none": None,  # no rematerialisation
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.checkpoint_dots,
    "dots_no_batch": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


@dataclasses.dataclass(frozen=True)
class TrunkConfig:
  dim: int = 768
  depth: int = 24
  heads: int = 12
  mlp_ratio: int = 4
  image_dim: int = 1024  # DINOv2 ViT-L width
  point_dim: int = 1024  # Sonata out_dim
  taps: tuple[int, ...] = (11, 17)  # blocks whose normed output feeds the DPT head
  remat: str = "none"  # a key of REMAT_POLICIES
  dtype: jnp.dtype = jnp.float32  # matmul/attention compute dtype; norms and residuals f32
  query_block: int = 256  # CPU attention blocking (models/attention.py)
  attention: str = "auto"  # models/attention.py: the kernel follows the compile platform
  scan_unroll: int | bool = 1  # nn.scan unroll (True: straight-line code, e.g. for cost analysis)

  def __post_init__(self):
    if self.depth % 2:
      raise ValueError(f"trunk depth must be even (global/local pairs), got {self.depth}")
    if any(t % 2 == 0 or not 0 < t < self.depth - 1 for t in self.taps) or \
        list(self.taps) != sorted(set(self.taps)):
      raise ValueError(f"trunk taps must be increasing local (odd) blocks before the last, "
                       f"got {self.taps} for depth {self.depth}")
    if self.remat not in REMAT_POLICIES:
      raise ValueError(f"remat must be one of {sorted(REMAT_POLICIES)}, got {self.remat!r}")

  @property
  def block(self) -> ViTConfig:
    return ViTConfig(self.dim, self.depth, self.heads, self.mlp_ratio * self.dim,
                     layerscale=False)

  @property
  def segments(self) -> tuple[int, ...]:
    """Pairs per scan segment: a segment ends at every tap and at the last block."""
    ends = [(t + 1) // 2 for t in self.taps] + [self.depth // 2]
    return tuple(e - s for s, e in zip([0] + ends[:-1], ends))


class TrunkOutput(NamedTuple):
  image_hooks: tuple[Array, ...]  # DPT inputs [B, V, h, w, C]: fused encoder, taps, final
  points: Array  # [B, T, dim] final-normed point tokens (zero where padded)
  scale_token: Array  # [B, dim] final-normed scale token


def base_frame_embedding(dim: int) -> Array:
  """MapAnything's reference-view vector: sinusoid table row 0, [0, 1, 0, 1, ...]."""
  return jnp.tile(jnp.asarray([0.0, 1.0], jnp.float32), dim // 2)


class BlockPair(nn.Module):
  """One global block over all tokens, then one local block per view and over the cloud."""
  config: TrunkConfig
  views: int
  patches: int  # tokens per view

  @nn.compact
  def __call__(self, x: Array, mask: Array) -> tuple[Array, None]:
    c = self.config
    block = lambda name: Block(c.block, c.query_block, c.dtype, c.attention, name=name)
    x = jnp.where(mask[..., None], block("global")(x, mask), 0.0)
    b, _, d = x.shape
    image_end = self.views * self.patches
    local = block("local")
    images = local(x[:, :image_end].reshape(b * self.views, self.patches, d))
    points = local(x[:, image_end:-1], mask[:, image_end:-1])
    x = jnp.concatenate([images.reshape(b, image_end, d), points, x[:, -1:]], 1)
    return jnp.where(mask[..., None], x, 0.0), None


class ScaleEmbedding(nn.Module):
  """log(scene scale) [B] -> [B, dim], times a zero-initialised per-channel gate."""
  dim: int

  @nn.compact
  def __call__(self, log_scale: Array) -> Array:
    h = nn.gelu(nn.Dense(self.dim, name="fc1")(log_scale[:, None]), approximate=False)
    gate = self.param("gate", nn.initializers.zeros, (self.dim,))
    return gate * nn.Dense(self.dim, name="fc2")(h)


class Trunk(nn.Module):
  config: TrunkConfig = TrunkConfig()

  @nn.compact
  def __call__(self, image_tokens: Array, point_tokens: Array, point_valid: Array,
               log_scale: Array, point_inputs: Array | None = None) -> TrunkOutput:
    """image_tokens [B, V, h, w, image_dim] (DINOv2, final-normed); point_tokens
    [B, T, point_dim] with point_valid [B, T]; log_scale [B] (log of the scene scale);
    point_inputs [B, T, C], if given, embedded by `point_input_embed` and added to the point
    tokens (Sonata's input features there: see DRSVPTConfig.point_tokens)."""
    c = self.config
    b, v, h, w, _ = image_tokens.shape
    t = point_tokens.shape[1]
    fused = layer_norm("fusion_norm")(image_tokens)
    proj = nn.Dense(c.dim, name="proj_embed")
    images = proj(fused.reshape(b, v * h * w, -1))
    images = images.at[:, :h * w].add(base_frame_embedding(c.dim))
    scale_token = self.param("scale_token", nn.initializers.truncated_normal(0.02),
                             (c.image_dim,))
    scale = jnp.broadcast_to(proj(scale_token), (b, 1, c.dim))
    points = nn.Dense(c.dim, name="point_proj")(layer_norm("point_norm")(point_tokens))
    points = points + ScaleEmbedding(c.dim, name="scale_embed")(log_scale)[:, None]
    if point_inputs is not None:
      points = points + nn.Dense(c.dim, name="point_input_embed")(point_inputs)
    mask = jnp.concatenate([jnp.ones((b, v * h * w), bool), point_valid,
                            jnp.ones((b, 1), bool)], 1)
    x = jnp.where(mask[..., None], jnp.concatenate([images, points, scale], 1), 0.0)

    pair = BlockPair
    if REMAT_POLICIES[c.remat] is not None:
      pair = nn.remat(BlockPair, policy=REMAT_POLICIES[c.remat], prevent_cse=False)
    norm = layer_norm("norm")
    n = v * h * w
    hooks = [fused]
    for k, length in enumerate(c.segments):
      pairs = nn.scan(pair, variable_axes={"params": 0}, split_rngs={"params": True},
                      in_axes=nn.broadcast, length=length, unroll=c.scan_unroll)
      x, _ = pairs(c, v, h * w, name=f"pairs_{k}")(x, mask)
      if k < len(c.segments) - 1:
        hooks.append(norm(x[:, :n]).reshape(b, v, h, w, c.dim))
    final = jnp.where(mask[..., None], norm(x), 0.0)
    hooks.append(final[:, :n].reshape(b, v, h, w, c.dim))
    return TrunkOutput(tuple(hooks), final[:, n:n + t], final[:, -1])
