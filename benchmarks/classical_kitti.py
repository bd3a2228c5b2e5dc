r"""Classical-mode calibration on real KITTI frames and rendered streets, single- and multi-frame;
prints JSON.

  python benchmarks/classical_kitti.py [--folder kitti_object ... | --source S --root DIR
      [--option key=value] [--frames 0:50:5] | --synthetic N [--first-seed 1]] [--mode both]
      [--trials 10] [--seed 0] [--min-frames 3] [--store-origin X,Y,Z] [--set FIELD=VALUE ...]

Frames: the KITTI object folders `--folder` of ../shared/realdata (repeat it to pool several,
e.g. all the real frames here: --folder kitti_object --folder kitti_object_more); or the items
`--frames` of any dataset reader, as `register --mode classical` reads them (e.g. `--source
kitti_raw --root 2011_09_26 --option drives=2011_09_26_drive_0005_sync --frames 0:150:10`,
a drive's frames sharing one calibration; `--source kitti_object --root DIR --option
split=training`); or `--synthetic N` streets rendered as `make demo` renders them
(data/synthetic.py: 64-beam LiDAR on the KITTI-like mount, exact ground truth, each scene's
mount jittered). A trial is a random left perturbation of the true T_cam_scan: rotation
U(1, 2) deg about a random axis, translation U(10, 20) cm along a random direction (camera
frame).
  single: each frame alone, `--trials` perturbations per frame;
  multi: all frames together (calib/solve.py: one correction shared by the frames, each
    frame's start its truth moved by the same perturbation), `--trials` perturbations.
Per trial: start, raw result and accepted (calib/check.py: the start where rejected)
rotation (geodesic, deg) and translation (m) errors, the mean over the frames in multi mode.
Summary, overall and per frame (single): share of trials whose rotation / translation fell,
medians, the worst result, failures, the share rejected and the share of accepted results
worse than their start by more than 0.1 deg or 1 cm (issue 19's measure), seconds per solve
(the first call, which compiles, apart).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

REALDATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared",
                        "realdata")


def pose_errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
  """(rotation error deg, translation error m) of two T_cam_scan (evaluation.metrics)."""
  from drs_vpt_jax.evaluation.metrics import pose_errors as errors
  e = errors(T[None], T_true[None])
  return float(e["rot_deg"][0]), float(e["trans_m"][0])


def kitti_samples(root: str) -> list:
  """The samples of a KITTI object folder."""
  from drs_vpt_jax.data.readers import kitti
  source = kitti.KittiObject(root)
  return [source[i] for i in range(len(source))]


def named(sample, name: str):
  """The sample with view 0 named `name`."""
  return sample.replace(frames=(name,) + tuple(sample.frames[1:]))


def folder_samples(folders: list[str]) -> list:
  """kitti_samples of the ../shared/realdata folders; names prefixed by the folder if several."""
  return [named(s, f"{folder}/{s.frames[0]}") if len(folders) > 1 else s for folder in folders
          for s in kitti_samples(os.path.join(REALDATA, folder))]


def synthetic_samples(n: int, first: int = 1) -> list:
  """The demo's rendered streets, seeds first..first+n-1, named street_<seed>."""
  from drs_vpt_jax.calib.demo import streets
  return [named(s, f"street_{first + k}") for k, s in enumerate(streets(n, first))]


def frames_of(samples: list) -> list[tuple]:
  """[(name, image, K, points, T_true)] of a reader's samples (view 0 each)."""
  return [(s.frames[0], s.images[0], s.intrinsics[0].astype(np.float64), s.points,
           s.T_cam0_scan.astype(np.float64)) for s in samples]


