"""MapAnything V1's DPT dense head (CroCo/DUSt3R-style), channel-last, in float32.

Reference note mapanything.md 2.1. Hooks (all [N, h, w, C], N = batch x views): the fused
encoder tokens (1024) and the trunk's normed taps and final output (768 each).
  reassemble  level 1: 1x1 -> ConvTranspose x4 -> 3x3 (no bias)        4h x 4w
              level 2: 1x1 -> ConvTranspose x2 -> 3x3 (no bias)        2h x 2w
              level 3: 1x1 -> 3x3 (no bias)                             h x w
              level 4: 1x1 -> 3x3 stride 2, pad 1 -> 3x3 (no bias)     ceil(h/2) x ceil(w/2)
  fusion      refinenet4(level 4) cropped to h x w, then refinenet3..1 with the levels as
              skips: out_conv(up2x(RCU2(path + RCU1(skip)))), bilinear align_corners=True
  regressor   3x3 -> resize to (H, W) -> 3x3 -> ReLU -> 1x1 to 6 channels
  adaptor     unit rays (3), depth = exp (1), confidence = 1 + exp (1), mask logit (1)
No activation in the reassemble stage. Every 3x3 conv pads 1 explicitly: Flax's "SAME" pads
(0, 1) for stride 2 on even sizes, PyTorch pads (1, 1).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from drs_vpt_jax.models.heads.resample import PatchUpsample, resize_align_corners

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class DPTConfig:
  layer_dims: tuple[int, int, int, int] = (96, 192, 384, 768)
  feature_dim: int = 256
  regressor_dim: int = 128
  outputs: int = 6


def conv(features: int, kernel: int, name: str, stride: int = 1, bias: bool = True) -> nn.Conv:
  """PyTorch Conv2d(kernel, stride, padding = kernel // 2)."""
  p = kernel // 2
  return nn.Conv(features, (kernel, kernel), strides=stride, padding=((p, p), (p, p)),
                 use_bias=bias, name=name)


class ResidualConvUnit(nn.Module):
  """x + conv2(ReLU(conv1(ReLU(x)))), 3x3 convs with bias."""

  @nn.compact
  def __call__(self, x: Array) -> Array:
    c = x.shape[-1]
    y = conv(c, 3, "conv1")(nn.relu(x))
    return x + conv(c, 3, "conv2")(nn.relu(y))


class FusionBlock(nn.Module):
  """out_conv(up2x(RCU2(x + RCU1(skip)))); refinenet4 has no skip and no RCU1."""
  with_skip: bool = True

  @nn.compact
  def __call__(self, x: Array, skip: Array | None = None) -> Array:
    if self.with_skip:
      x = x + ResidualConvUnit(name="rcu1")(skip)
    x = ResidualConvUnit(name="rcu2")(x)
    x = resize_align_corners(x, (2 * x.shape[1], 2 * x.shape[2]))
    return conv(x.shape[-1], 1, "out_conv")(x)


class DPTPaths(NamedTuple):
  """Fusion outputs, coarse to fine: [N, h, w, F], [N, 2h, 2w, F], [N, 4h, 4w, F], [N, 8h, 8w, F]."""
  p4: Array
  p3: Array
  p2: Array
  p1: Array


class DPTFeature(nn.Module):
  config: DPTConfig = DPTConfig()

  @nn.compact
  def __call__(self, hooks: Sequence[Array]) -> DPTPaths:
    c = self.config
    h, w = hooks[0].shape[1:3]
    levels = []
    for i, (x, dim) in enumerate(zip(hooks, c.layer_dims)):
      x = conv(dim, 1, f"proj_{i}")(x)
      if i < 2:
        x = PatchUpsample(dim, 4 // (i + 1), name=f"resample_{i}")(x)
      elif i == 3:
        x = conv(dim, 3, f"resample_{i}", stride=2)(x)
      levels.append(conv(c.feature_dim, 3, f"layer_rn_{i}", bias=False)(x))
    p4 = FusionBlock(False, name="refinenet4")(levels[3])[:, :h, :w]
    p3 = FusionBlock(name="refinenet3")(p4, levels[2])
    p2 = FusionBlock(name="refinenet2")(p3, levels[1])
    p1 = FusionBlock(name="refinenet1")(p2, levels[0])
    return DPTPaths(p4, p3, p2, p1)


class DPTRegressor(nn.Module):
  """Path 1 [N, 8h, 8w, F] -> raw outputs [N, H, W, outputs] at image size."""
  config: DPTConfig = DPTConfig()

  @nn.compact
  def __call__(self, path1: Array, image_hw: tuple[int, int]) -> Array:
    c = self.config
    x = conv(c.regressor_dim, 3, "conv1")(path1)
    x = resize_align_corners(x, image_hw)
    x = nn.relu(conv(c.regressor_dim, 3, "conv2")(x))
    return conv(c.outputs, 1, "conv3")(x)


class DenseOutputs(NamedTuple):
  rays: Array  # [..., H, W, 3] unit ray directions (camera frame)
  depth: Array  # [..., H, W] up-to-scale depth along the ray
  confidence: Array  # [..., H, W] >= 1
  mask_logit: Array  # [..., H, W] non-ambiguous mask logit


def dense_adaptor(raw: Array) -> DenseOutputs:
  """MapAnything's "raydirs+depth+confidence+mask" adaptor on raw [..., 6]."""
  rays = raw[..., :3] / jnp.maximum(jnp.linalg.norm(raw[..., :3], axis=-1, keepdims=True), 1e-8)
  return DenseOutputs(rays, jnp.exp(raw[..., 3]), 1.0 + jnp.exp(raw[..., 4]), raw[..., 5])
