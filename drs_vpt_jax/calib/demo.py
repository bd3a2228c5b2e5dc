r"""Demo: targetless camera-LiDAR calibration of a rig of rendered streets, before and after.

  python -m drs_vpt_jax.calib.demo --out out/demo [--seed 1] [--frames 16] [--rot_deg 1,2]
      [--trans_m 0.1,0.2]

Renders `frames` procedural streets (data/synthetic.py: textured, shaded images and 64-beam
LiDAR sweeps in the Velodyne's own frame of a KITTI-like mount, each mount jittered), moves
every frame's true extrinsic by one random 1-2 deg / 10-20 cm error (a rig's calibration error:
one correction for all frames), calibrates them together with the classical mode (calib/:
scan depth edges onto image edges, no trained weights) and judges the result by the
self-check, exactly as `register --mode classical` does (calib/run.py: a rejected result is
reported as the start; fewer than 3 frames are judged with min_frames = frames). Frames with
too few depth edges in view are left out of the solve, as on a real rig (13 of the default
16). Writes overlay.png (the first used frame's sweep on its image coloured by depth, at the
true extrinsic, the start and the result, with a colour bar) and result.json (errors, means
over the frames used, and the verdict), and prints them. Needs nothing outside the repository.
Exit 1 if the self-check rejects the result or its rotation is not better than the start's
(the demo is the classical mode's smoke test). With 13 frames the rig search solves the
translation too (ClassicalConfig.rig_search): streets 1-16 from the start errors of seeds 1-3
end 0.015-0.036 deg and 3-6 mm from the truth, accepted; one frame alone (`--frames 1`) is
weak evidence (benchmarks/RESULTS.md, "Calibration demo").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Sequence

import numpy as np

from drs_vpt_jax import viz
from drs_vpt_jax.calib import starts
from drs_vpt_jax.calib.check import CheckConfig
from drs_vpt_jax.calib.run import checked
from drs_vpt_jax.calib.solve import Frame
from drs_vpt_jax.data import synthetic
from drs_vpt_jax.evaluation.metrics import pose_errors

SCENE = synthetic.SyntheticConfig(kind="street", num_views=1, image_hw=(256, 832), fov_deg=80.0,
                                  scan="lidar", lidar_beams=64, lidar_steps=2048, rig="kitti")


def streets(n: int, first: int = 1) -> list:
  """The demo's rendered streets (Samples), seeds first..first+n-1 (odd render seeds), each
  with its own jittered KITTI-like mount."""
  return [synthetic.render_sample(2 * seed + 1, SCENE) for seed in range(first, first + n)]


def run(out_dir: str, seed: int = 1, frames: int = 16, rot_deg: tuple[float, float] = (1.0, 2.0),
        trans_m: tuple[float, float] = (0.1, 0.2)) -> dict:
  """Render, perturb every frame's extrinsic by one shared error, calibrate, judge, draw;
  returns (and writes to out_dir/result.json) the errors, means over the frames used."""
  samples = streets(frames, seed)
  truth = [s.T_cam0_scan.astype(np.float64) for s in samples]
  D = starts.perturbation(np.random.default_rng(seed), rot_deg, trans_m)
  inputs = [Frame(s.images[0], s.intrinsics[0], s.points, D @ T) for s, T in zip(samples, truth)]
  result, verdict = checked(inputs, CheckConfig(min_frames=min(3, frames)))
  used = np.flatnonzero(result.used) if result.used.any() else np.arange(frames)
  report = {name: {key: float(np.mean(pose_errors(poses[used], np.stack(truth)[used])[key]))
                   for key in ("rot_deg", "trans_m")}
            for name, poses in (("start", np.stack([f.T_init for f in inputs])),
                                ("classical", verdict.T_cam_scan))}
  report |= {"failed": bool(result.failed), "verdict": verdict.status, "reason": verdict.reason,
             "frames_used": int(len(used)) if result.used.any() else 0,
             "edge_points": [int(len(e.points)) for e in result.edges]}
  k = int(used[0])
  poses = {"truth": truth[k], "start": inputs[k].T_init, "classical": verdict.T_cam_scan[k]}
  errors = pose_errors(np.stack(list(poses.values())), np.broadcast_to(truth[k], (3, 4, 4)))
  shown = {name: {m: float(errors[m][i]) for m in ("rot_deg", "trans_m")}
           for i, name in enumerate(poses)}
  report["png"] = viz.save_png(os.path.join(out_dir, "overlay.png"),
                               overlays(samples[k].images[0], samples[k].intrinsics[0],
                                        samples[k].points, poses, shown))
  with open(os.path.join(out_dir, "result.json"), "w") as f:
    json.dump(report, f, indent=1)
  return report


def overlays(image: np.ndarray, K: np.ndarray, points: np.ndarray, poses: dict, report: dict
             ) -> np.ndarray:
  """The scan by depth on the image at each pose, one depth range (the truth's), a colour bar."""
  tiles, depth_range = viz.scan_tiles(image, points, K, poses)
  picture = viz.stack([viz.panel([tile], [f"{name}: {report[name]['rot_deg']:.2f} deg, "
                                          f"{report[name]['trans_m']:.3f} m from the true extrinsic"])
                       for tile, name in zip(tiles, poses)])
  return viz.panel([picture, viz.colour_bar(picture.shape[0] - 40, depth_range, "depth [m]")])


def _pair(text: str) -> tuple[float, float]:
  low, high = (float(v) for v in text.split(","))
  return low, high


def main(argv: Sequence[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m drs_vpt_jax.calib.demo",
                              description=__doc__.split("\n")[0])
  p.add_argument("--out", default="out/demo")
  p.add_argument("--seed", type=int, default=1, help="the first street and the start's error")
  p.add_argument("--frames", type=int, default=16,
                 help="streets calibrated together (1: one frame, judged on its own)")
  p.add_argument("--rot_deg", type=_pair, default=(1.0, 2.0), help="low,high of the start")
  p.add_argument("--trans_m", type=_pair, default=(0.1, 0.2), help="low,high of the start")
  args = p.parse_args(argv)
  report = run(args.out, args.seed, args.frames, args.rot_deg, args.trans_m)
  for name in ("start", "classical"):
    print(f"{name:>9}: {report[name]['rot_deg']:.3f} deg  {report[name]['trans_m']:.3f} m "
          "(mean over the frames used)")
  print(f"{report['frames_used']} of {args.frames} frames with enough depth edges in view; "
        f"self-check: {report['reason']}; wrote {report['png']}")
  worse = report["classical"]["rot_deg"] >= report["start"]["rot_deg"]
  if report["verdict"] == "rejected" or worse:
    print("the classical mode did not improve on the start", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
