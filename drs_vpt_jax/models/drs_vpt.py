"""The whole DRS-VPT model: encoders, trunk, heads, pyramids and the unrolled alignment.

    images [B, V, H, W, 3] (ImageNet-normalised)  -> DINOv2 (frozen)          -> image tokens
    scan (host dict, `ptv3_host.prepare.prepare_scan`, batched) -> Sonata     -> voxel features
    trunk(image tokens, point tokens = voxel features at token_voxel (or Sonata's inputs
          there, `point_tokens`), log scene scale)
    image heads: DPT (rays, depth, confidence, mask) and pose per view; scale from the token
    scan heads:  gated fusion per voxel -> X~^P + W^P; scan pose (Q^P, t~^P) from point tokens
    pyramids:    3 levels of D-d features + confidences for view 0 and for the voxels
    alignment:   T_cam0_scan from (Q^P, sg(s) t~^P), refined coarse to fine (align/refine.py)

The scan's K points are its level-0 voxels (the downsampled cloud P^ of the paper); the
alignment projects their scan-frame coordinates `coord_0` with view 0's intrinsics.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align.types import AlignConfig, PyramidLevel
from drs_vpt_jax.align.refine import RefineResult, initial_pose, refine
from drs_vpt_jax.align.solver import damping_from_logit
from drs_vpt_jax.models.heads.dpt import DPTConfig, DPTFeature, DPTRegressor, dense_adaptor
from drs_vpt_jax.models.heads.pose import PoseHead
from drs_vpt_jax.models.heads.pyramid import (ImagePyramid, PointPyramid, PyramidConfig,
                                              level_pixel_maps)
from drs_vpt_jax.models.heads.scale import ScaleHead
from drs_vpt_jax.models.heads.scan import GatedFusion, ScanHead
from drs_vpt_jax.models.attention import mesh_batch_axes
from drs_vpt_jax.models.ptv3 import PTv3Config, Sonata
from drs_vpt_jax.models.ptv3_host.prepare import prepare_batch
from drs_vpt_jax.models.trunk import Trunk, TrunkConfig
from drs_vpt_jax.models.vit import PATCH, VARIANTS, DinoV2, ViTConfig
from drs_vpt_jax.utils.config import replace_nested
from drs_vpt_jax.utils.tree import flat_shapes

Array = jax.Array
POINT_TOKENS = ("sonata", "input", "sonata+input")


@dataclasses.dataclass(frozen=True)
class DRSVPTConfig:
  encoder: ViTConfig = VARIANTS["L"]
  encoder_frozen: bool = True
  sonata: PTv3Config = PTv3Config()
  # Stop gradients at Sonata's output (keep the point encoder fixed). Its backward, the
  # scatter-adds of its neighbour and patch gathers, is two thirds of a CPU train step.
  sonata_frozen: bool = False
  trunk: TrunkConfig = TrunkConfig()
  dpt: DPTConfig = DPTConfig()
  pose_width: int = 784
  scale_width: int = 196
  fusion_dim: int = 768
  pyramid: PyramidConfig = PyramidConfig()
  align: AlignConfig = AlignConfig()
  learned_damping: bool = True  # PixLoc's per-level, per-parameter damping; else GN (0)
  # Stop gradients at the refinement's start (the head's pose T_init), so that L_reproj trains
  # the pyramids and damping only and the head learns from its own terms (as PixLoc, whose
  # start is given). Off in the paper's recipe; on for short budgets, where the unrolled
  # solver's gradient from a far-off start swamps the head's (benchmarks/RESULTS.md).
  detach_start: bool = False
  num_point_tokens: int = 5000  # host side: `prepare_scan(num_tokens=...)`
  # What the trunk's point tokens are made of: "sonata", Sonata's features at the token voxels
  # (the paper); "input", Sonata's input features there (coord / scene scale, normal) instead;
  # "sonata+input", both, the inputs through their own embedding. A frozen random Sonata keeps
  # the tokens' absolute positions poorly, and a pose head on its features does not generalise
  # from seen scans to new ones where one on the inputs does (benchmarks/head_probe.py).
  point_tokens: str = "sonata"
  token_order: str = "hilbert"
  dtype: Any = jnp.float32  # compute dtype of the encoder (see with_compute_dtype)
  query_block: int = 256  # the encoder's CPU attention blocking (models/attention.py)
  attention: str = "auto"  # the encoder's attention (models/attention.py)

  def __post_init__(self):
    if self.point_tokens not in POINT_TOKENS:
      raise ValueError(f"point_tokens must be one of {POINT_TOKENS}, got {self.point_tokens!r}")

  def with_attention(self, implementation: str) -> DRSVPTConfig:
    """Encoder, Sonata and trunk on one attention implementation (models/attention.py)."""
    return dataclasses.replace(
        self, attention=implementation,
        sonata=dataclasses.replace(self.sonata, attention=implementation),
        trunk=dataclasses.replace(self.trunk, attention=implementation))

  def with_compute_dtype(self, dtype: Any) -> DRSVPTConfig:
    """Encoder, Sonata and trunk computing in `dtype` (params, norms, heads stay float32)."""
    return dataclasses.replace(self, dtype=dtype,
                               sonata=dataclasses.replace(self.sonata, dtype=dtype),
                               trunk=dataclasses.replace(self.trunk, dtype=dtype))


def for_cost_analysis(config: DRSVPTConfig) -> DRSVPTConfig:
  """The same function without loops or custom calls, whose FLOPs XLA's cost analysis would
  count once or not at all: XLA's unblocked attention everywhere (not the blocked, fused CPU,
  or TPU kernels), the trunk's scans unrolled and Sonata's xCPE in its dense form
  (`sparse_conv.cpe_flops` counts what the CPU kernel does)."""
  config = config.with_attention("xla")
  return dataclasses.replace(
      config, sonata=dataclasses.replace(config.sonata, sparse_cpe=False),
      trunk=dataclasses.replace(config.trunk, scan_unroll=True))


PRESETS = {
    # The paper: ViT-L/14, Sonata, the 24-block MapAnything V1 trunk, 5,000 point tokens.
    "full": DRSVPTConfig(),
    # CPU development: same structure, small widths; forward + backward in seconds.
    "tiny": DRSVPTConfig(
        encoder=ViTConfig(64, 2, 2, 128),
        sonata=PTv3Config(channels=(16, 16, 32, 32, 32), depths=(1, 1, 1, 1, 1),
                          heads=(1, 1, 2, 2, 2), drop_path=0.0, out_dim=64),
        trunk=TrunkConfig(dim=64, depth=6, heads=2, image_dim=64, point_dim=64, taps=(1, 3)),
        dpt=DPTConfig(layer_dims=(16, 16, 32, 32), feature_dim=32, regressor_dim=16),
        pose_width=32, scale_width=16, fusion_dim=64,
        pyramid=PyramidConfig(dim=24, image_channels=(32, 16, 16), point_width=32),
        num_point_tokens=128),
}


def preset(name: str, overrides: dict | None = None) -> DRSVPTConfig:
  """A preset, optionally with nested overrides ({"trunk": {"remat": "dots"}, ...})."""
  if name not in PRESETS:
    raise ValueError(f"unknown model preset {name!r}; expected one of {sorted(PRESETS)}")
  return replace_nested(PRESETS[name], overrides or {})


class ViewOutputs(NamedTuple):
  """Per view i, in the frame of view 0, up to scale (multiply by s for metres)."""
  quat: Array  # [B, V, 4] Q_i, camera-to-view-0 rotation (x, y, z, w)
  t_tilde: Array  # [B, V, 3] t~_i
  rays: Array  # [B, V, H, W, 3] R_i, unit, camera frame
  depth: Array  # [B, V, H, W] D~_i along the ray
  confidence: Array  # [B, V, H, W] W^X_i >= 1
  mask_logit: Array  # [B, V, H, W] non-ambiguous mask logit
  local_points: Array  # [B, V, H, W, 3] L~_i = D~_i R_i
  world_points: Array  # [B, V, H, W, 3] X~_i = R(Q_i) L~_i + t~_i


class ScanOutputs(NamedTuple):
  points_tilde: Array  # [B, K, 3] X~^P, voxels transformed into view 0, up to scale
  confidence: Array  # [B, K] W^P >= 1
  quat: Array  # [B, 4] Q^P
  t_tilde: Array  # [B, 3] t~^P
  valid: Array  # [B, K] real (not padded) voxels


class Pyramids(NamedTuple):
  """Alignment features, coarse to fine (lists of L levels)."""
  image_features: list[Array]  # F_I^(l) [B, h_l, w_l, D] of view 0
  image_weights: list[Array]  # W_I^(l) [B, h_l, w_l] in (0, 1)
  point_features: list[Array]  # F_P^(l) [B, K, D]
  point_weights: list[Array]  # W_P^(l) [B, K] in (0, 1), zero on padding


class DRSVPTOutput(NamedTuple):
  scale: Array  # [B] s, metric
  views: ViewOutputs
  scan: ScanOutputs
  pyramids: Pyramids
  T_init: Array  # [B, 4, 4] T_cam0_scan from (Q^P, sg(s) t~^P)
  alignment: RefineResult | None  # T_cam_scan after each level; None if not aligned

  @property
  def T_cam0_scan(self) -> Array:
    return self.T_init if self.alignment is None else self.alignment.T_cam_scan

  @property
  def metric_world_points(self) -> Array:
    return self.scale[:, None, None, None, None] * self.views.world_points


def example_inputs(config: DRSVPTConfig, batch: int = 1, views: int = 1,
                   image_hw: tuple[int, int] = (28, 28), num_points: int = 64, seed: int = 0
                   ) -> tuple[Array, Array, dict[str, Array]]:
  """Random (images, intrinsics, scan) of the given sizes, e.g. for init or eval_shape."""
  rng = np.random.default_rng(seed)
  h, w = image_hw
  images = jnp.asarray(rng.normal(size=(batch, views, h, w, 3)), jnp.float32)
  K = jnp.broadcast_to(geo.intrinsics(float(w), float(w), w / 2, h / 2), (batch, views, 3, 3))
  points = [rng.uniform(-2.0, 2.0, (num_points, 3)) + np.array([0.0, 0.0, 4.0])
            for _ in range(batch)]
  scan = prepare_batch(points, num_tokens=config.num_point_tokens, token_order=config.token_order,
                       grid_size=0.01, normals=np.tile([0.0, 0.0, 1.0], (num_points, 1)))
  return images, K, jax.tree.map(jnp.asarray, scan)


def init_params(config: DRSVPTConfig, rng: Array) -> dict:
  """Fresh params (shapes do not depend on the input sizes); abstract under `jax.eval_shape`.

  The program is the initialisers' random number generation (the forward it traces is dead
  code): compiled without LLVM's optimisations, which halves its compile time (tiny preset on
  CPU: 25 -> 12 s) for values within 1 ulp of the optimised build's.
  """
  init = jax.jit(lambda r: DRSVPT(config).init(r, *example_inputs(config), align=False))
  if isinstance(rng, jax.core.Tracer):
    return init(rng)
  return init.lower(rng).compile({"xla_backend_optimization_level": 0})(rng)


def abstract_params(config: DRSVPTConfig) -> dict:
  """The params' tree of jax.ShapeDtypeStruct, nothing allocated; a fresh tree on each call,
  of one cached trace per config: tracing the model's init is seconds (tiny preset) to 13 s
  (full) on a CPU, and the converters, the checkpoint restores and the ahead-of-time compiles
  of one process ask for the same tree."""
  return jax.tree.map(lambda x: x, _traced_params(config))


@functools.cache
def _traced_params(config: DRSVPTConfig) -> dict:
  return jax.eval_shape(lambda: init_params(config, jax.random.key(0)))["params"]


def param_shapes(config: DRSVPTConfig) -> dict[tuple[str, ...], tuple[int, ...]]:
  """{path: shape} of every param, without allocating any."""
  return flat_shapes(abstract_params(config))


def gather_rows(x: Array, index: Array) -> Array:
  """x [B, N, C] at index [B, M] -> [B, M, C]; index N (the sentinel) gives a zero row."""
  padded = jnp.pad(x, ((0, 0), (0, 1), (0, 0)))
  return jnp.take_along_axis(padded, index[..., None], axis=1)


def compose_point_maps(quat: Array, t_tilde: Array, rays: Array, depth: Array
                       ) -> tuple[Array, Array]:
  """L~ = D~ R and X~ = R(Q) L~ + t~ per view: ([B, V, H, W, 3], [B, V, H, W, 3])."""
  local = depth[..., None] * rays
  R = geo.quat_to_matrix(quat)  # [B, V, 3, 3]
  world = jnp.einsum("bvij,bvhwj->bvhwi", R, local, precision=jax.lax.Precision.HIGHEST)
  return local, world + t_tilde[:, :, None, None]


def refinement_start(T_init: Array, T_start: Array | None, use_start: Array | None,
                     detach: bool) -> Array:
  """The refinement's start [B, 4, 4]: the head's T_init (without its gradient if `detach`),
  or T_start [B, 4, 4] where use_start [B] (everywhere if None)."""
  start = jax.lax.stop_gradient(T_init) if detach else T_init
  if T_start is None:
    return start
  return T_start if use_start is None else jnp.where(use_start[:, None, None], T_start, start)


class DRSVPT(nn.Module):
  config: DRSVPTConfig = DRSVPTConfig()

  def _encode_images(self, images: Array) -> Array:
    c = self.config
    b, v = images.shape[:2]
    tokens, _ = DinoV2(c.encoder, c.encoder_frozen, c.query_block, c.dtype, c.attention,
                       name="encoder")(
        images.reshape((b * v,) + images.shape[2:]))
    return tokens.reshape((b, v) + tokens.shape[1:])

  def _encode_scan(self, scan: dict[str, Array], deterministic: bool) -> Array:
    # One cloud per Sonata call; under a mesh the vmapped batch axis keeps its sharding, so
    # the per-cloud kernels (attention's shard_map) see one example per device.
    run = nn.vmap(lambda m, f, s: m(f, s, deterministic)[0], variable_axes={"params": None},
                  split_rngs={"params": False, "dropout": True},
                  spmd_axis_name=mesh_batch_axes(scan["feat"].shape[0]) or None)
    features = run(Sonata(self.config.sonata, name="sonata"), scan["feat"], scan)
    return jax.lax.stop_gradient(features) if self.config.sonata_frozen else features

  def _image_heads(self, hooks: tuple[Array, ...], image_hw: tuple[int, int]):
    c = self.config
    b, v, h, w = hooks[0].shape[:4]
    flat = [x.reshape((b * v,) + x.shape[2:]) for x in hooks]
    paths = DPTFeature(c.dpt, name="dense_head")(flat)
    raw = DPTRegressor(c.dpt, name="dense_regressor")(paths.p1, image_hw)
    dense = dense_adaptor(raw.reshape((b, v) + raw.shape[1:]))
    quat, t = PoseHead(c.pose_width, name="pose_head")(flat[-1].reshape(b * v, h * w, -1))
    quat, t = quat.reshape(b, v, 4), t.reshape(b, v, 3)
    local, world = compose_point_maps(quat, t, dense.rays, dense.depth)
    views = ViewOutputs(quat, t, dense.rays, dense.depth, dense.confidence, dense.mask_logit,
                        local, world)
    view0 = [p.reshape((b, v) + p.shape[1:])[:, 0] for p in (paths.p3, paths.p2, paths.p1)]
    return views, ImagePyramid(c.pyramid, name="image_pyramid")(view0)

  @nn.compact
  def __call__(self, images: Array, intrinsics: Array, scan: dict[str, Array],
               align: bool = True, deterministic: bool = True, T_start: Array | None = None,
               use_start: Array | None = None) -> DRSVPTOutput:
    """images [B, V, H, W, 3] normalised; intrinsics [B, V, 3, 3] at (H, W); scan: batched
    `prepare_scan` dict (one bucket). align: run the unrolled refinement, from the head's pose
    T_init (the paper) or, where use_start [B] (default: everywhere), from T_start [B, 4, 4]."""
    c = self.config
    image_hw = images.shape[2:4]
    voxel_features = self._encode_scan(scan, deterministic)  # [B, N_0, point_dim]
    sonata_tokens, input_tokens = (gather_rows(x, scan["token_voxel"])
                                   for x in (voxel_features, scan["feat"]))
    point_tokens, point_inputs = {"sonata": (sonata_tokens, None),
                                  "input": (input_tokens, None),
                                  "sonata+input": (sonata_tokens, input_tokens)}[c.point_tokens]
    trunk = Trunk(c.trunk, name="trunk")(self._encode_images(images), point_tokens,
                                         scan["token_valid"], scan["log_scale"], point_inputs)
    views, (image_features, image_weights) = self._image_heads(trunk.image_hooks, image_hw)
    scale = ScaleHead(c.scale_width, name="scale_head")(trunk.scale_token)

    valid = scan["valid_0"]
    context = gather_rows(trunk.points, scan["voxel_token"])
    fused = jnp.where(valid[..., None],
                      GatedFusion(c.fusion_dim, name="fusion")(context, voxel_features), 0.0)
    points_tilde, confidence = ScanHead(name="scan_head")(fused)
    scan_quat, scan_t = PoseHead(c.pose_width, name="scan_pose_head")(
        trunk.points, scan["token_valid"])
    scan_out = ScanOutputs(points_tilde, confidence, scan_quat, scan_t, valid)
    point_features, point_weights = PointPyramid(c.pyramid, name="point_pyramid")(fused)
    point_weights = [w * valid for w in point_weights]
    pyramids = Pyramids(image_features, image_weights, point_features, point_weights)

    T_init = initial_pose(scan_quat, scan_t, scale)
    damping = self._damping()
    alignment = None
    if align:
      levels = [PyramidLevel(*x) for x in zip(point_features, point_weights, image_features,
                                              image_weights)]
      grid_hw = (image_hw[0] // PATCH, image_hw[1] // PATCH)
      start = refinement_start(T_init, T_start, use_start, c.detach_start)
      alignment = refine(start, scan["coord_0"], levels, intrinsics[:, 0], image_hw, c.align,
                         damping, level_pixel_maps(grid_hw, c.pyramid.levels, PATCH))
    return DRSVPTOutput(scale, views, scan_out, pyramids, T_init, alignment)

  def _damping(self) -> Array | float:
    if not self.config.learned_damping:
      return 0.0
    theta = self.param("damping_logit", nn.initializers.zeros, (self.config.pyramid.levels, 6))
    return damping_from_logit(theta)
