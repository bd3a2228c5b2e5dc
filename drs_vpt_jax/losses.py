"""The training objective of DRS-VPT (paper, "Training Loss Formulation").

    L_total = 10 L_pointmap + L_rays + L_rot + L_translation + L_depth + L_lpm + L_scale + L_reproj

Ground truth comes from the batch (data/pipeline.py): z-depth maps with their K give the rays,
depth along the ray, local and (through T_cam0_cami) world point maps in the frame of view 0;
the scan's voxels through T_cam0_scan give the cloud's point map. Choices the paper leaves open:
  - scene scale (MapAnything's "avg_dis"): z = mean distance from camera 0 of every valid point,
    the image pixels with depth and the scan's voxels together (so data without depth maps,
    such as KITTI, still has a scale); z~ is the same over the predictions at the same points;
  - each term is a mean over the valid pixels / points of a view (rays: all pixels), summed over
    views, then averaged over the batch; the scan pose (Q^P, t~^P) joins the rotation and
    translation terms as one more "view" (weighted by `scan_pose_weight`, 1 in the paper);
  - the criterion on a residual vector r is the paper's ||r||_2 ("l2"), or MapAnything V1's
    Barron loss 3 ((|r / c|^2 / 1.5 + 1)^(1/4) - 1) with c = 0.05 ("barron");
  - the confidence term C err - alpha log C uses alpha = 0.2 (MapAnything), for the image point
    maps and the cloud's points alike;
  - L_scale = |log1p(z) - log1p(s sg(z~))|, only for samples with is_metric;
  - L_reproj is align/loss.py's (PixLoc's form) on the voxels, per level.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align.loss import ReprojectionLossConfig, reprojection_loss

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class LossConfig:
  criterion: str = "l2"  # "l2" (paper) or "barron" (MapAnything V1)
  barron_scale: float = 0.05
  confidence_alpha: float = 0.2
  pointmap_weight: float = 10.0
  reproj_weight: float = 1.0
  # The scan pose's share of L_rot and L_translation (1: the paper, one more "view").
  scan_pose_weight: float = 1.0
  reprojection: ReprojectionLossConfig = ReprojectionLossConfig()

  def __post_init__(self):
    if self.criterion not in ("l2", "barron"):
      raise ValueError(f"criterion must be 'l2' or 'barron', got {self.criterion!r}")


def criterion(residual: Array, config: LossConfig) -> Array:
  """Per-element loss of residual vectors [..., C] -> [...]."""
  sq = jnp.sum(residual**2, -1)
  if config.criterion == "barron":
    return 3.0 * ((sq / config.barron_scale**2 / 1.5 + 1.0)**0.25 - 1.0)
  return jnp.sqrt(sq + 1e-12)  # smooth at 0, ~1e-6 off |r| elsewhere


def f_log(x: Array) -> Array:
  """x / |x| log(1 + |x|) over the last axis."""
  norm = jnp.sqrt(jnp.sum(x**2, -1, keepdims=True) + 1e-16)
  return x / norm * jnp.log1p(norm)


def masked_mean(x: Array, mask: Array, axes) -> Array:
  mask = mask.astype(x.dtype)
  return jnp.sum(x * mask, axes) / jnp.maximum(jnp.sum(mask, axes), 1.0)


class GroundTruth:
  """Ground-truth geometry of a batch, in the frame of view 0 (arrays [B, V, H, W, ...])."""

  def __init__(self, batch: dict):
    K = batch["intrinsics"]
    depth = batch["depth"]
    h, w = depth.shape[-2:]
    uv = geo.pixel_grid(h, w).reshape(h, w, 2)  # (u, v) per pixel
    fx, fy = K[..., 0, 0][..., None, None], K[..., 1, 1][..., None, None]
    cx, cy = K[..., 0, 2][..., None, None], K[..., 1, 2][..., None, None]
    ray = jnp.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy, jnp.ones_like(depth)], -1)
    self.rays = ray / jnp.linalg.norm(ray, axis=-1, keepdims=True)
    self.valid = (depth > 0) & batch["has_depth"][:, None, None, None]
    self.local = depth[..., None] * ray
    self.depth = depth * jnp.linalg.norm(ray, axis=-1)  # along the ray
    T = batch["T_cam0_cami"]
    self.world = jnp.einsum("bvij,bvhwj->bvhwi", T[..., :3, :3], self.local,
                            precision=jax.lax.Precision.HIGHEST) + T[..., None, None, :3, 3]
    self.quat = geo.matrix_to_quat(T[..., :3, :3])
    self.t = T[..., :3, 3]
    scan = batch["scan"]
    self.scan_valid = scan["valid_0"]
    self.scan_points = geo.transform(batch["T_cam0_scan"], scan["coord_0"])
    self.scan_quat = geo.matrix_to_quat(batch["T_cam0_scan"][:, :3, :3])
    self.scan_t = batch["T_cam0_scan"][:, :3, 3]
    self.is_metric = batch["is_metric"]


def scene_scale(world: Array, valid: Array, scan_points: Array, scan_valid: Array) -> Array:
  """Mean distance from camera 0 of the valid pixels and scan points: [B]."""
  dist = lambda x: jnp.sqrt(jnp.sum(x**2, -1) + 1e-16)
  total = (jnp.sum(jnp.where(valid, dist(world), 0.0), (1, 2, 3))
           + jnp.sum(jnp.where(scan_valid, dist(scan_points), 0.0), 1))
  count = jnp.sum(valid, (1, 2, 3)) + jnp.sum(scan_valid, 1)
  return jnp.maximum(total / jnp.maximum(count, 1), 1e-8)


def pose_terms(quat: Array, t_tilde: Array, quat_gt: Array, t_gt: Array, z_pred: Array,
               z: Array, config: LossConfig) -> tuple[Array, Array]:
  """L_rot and L_translation of poses [B, ...]: quat [B, ..., 4] against quat_gt (either sign),
  t_tilde [B, ..., 3] / z_pred [B] against the metric t_gt / z [B]."""
  norm = lambda x, scale: x / scale.reshape((-1,) + (1,) * (x.ndim - 1))
  rot = jnp.minimum(criterion(quat - quat_gt, config), criterion(quat + quat_gt, config))
  return rot, criterion(norm(t_tilde, z_pred) - norm(t_gt, z), config)


def geometry_losses(out, gt: GroundTruth, config: LossConfig) -> dict[str, Array]:
  """Every term but L_reproj, each [B]."""
  v, s = out.views, out.scan
  z = scene_scale(gt.world, gt.valid, gt.scan_points, gt.scan_valid)
  z_pred = scene_scale(v.world_points, gt.valid, s.points_tilde, gt.scan_valid)
  norm = lambda x, scale: x / scale.reshape((-1,) + (1,) * (x.ndim - 1))
  per_view = lambda err, mask: jnp.sum(masked_mean(err, mask, (2, 3)), 1)  # [B, V, H, W] -> [B]
  rays = jnp.sum(jnp.mean(criterion(v.rays - gt.rays, config), (2, 3)), 1)
  cat = lambda view, scan: jnp.concatenate([view, scan[:, None]], 1)
  weight = jnp.asarray([1.0] * v.quat.shape[1] + [config.scan_pose_weight])
  rot, translation = pose_terms(cat(v.quat, s.quat), cat(v.t_tilde, s.t_tilde),
                                cat(gt.quat, gt.scan_quat), cat(gt.t, gt.scan_t), z_pred, z,
                                config)
  rot, translation = jnp.sum(weight * rot, 1), jnp.sum(weight * translation, 1)
  depth_err = criterion(f_log(norm(v.depth, z_pred)[..., None]) - f_log(norm(gt.depth, z)[..., None]),
                        config)
  lpm_err = criterion(f_log(norm(v.local_points, z_pred)) - f_log(norm(gt.local, z)), config)
  world_err = criterion(f_log(norm(v.world_points, z_pred)) - f_log(norm(gt.world, z)), config)
  a = config.confidence_alpha
  pointmap = per_view(v.confidence * world_err - a * jnp.log(v.confidence), gt.valid)
  scan_err = criterion(f_log(norm(s.points_tilde, z_pred)) - f_log(norm(gt.scan_points, z)),
                       config)
  pointmap += masked_mean(s.confidence * scan_err - a * jnp.log(s.confidence), gt.scan_valid, 1)
  z_metric = out.scale * jax.lax.stop_gradient(z_pred)
  scale = jnp.where(gt.is_metric, jnp.abs(jnp.log1p(z) - jnp.log1p(z_metric)), 0.0)
  return {"pointmap": pointmap, "rays": rays, "rot": rot, "translation": translation,
          "depth": per_view(depth_err, gt.valid), "lpm": per_view(lpm_err, gt.valid),
          "scale": scale, "scene_scale": jax.lax.stop_gradient(z)}


def reprojection(out, batch: dict, config: LossConfig) -> tuple[Array, Array]:
  """L_reproj [B] and the clamped error per level [L, B] (pixels)."""
  image_hw = batch["images"].shape[2:4]
  strides = tuple(image_hw[0] / f.shape[1] for f in out.pyramids.image_features)
  scan = batch["scan"]
  return reprojection_loss(batch["T_cam0_scan"], out.alignment.T_levels, out.alignment.T_start,
                           scan["coord_0"], scan["valid_0"], batch["intrinsics"][:, 0], image_hw,
                           strides, config.reprojection)


@jax.named_scope("loss")
def total_loss(out, batch: dict, config: LossConfig = LossConfig()) -> tuple[Array, dict]:
  """(L_total averaged over the batch, {term: batch mean}) for a model output with alignment."""
  terms = geometry_losses(out, GroundTruth(batch), config)
  reproj, level_errors = reprojection(out, batch, config)
  terms["reproj"] = reproj
  total = (config.pointmap_weight * terms["pointmap"] + terms["rays"] + terms["rot"]
           + terms["translation"] + terms["depth"] + terms["lpm"] + terms["scale"]
           + config.reproj_weight * reproj)
  metrics = {k: jnp.mean(x) for k, x in terms.items()}
  metrics |= {f"reproj_px_level_{i}": jnp.mean(e) for i, e in enumerate(level_errors)}
  return jnp.mean(total), metrics
