r"""The refinement's basin of convergence and its fixed point, for a trained checkpoint.

  python benchmarks/basin.py --checkpoint out/train_synthetic [--scenes 64]
      [--rot_deg 1,2,5,10,20] [--trans_m 0.1,0.25,0.5,1.0] [--classical_scenes 16]
      [--out out/train_synthetic/basin]

On the checkpoint's held-out scenes (its training config's first eval source, the batches its
evaluation saw), each refinement starts at the truth moved on the left (camera frame) by a
rotation of each size about a random axis and a translation of each length in a random
direction, and succeeds when it ends within 2 deg / 0.2 m. Methods on the same starts:
  - learned: DRS-VPT's unrolled refinement on its own pyramids (the finest level);
  - classical: the edge-feature mode (calib/) on the first `classical_scenes`;
  - none: the start itself.
Also the fixed point: started at the truth, the median drift after the finest level. Writes
basin.json and basin.png (PixLoc-style success curves) into --out, prints the JSON.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

SUCCESS = {"rot_deg": 2.0, "trans_m": 0.2}


def start_poses(T_gt: np.ndarray, rot_deg: float, trans_m: float, rng: np.random.Generator
                ) -> np.ndarray:
  """T_gt [B, 4, 4] moved on the left by rot_deg about random axes and trans_m in random
  directions."""
  from scipy.spatial.transform import Rotation  # noqa: PLC0415
  b = len(T_gt)
  unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)
  delta = np.tile(np.eye(4), (b, 1, 1))
  delta[:, :3, :3] = Rotation.from_rotvec(unit(rng.normal(size=(b, 3))) * np.deg2rad(rot_deg)
                                          ).as_matrix()
  delta[:, :3, 3] = unit(rng.normal(size=(b, 3))) * trans_m
  return (delta @ np.asarray(T_gt, np.float64)).astype(np.float32)


def errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(rotation deg, translation m) [B] of poses T against T_gt, as the training evaluation
  (geo.pose_error): geodesic angle of R R_gt^T and |t - t_gt|."""
  from drs_vpt_jax.evaluation.metrics import geodesic_deg  # noqa: PLC0415
  dR = np.einsum("bij,bkj->bik", T[:, :3, :3], T_gt[:, :3, :3])
  return geodesic_deg(dR), np.linalg.norm(T[:, :3, 3] - T_gt[:, :3, 3], axis=-1)


def classical_refine(batch: dict, T_start: np.ndarray, e: int) -> np.ndarray:
  """The classical mode from T_start [4, 4] for element e, its scan moved to the unperturbed
  sensor frame first (ranges are measured from the scan origin)."""
  from drs_vpt_jax.calib.solve import Frame, calibrate  # noqa: PLC0415
  M = np.linalg.inv(batch["T_cam0_scan_prior"][e]) @ batch["T_cam0_scan"][e]  # scan -> sensor
  points = batch["points"][e][batch["point_mask"][e]] @ M[:3, :3].T + M[:3, 3]
  result = calibrate([Frame(batch["images"][e, 0], batch["intrinsics"][e, 0], points,
                             T_start @ np.linalg.inv(M))])
  return result.T_cam_scan[0] @ M