def _trial(frames: list[tuple], D: np.ndarray, timer: dict, rules, config,
           stored: np.ndarray = np.eye(4)) -> dict:
  """One calibration of the frames from their truths moved by D: errors (of T_cam_scan @ stored:
  in the sensor's frame, where the sweeps were stored by the move `stored`, points <- stored p,
  `transforms.move_scan`), verdict, seconds."""
  from drs_vpt_jax.calib import check, solve
  inputs = [solve.Frame(image, K, points, D @ T) for _, image, K, points, T in frames]
  start = time.perf_counter()
  result = solve.calibrate(inputs, config)
  seconds = time.perf_counter() - start
  verdict = check.check(result, inputs, rules)
  truth = [f[4] for f in frames]
  mean = lambda poses: tuple(np.mean([pose_errors(T @ stored, T_true @ stored)[k]
                                      for T, T_true in zip(poses, truth)]) for k in (0, 1))
  (r0, t0), (r1, t1), (r2, t2) = (mean([f.T_init for f in inputs]), mean(result.T_cam_scan),
                                  mean(verdict.T_cam_scan))
  first = timer.setdefault(len(frames), seconds)
  return {"frames": [f[0] for f in frames], "rot_deg": [r0, r1], "trans_m": [t0, t1],
          "verdict": verdict.status, "reason": verdict.reason, "sigma": verdict.sigma,
          "frame_costs": verdict.frame_costs, "subsets": verdict.subsets, "accepted_rot_deg": r2,
          "accepted_trans_m": t2, "failed": bool(result.failed),
          "edge_points": [len(e.points) for e in result.edges], "rival": result.rival,
          "seconds": None if first is seconds else seconds}


def run(frames: list[tuple], modes: list[str], trials: int, seed: int, rules, config,
        start: tuple = ((1.0, 2.0), (0.1, 0.2)), stored: np.ndarray = np.eye(4)) -> dict:
  from drs_vpt_jax.calib import starts
  out, timer = {"config": repr(config)}, {}
  if "single" in modes:
    rows = []
    for f, frame in enumerate(frames):
      rng = np.random.default_rng(seed + 1000 * f)
      rows += [_trial([frame], starts.perturbation(rng, *start), timer, rules, config, stored)
               for _ in range(trials)]
    out["single"] = {"summary": summarize(rows), "trials": rows,
                     "per_frame": {fr[0]: summarize([r for r in rows if r["frames"] == [fr[0]]])
                                   for fr in frames}}
  if "multi" in modes:
    rng = np.random.default_rng(seed + 7)
    rows = [_trial(frames, starts.perturbation(rng, *start), timer, rules, config, stored)
            for _ in range(trials)]
    out["multi"] = {"summary": summarize(rows), "trials": rows}
  out["first_call_s_with_compile"] = {str(k): v for k, v in timer.items()}
  return out


def summarize(rows: list[dict]) -> dict:
  a = lambda key, i: np.array([r[key][i] for r in rows])
  rot_down, trans_down = a("rot_deg", 1) < a("rot_deg", 0), a("trans_m", 1) < a("trans_m", 0)
  seconds = [r["seconds"] for r in rows if r["seconds"] is not None]
  med = lambda key: [round(float(np.median(a(key, 0))), 4), round(float(np.median(a(key, 1))), 4)]
  accepted = lambda key: np.array([r[key] for r in rows])
  return {"n": len(rows), "rot_improved": float(rot_down.mean()),
          "trans_improved": float(trans_down.mean()),
          "both_improved": float((rot_down & trans_down).mean()),
          "median_rot_deg_initial_final": med("rot_deg"),
          "median_trans_m_initial_final": med("trans_m"),
          "worst_rot_deg_final": round(float(a("rot_deg", 1).max()), 4),
          "accepted_rot_improved": float((accepted("accepted_rot_deg") < a("rot_deg", 0)).mean()),
          "median_rot_deg_accepted": round(float(np.median(accepted("accepted_rot_deg"))), 4),
          "worst_rot_deg_accepted": round(float(accepted("accepted_rot_deg").max()), 4),
          "failed": int(sum(r["failed"] for r in rows)),
          "rejected": float(np.mean([r["verdict"] == "rejected" for r in rows])),
          "accepted_worse": _accepted_worse(rows),
          "median_s_per_refinement": float(np.median(seconds)) if seconds else None}


def _accepted_worse(rows: list[dict]) -> float:
  """Share of the accepted results worse than their start by > 0.1 deg or 1 cm."""
  accepted = [r for r in rows if r["verdict"] != "rejected"]
  worse = [r["accepted_rot_deg"] > r["rot_deg"][0] + 0.1 or
           r["accepted_trans_m"] > r["trans_m"][0] + 0.01 for r in accepted]
  return float(np.mean(worse)) if worse else 0.0


