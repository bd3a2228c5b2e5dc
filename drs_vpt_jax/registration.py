"""What a registration returns, from either mode: the poses and maps its pictures need, its
JSON record (pose.json), the one-line verdict `register` prints, and its pictures."""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np
from PIL import Image

from drs_vpt_jax import viz
from drs_vpt_jax.data.transforms import in_view
from drs_vpt_jax.evaluation.metrics import pose_errors


class Result(NamedTuple):
  """What the pictures need, from either mode (levels coarse to fine)."""
  image: np.ndarray  # uint8 [H, W, 3] the aligned image (view 0) at the solver's resolution
  K: np.ndarray  # [3, 3]
  voxels: np.ndarray  # [K, 3] scan-frame points the alignment projects
  T_init: np.ndarray  # [4, 4]
  T_final: np.ndarray  # [4, 4]
  T_levels: np.ndarray  # [L, 4, 4]
  failed: bool
  image_features: list  # [h, w, D] per level
  point_features: list  # [K, D] per level
  confidences: dict  # name -> [h, w] map
  verdict: dict | None = None  # the classical mode's self-check (calib/check.py)


def check_in_view(points: np.ndarray, T: np.ndarray, K: np.ndarray, image_hw: tuple[int, int],
                  pose: str) -> None:
  """ValueError when no point of the scan projects into the image under T (at `pose`)."""
  if not in_view(np.asarray(points, np.float64), T, K, image_hw).any():
    raise ValueError(f"the scan does not project into the image under {pose} (no point in front "
                     "of the camera and inside the image): check the intrinsics, the pose and "
                     "that the scan and the image overlap; nothing written")


def pose_record(result: Result, T_ref: np.ndarray | None) -> dict:
  """JSON-able poses (and errors against T_ref); ValueError on a non-finite pose."""
  for name in ("T_init", "T_final", "T_levels"):
    if not np.all(np.isfinite(getattr(result, name))):
      raise ValueError(f"the {name} pose is not finite; nothing written")
  record = {"T_cam0_scan": result.T_final.tolist(), "T_init": result.T_init.tolist(),
            "T_levels": result.T_levels.tolist(), "failed": bool(result.failed),
            "K_solver": result.K.tolist(), "image_hw_solver": list(result.image.shape[:2])}
  if result.verdict is not None:
    record["verdict"] = result.verdict
  if T_ref is not None:
    poses = np.stack([result.T_init, *result.T_levels, result.T_final])
    errors = pose_errors(poses, np.broadcast_to(T_ref, poses.shape))
    names = ["init"] + [f"level_{i}" for i in range(len(result.T_levels))] + ["result"]
    record["reference"] = T_ref.tolist()
    record["errors"] = {n: {"rot_deg": float(errors["rot_deg"][k]),
                            "trans_m": float(errors["trans_m"][k])} for k, n in enumerate(names)}
  return record


def verdict(record: dict) -> str:
  """One line for the terminal: registered or failed, and the errors against the reference."""
  text = "FAILED: the refinement's solve failed, pose.json holds the pose it kept" if (
      record["failed"]) else "registered"
  if "verdict" in record:  # the classical mode's self-check says why
    text = ("FAILED, " if record["failed"] else "") + record["verdict"]["reason"]
  errors = record.get("errors")
  if errors:
    last = list(errors)[-1]
    text += (f"; against the reference: start {errors['init']['rot_deg']:.2f} deg "
             f"{errors['init']['trans_m']:.3f} m -> {last} {errors[last]['rot_deg']:.2f} deg "
             f"{errors[last]['trans_m']:.3f} m")
  return text


# ----------------------------------------------------------------------------- pictures


def _upscaled(result: Result, min_width: int) -> Result:
  """The image enlarged by an integer factor to at least min_width pixels, K following."""
  f = max(1, -(-min_width // result.image.shape[1]))
  K = result.K.astype(np.float64).copy()
  K[:2, :2] *= f
  K[:2, 2] = (K[:2, 2] + 0.5) * f - 0.5
  return result._replace(image=np.repeat(np.repeat(result.image, f, 0), f, 1), K=K)


def overlay_panel(result: Result, min_width: int = 640) -> np.ndarray:
  """The scan by depth on the image before and after refinement (one depth range)."""
  result = _upscaled(result, min_width)
  hw = result.image.shape[:2]
  overlays, depth_range = [], None
  for T in (result.T_init, result.T_final):
    uv, z, valid = viz.project_scan(result.voxels, T, result.K, hw, 1e-3)
    if depth_range is None:
      depth_range = (float(np.percentile(z[valid], 2)), float(np.percentile(z[valid], 98))
                     ) if valid.any() else (0.0, 1.0)
    overlays.append(viz.overlay_points(result.image, uv, z, valid, radius=2,
                                       value_range=depth_range, depth=z))
  return viz.panel(overlays, ["scan by depth, before refinement", "after refinement"])


def write_pictures(out_dir: str, result: Result, T_ref: np.ndarray | None,
                   min_width: int = 640) -> list[str]:
  """overlay.png, similarity.png (a query point's feature similarity per level, ringed where
  it projects under T_ref, else the result), features.png (PCA of the image and projected point
  features per level), confidence.png in out_dir; the paths written."""
  paths = [viz.save_png(os.path.join(out_dir, "overlay.png"), overlay_panel(result, min_width))]
  result = _upscaled(result, min_width)
  hw = result.image.shape[:2]

  # The query: a scan point seen near the image centre under the reference (else final) pose.
  T_query = result.T_final if T_ref is None else T_ref
  uv, z, valid = viz.project_scan(result.voxels, T_query, result.K, hw, 1e-3)
  centre = np.array([hw[1] / 2, hw[0] / 2])
  score = np.where(valid, np.linalg.norm(uv - centre, axis=-1), np.inf)
  q = int(np.argmin(score))
  tiles, titles = [], []
  for i, (fmap, fpts) in enumerate(zip(result.image_features, result.point_features)):
    heat = viz.heatmap_rgb(viz.similarity_map(fmap, fpts[q]), hw, value_range=(-1.0, 1.0))
    tiles.append(viz.mark(heat, tuple(uv[q])) if valid[q] else heat)
    titles.append(f"level {i} ({fmap.shape[0]}x{fmap.shape[1]})")
  paths.append(viz.save_png(os.path.join(out_dir, "similarity.png"), viz.panel(tiles, titles)))

  tiles, titles = [], []
  uv, z, valid = viz.project_scan(result.voxels, result.T_final, result.K, hw, 1e-3)
  for i, (fmap, fpts) in enumerate(zip(result.image_features, result.point_features)):
    tiles.append(_resize(viz.feature_pca_rgb(fmap), hw))
    colours = viz.feature_pca_rgb(fpts)
    canvas = np.full(hw + (3,), 255, np.uint8)
    for (u, v), c in zip(uv[valid].astype(int), colours[valid]):
      canvas[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2] = c
    tiles.append(canvas)
    titles += [f"image features, level {i}", f"point features, level {i}"]
  paths.append(viz.save_png(os.path.join(out_dir, "features.png"), viz.panel(tiles, titles)))

  tiles = [viz.heatmap_rgb(m, hw) for m in result.confidences.values()]
  paths.append(viz.save_png(os.path.join(out_dir, "confidence.png"),
                            viz.panel(tiles, list(result.confidences))))
  return paths


def _resize(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
  return np.asarray(Image.fromarray(rgb).resize((hw[1], hw[0]), Image.NEAREST))