def load(checkpoint: str):
  """(training config, model, params) of a workdir's latest checkpoint."""
  import ml_collections  # noqa: PLC0415

  from drs_vpt_jax.checkpoint import Checkpointer  # noqa: PLC0415
  from drs_vpt_jax.models import drs_vpt  # noqa: PLC0415
  ckpt = Checkpointer(checkpoint, async_save=False)
  try:
    step, cfg = ckpt.read_config()
    config = drs_vpt.preset(cfg["model"]["preset"], cfg["model"]["overrides"])
    params = ckpt.restore_params(step, drs_vpt.abstract_params(config))
  finally:
    ckpt.close()
  return ml_collections.ConfigDict(cfg), drs_vpt.DRSVPT(config), params, step


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--checkpoint", default="out/train_synthetic")
  parser.add_argument("--scenes", type=int, default=64)
  parser.add_argument("--rot_deg", default="1,2,5,10,20")
  parser.add_argument("--trans_m", default="0.1,0.25,0.5,1.0")
  parser.add_argument("--classical_scenes", type=int, default=16)
  parser.add_argument("--out", default=None, help="default: <checkpoint>/basin")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()

  import itertools  # noqa: PLC0415

  import jax  # noqa: PLC0415
  import jax.numpy as jnp  # noqa: PLC0415

  from drs_vpt_jax import plots, train  # noqa: PLC0415
  from drs_vpt_jax.models.vit import normalize  # noqa: PLC0415

  cfg, model, params, step = load(args.checkpoint)
  rots = [float(x) for x in args.rot_deg.split(",")]
  trans = [float(x) for x in args.trans_m.split(",")]
  _, evals = train.build_pipelines(cfg, model.config)
  if not evals:
    raise SystemExit(f"basin: the training config of {args.checkpoint} has no eval source")
  name, dataset = evals[0]
  batches = list(itertools.islice(iter(dataset), -(-args.scenes // cfg.eval.batch_size)))
  refine = jax.jit(lambda p, b, T: model.apply(
      {"params": p}, normalize(b["images"]), b["intrinsics"], b["scan"],
      T_start=T).alignment.T_levels[-1])

  cells = [(0.0, 0.0)] + list(itertools.product(rots, trans))
  found = {m: {c: [] for c in cells} for m in ("learned", "classical", "none")}
  rng = np.random.default_rng(args.seed)
  seen = 0
  for batch in batches:
    T_gt = np.asarray(batch["T_cam0_scan"], np.float64)
    device_batch = jax.tree.map(jnp.asarray, batch)
    for cell in cells:
      T_start = start_poses(T_gt, *cell, rng)
      T_end = np.asarray(refine(params, device_batch, jnp.asarray(T_start)), np.float64)
      found["learned"][cell].append(np.stack(errors(T_end, T_gt), 1))
      found["none"][cell].append(np.stack(errors(T_start.astype(np.float64), T_gt), 1))
      classical = [e for e in range(len(T_gt)) if seen + e < args.classical_scenes]
      if classical:
        T_c = np.stack([classical_refine(batch, T_start[e].astype(np.float64), e)
                        for e in classical])
        found["classical"][cell].append(np.stack(errors(T_c, T_gt[classical]), 1))
    seen += len(T_gt)

  def success(method):
    grid = np.zeros((len(rots), len(trans)))
    for (i, r), (j, t) in itertools.product(enumerate(rots), enumerate(trans)):
      e = np.concatenate(found[method][(r, t)])
      grid[i, j] = np.mean((e[:, 0] < SUCCESS["rot_deg"]) & (e[:, 1] < SUCCESS["trans_m"]))
    return grid.tolist()

  def drift(method):
    e = np.concatenate(found[method][(0.0, 0.0)])
    return {"rot_deg_median": float(np.median(e[:, 0])), "trans_m_median": float(np.median(e[:, 1])),
            "rot_deg_max": float(e[:, 0].max()), "trans_m_max": float(e[:, 1].max())}

  methods = [m for m in found if found[m][cells[0]]]  # classical: none with --classical_scenes 0
  result = {"checkpoint": args.checkpoint, "step": step, "source": name,
            "scenes": {"learned": seen, "none": seen, "classical": min(seen, args.classical_scenes)},
            "rot_deg": rots, "trans_m": trans, "thresholds": SUCCESS,
            "success": {m: success(m) for m in methods},
            "gt_drift": {m: drift(m) for m in ("learned", "classical") if m in methods}}
  out = args.out or os.path.join(args.checkpoint, "basin")
  os.makedirs(out, exist_ok=True)
  with open(os.path.join(out, "basin.json"), "w") as f:
    json.dump(result, f, indent=1)
  plots.success_curves(result, os.path.join(out, "basin.png"))
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