def settings(cls, items: list[str], parser: argparse.ArgumentParser):
  """`cls()` (a settings dataclass) with FIELD=VALUE items (Python literals)."""
  import ast
  import dataclasses
  fields = {f.name for f in dataclasses.fields(cls)}
  changes = {}
  for item in items:
    name, _, value = item.partition("=")
    if name not in fields:
      parser.error(f"{item}: no {cls.__name__} field {name!r}")
    try:
      changes[name] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      parser.error(f"{item}: the value is not a Python literal")
  return dataclasses.replace(cls(), **changes)


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--folder", action="append", default=[],
                      help="a KITTI object folder of ../shared/realdata (repeat to pool several; "
                           "default kitti_object)")
  parser.add_argument("--source", help="a dataset reader's kind (instead of --folder), as "
                                       "register --source")
  parser.add_argument("--root", help="the --source reader's dataset folder")
  parser.add_argument("--option", action="append", default=[], help="--source argument key=value")
  parser.add_argument("--frames", help="items of --source: i,j,k or start:stop[:step]")
  parser.add_argument("--synthetic", type=int, help="this many rendered streets instead")
  parser.add_argument("--first-seed", type=int, default=1,
                      help="the first street's seed (tune on one range, report on another)")
  parser.add_argument("--mode", choices=("single", "multi", "both"), default="both")
  parser.add_argument("--trials", type=int, default=10, help="perturbations (per frame: single)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--min-frames", type=int, default=3,
                      help="the self-check's min_frames (1: single frames judged on their own)")
  parser.add_argument("--start", default="1,2,0.1,0.2", metavar="DEG0,DEG1,M0,M1",
                      help="the starts' rotation (deg) and translation (m) ranges; 0,0,0,0 "
                           "starts at the truth")
  parser.add_argument("--store-origin", metavar="X,Y,Z",
                      help="store every sweep with its origin at this point of the sensor's "
                           "frame, e.g. 0,0,-1.73: the ground beneath the rendered streets' "
                           "sensor (a sweep in the vehicle's frame, as DGP stores it); errors "
                           "are of T_cam_scan in the sensor's frame")
  parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                      help="a ClassicalConfig field, e.g. --set orientation_weight=0.5")
  parser.add_argument("--rule", action="append", default=[], metavar="FIELD=VALUE",
                      help="a CheckConfig field of the self-check, e.g. --rule min_decrease=0.03")
  args = parser.parse_args()
  from drs_vpt_jax.calib.check import CheckConfig
  from drs_vpt_jax.calib.config import ClassicalConfig
  config = settings(ClassicalConfig, args.set, parser)
  if sum(map(bool, (args.synthetic, args.source, args.folder))) > 1:
    parser.error("give one of --folder, --source or --synthetic")
  if args.root and not args.source:
    parser.error("--root needs --source (e.g. --source kitti_object --root DIR)")
  from drs_vpt_jax import register
  from drs_vpt_jax.data import transforms
  samples = (synthetic_samples(args.synthetic, args.first_seed) if args.synthetic else
             register.source_frames(args) if args.source else
             folder_samples(args.folder or ["kitti_object"]))
  stored = np.eye(4)  # points <- stored p: the sweep's origin moved to --store-origin
  if args.store_origin:
    stored[:3, 3] = [-float(v) for v in args.store_origin.split(",")]
    samples = [transforms.move_scan(s, stored) for s in samples]
  frames = frames_of(samples)
  out = {"benchmark": "classical_kitti", "date": time.strftime("%Y-%m-%d"),
         "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
         "frames": [f[0] for f in frames]}
  modes = ["single", "multi"] if args.mode == "both" else [args.mode]
  d0, d1, m0, m1 = (float(v) for v in args.start.split(","))
  out["start"] = {"rot_deg": [d0, d1], "trans_m": [m0, m1]}
  rules = settings(CheckConfig, [f"min_frames={args.min_frames}"] + args.rule, parser)
  out["rules"] = repr(rules)
  out.update(run(frames, modes, args.trials, args.seed, rules, config, ((d0, d1), (m0, m1)),
                 stored))
  print(json.dumps(out, indent=1))


if __name__ == "__main__":
  main()
