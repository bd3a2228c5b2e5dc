"""What a registration returns, from either mode: the poses and maps its pictures need, its
JSON record (pose.json) and the one-line verdict `register` prints."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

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
