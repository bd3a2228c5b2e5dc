r"""A checkpoint on the shared real KITTI frames: raw scans in the Velodyne's frame, no pose.

  python benchmarks/kitti_frames.py --checkpoint out/train_synthetic
      [--frames ../shared/realdata/kitti_object ../shared/realdata/kitti_object_more]

Per frame (image_2, velodyne, calib of each KITTI object `training/` folder): the learned
registration's head and refined poses against the calibration (geodesic rotation, translation
at the LiDAR origin), next to two references that need no image: the synthetic KITTI mount
(data/synthetic.RIGS, what a model that learnt only the rig would answer) and the identity.
Prints JSON: per frame and the median and worst case per folder.
"""

from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np


def pose_errors(T: np.ndarray, T_ref: np.ndarray) -> dict[str, float]:
  """Geodesic rotation error (deg) and |t - t_ref| (m, at the LiDAR origin's image)."""
  from drs_vpt_jax.evaluation.metrics import geodesic_deg  # noqa: PLC0415
  return {"rot_deg": float(geodesic_deg(T[:3, :3] @ T_ref[:3, :3].T)),
          "trans_m": float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3]))}


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--checkpoint", default="out/train_synthetic")
  parser.add_argument("--frames", nargs="+", default=["../shared/realdata/kitti_object",
                                                       "../shared/realdata/kitti_object_more"])
  args = parser.parse_args()

  from drs_vpt_jax.data.io import read_image, read_scan  # noqa: PLC0415
  from drs_vpt_jax.data.readers.kitti import read_calibration  # noqa: PLC0415
  from drs_vpt_jax.data.synthetic import RIGS  # noqa: PLC0415
  from drs_vpt_jax.registrar import Registrar  # noqa: PLC0415

  registrar = Registrar.from_checkpoint(args.checkpoint)
  mount = np.eye(4)
  mount[:3, :3], mount[:3, 3] = (np.asarray(x) for x in RIGS["kitti"])
  result = {"checkpoint": args.checkpoint, "folders": {}}
  for folder in args.frames:
    rows = {}
    for calib in sorted(glob.glob(os.path.join(folder, "training", "calib", "*.txt"))):
      frame = os.path.splitext(os.path.basename(calib))[0]
      K, T_ref = read_calibration(calib, 2)
      image = read_image(os.path.join(folder, "training", "image_2", f"{frame}.png"), "image")
      scan, _ = read_scan(os.path.join(folder, "training", "velodyne", f"{frame}.bin"), "scan")
      r = registrar.register(image[None], K[None], scan)
      rows[frame] = {"head": pose_errors(r.T_init, T_ref),
                     "refined": pose_errors(r.T_cam0_scan, T_ref),
                     "synthetic_mount": pose_errors(mount, T_ref),
                     "identity": pose_errors(np.eye(4), T_ref), "failed": r.failed}
    if not rows:
      raise SystemExit(f"kitti_frames: no training/calib/*.txt in {folder}")
    summary = {pose: {f"{m}_{stat}": float(f(np.array([row[pose][m] for row in rows.values()])))
                      for m in ("rot_deg", "trans_m")
                      for stat, f in (("median", np.median), ("max", np.max))}
               for pose in ("head", "refined", "synthetic_mount", "identity")}
    result["folders"][folder] = {"frames": rows, "summary": summary}
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
