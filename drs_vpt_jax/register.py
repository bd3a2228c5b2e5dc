r"""Register camera images to a scan from the command line; write the pose and pictures.

  python -m drs_vpt_jax.register --scan 000000.bin --image 000000.png --calib 000000.txt \
      --checkpoint out/train_synthetic --out out/register
  python -m drs_vpt_jax.register --scan cloud.ply --image a.png --image b.png \
      --intrinsics 585,585,320,240 --params weights/drs_vpt --preset full --out out/register
  python -m drs_vpt_jax.register --mode classical --scan 000000.bin --image 000000.png \
      --calib 000000.txt --min-frames 1 --out out/classical  # refine from one frame, no weights
  python -m drs_vpt_jax.register --mode classical --source kitti_object \
      --root ../shared/realdata/kitti_object_more --frames 0:3 --out out/rig  # one rig, 3 frames

Scans: .bin (KITTI float32 x y z i), .npy ([N, >=3]), .ply, .pcd. --calib: a KITTI calib file
(object or odometry layout) gives K of --camera and the reference T_cam_scan (errors are
reported against it); --init-pose FILE (a 4x4 text matrix) is the classical mode's initial
guess (default: the reference). The classical mode calibrates one extrinsic over several
frames of a rig (calib/solve.py): repeat --scan/--image pairs (one --calib for all or one
per frame), or name a dataset reader's items (--source/--root/--frames; the reference is the
reader's calibration). pose.json then also holds "frames" (each frame's poses and errors), and
overlay_frame_<k>.png shows each frame before and after. A result is accepted from
--min-frames frames (3): one frame's self-check let worse poses through.

Writes DIR/pose.json (T_cam0_scan, the raw head's T_init, per-level poses; with a reference
pose, its rotation and translation errors) and pictures: overlay.png (the scan on image 0
coloured by depth, before and after refinement), similarity.png (a query point's feature
similarity at each pyramid level, its reference location ringed), features.png (PCA of the
image features and of the projected point features per level) and confidence.png. The verdict
(registered or failed, and the errors against --calib's reference) goes to the terminal.

Exit status: 0 registered; 2 nothing written: bad input (an empty or NaN scan, a bad image
size or intrinsics, a missing checkpoint), a scan that does not project into the image (at the
classical mode's initial guess, or at the learned mode's result), or too few scan edge points
in view for the classical mode; 3 the registration failed (pose.json is written, marked
"failed", holding the pose the solver kept), or the classical mode's self-check rejected its
result (calib/check.py: the start is written back unchanged, with the reason; its
"verdict" also lists the directions the edges do not constrain and per-axis sigmas). A
non-finite pose is never written.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Sequence

import numpy as np

from drs_vpt_jax import viz
from drs_vpt_jax.data.io import read_image, read_scan
from drs_vpt_jax.data.sample import BadSample, intrinsics_problem
from drs_vpt_jax.models.ptv3_host.prepare import check_points
from drs_vpt_jax.registration import (Result, check_in_view, overlay_panel, pose_record, verdict,
                                      write_pictures)
from drs_vpt_jax.utils.paths import writable_folder


def attach_values(argv: Sequence[str], options: Sequence[str] = ("--intrinsics",)) -> list[str]:
  """`--intrinsics -721.5,...` as `--intrinsics=-721.5,...`: argparse takes a value that starts
  with '-' and is not a plain number for an option."""
  argv, out = list(argv), []
  while argv:
    arg = argv.pop(0)
    out.append(f"{arg}={argv.pop(0)}" if arg in options and argv else arg)
  return out


def parse_intrinsics(text: str) -> np.ndarray:
  try:
    fx, fy, cx, cy = (float(v) for v in text.split(","))
  except ValueError:
    raise ValueError(f"--intrinsics: expected fx,fy,cx,cy, got {text!r}") from None
  return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_pose(path: str) -> np.ndarray:
  """A 4x4 (or 3x4) matrix from a text file, or ValueError."""
  T = np.eye(4)
  try:
    m = np.loadtxt(path, dtype=np.float64).reshape(-1, 4)
  except (OSError, ValueError) as e:
    raise ValueError(f"--init-pose: cannot read a 4x4 matrix from {path}: {e}") from None
  if m.shape[0] not in (3, 4) or not np.all(np.isfinite(m)):
    raise ValueError(f"--init-pose: {path} does not hold a finite 3x4 or 4x4 matrix")
  T[:m.shape[0]] = m
  return T


def load_inputs(args):
  """The learned mode's (images [V, H, W, 3], intrinsics [V, 3, 3], scan [N, 3], reference
  T_cam_scan or None)."""
  from drs_vpt_jax.data.readers.kitti import read_calibration  # noqa: PLC0415
  if len(args.scan) != 1 or len(args.calib) > 1 or args.source:
    raise ValueError("--mode learned registers one --scan (with one --calib) to its --image "
                     "views; several frames or --source are for --mode classical")
  scan, _ = read_scan(args.scan[0], "--scan", args.scan_columns)
  if len(scan) == 0:
    raise ValueError(f"--scan: {args.scan[0]} holds no points")
  check_points(scan, f"--scan {args.scan[0]}")  # before the weights are loaded
  images = [read_image(p, "--image") for p in args.image]
  if len({im.shape for im in images}) > 1:
    raise ValueError(f"--image: all views must share one size, got {[im.shape for im in images]}")
  T_ref = None
  if args.calib:
    K, T_ref = read_calibration(args.calib[0], args.camera)
  elif args.intrinsics:
    K = parse_intrinsics(args.intrinsics)
  else:
    raise ValueError("give --intrinsics fx,fy,cx,cy or --calib FILE")
  for path, image in zip(args.image, images):
    check_intrinsics(K, image, path, args.calib[0] if args.calib else "--intrinsics")
  return np.stack(images), np.tile(K, (len(images), 1, 1)), scan, T_ref


def check_intrinsics(K: np.ndarray, image: np.ndarray, image_name: str, calib_name: str) -> None:
  """ValueError naming both inputs when K cannot belong to the image (sample.intrinsics_problem).
  Non-finite or non-positive values are left to the solvers' own checks, which name each."""
  if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
    return
  if problem := intrinsics_problem(K, image.shape[:2]):
    raise ValueError(f"--image {image_name} ({image.shape[1]} x {image.shape[0]}) and "
                     f"{calib_name}: {problem}")


def run_learned(args, images, intrinsics, scan) -> Result:
  from drs_vpt_jax.registrar import Registrar  # noqa: PLC0415
  if args.checkpoint:
    registrar = Registrar.from_checkpoint(args.checkpoint)
  elif args.params:
    registrar = Registrar.from_params(args.params, args.preset)
  else:
    raise ValueError("--mode learned needs --checkpoint DIR or --params DIR")
  if registrar.trained_on == ("synthetic",):
    print(f"warning: {args.checkpoint} was trained on synthetic scenes only; on real data it is "
          "a smoke test of the pipeline, not a calibration (README, 'make train')",
          file=sys.stderr)
  r = registrar.register(images, intrinsics, scan)
  confidences = {"point-map confidence W^X": np.log(r.confidence[0])} | {
      f"W_I level {i}": w for i, w in enumerate(r.image_weights)}
  return Result(r.images[0], r.intrinsics[0], r.voxels, r.T_init, r.T_cam0_scan, r.T_levels,
                r.failed, r.image_features, r.point_features, confidences)


def classical_frames(args) -> tuple[list, list]:
  """The classical mode's frames (calib.solve.Frame) and their reference poses (or None):
  the items `--frames` of a dataset reader (--source/--root/--option; the reference is the
  reader's calibration), or the --scan/--image pairs (one --calib or --intrinsics for all, or
  one --calib per frame). The guess is --init-pose for every frame, else the reference."""
  from drs_vpt_jax.calib.solve import Frame  # noqa: PLC0415
  from drs_vpt_jax.data.readers.kitti import read_calibration  # noqa: PLC0415
  guess = read_pose(args.init_pose) if args.init_pose else None
  if args.source:
    samples = source_frames(args)
    refs = [s.T_cam0_scan.astype(np.float64) for s in samples]
    views = [(s.images[0], s.intrinsics[0], s.points) for s in samples]
  else:
    if len(args.scan) != len(args.image):
      raise ValueError(f"--mode classical pairs each --scan with one --image: got "
                       f"{len(args.scan)} scans and {len(args.image)} images")
    if len(args.calib) not in (0, 1, len(args.scan)):
      raise ValueError(f"--calib: give one for all frames or one per frame ({len(args.scan)}), "
                       f"got {len(args.calib)}")
    if args.calib:
      calibs = [read_calibration(c, args.camera) for c in args.calib]
      calibs *= len(args.scan) // len(calibs)
    elif args.intrinsics:
      calibs = [(parse_intrinsics(args.intrinsics), None)] * len(args.scan)
    else:
      raise ValueError("give --intrinsics fx,fy,cx,cy or --calib FILE")
    refs = [T for _, T in calibs]
    views = []
    names = args.calib * (len(args.scan) // len(args.calib)) if args.calib else (
        ["--intrinsics"] * len(args.scan))
    for (K, _), image, scan, calib in zip(calibs, args.image, args.scan, names):
      points = read_scan(scan, "--scan", args.scan_columns)[0]  # the scan first, as learned mode
      pixels = read_image(image, "--image")
      check_intrinsics(K, pixels, image, calib)
      views.append((pixels, K, points))
  if guess is None and any(T is None for T in refs):
    raise ValueError("--mode classical refines a nearby initial guess: give --calib or "
                     "--init-pose")
  frames = [Frame(image, np.asarray(K, np.float64), points, guess if guess is not None else T)
            for (image, K, points), T in zip(views, refs)]
  for k, f in enumerate(frames):
    where = f"the initial guess (frame {k})" if len(frames) > 1 else "the initial guess"
    check_in_view(f.points, f.T_init, f.K, f.image.shape[:2], where)
  return frames, refs


def source_frames(args) -> list:
  """The samples `--frames` (e.g. 0,3,5 or 0:10; default all) of the --source reader."""
  from drs_vpt_jax.data.inspect import parse_options  # noqa: PLC0415
  from drs_vpt_jax.data.sources import make_source  # noqa: PLC0415
  source = make_source({"kind": args.source, **({"root": args.root} if args.root else {}),
                        **parse_options(args.option)})
  n = len(source)
  try:
    if not args.frames:
      indices = list(range(n))
    elif ":" in args.frames:
      bounds = [int(v) if v else None for v in args.frames.split(":")]
      if any(b is not None and not -n <= b <= n for b in bounds):
        raise IndexError
      indices = list(range(n))[slice(*bounds)]
    else:
      indices = [int(v) for v in args.frames.split(",")]
  except ValueError:
    raise ValueError(f"--frames: expected i,j,k or start:stop, got {args.frames!r}") from None
  except IndexError:
    indices = []  # a bound beyond the source: refused below
  if not indices or not all(0 <= i < n for i in indices):
    raise ValueError(f"--frames {args.frames!r}: the {args.source} source has {n} items")
  return [source[i] for i in indices]


def parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="python -m drs_vpt_jax.register",
                              description=__doc__.split("\n")[0])
  p.add_argument("--scan", action="append", default=[],
                 help=".bin, .npy, .ply or .pcd; classical mode: repeat with --image, one pair "
                      "per frame of the rig")
  p.add_argument("--scan-columns", type=int,
                 help="float32 columns of a .bin scan (default by name: 5 for nuScenes' "
                      "*.pcd.bin, else 4 as KITTI's)")
  p.add_argument("--image", action="append", default=[],
                 help="repeat for more views (learned) or frames (classical)")
  p.add_argument("--intrinsics", help="fx,fy,cx,cy of the images (pixels)")
  p.add_argument("--calib", action="append", default=[],
                 help="KITTI calib file (object or odometry layout); classical mode: one for all "
                      "frames or one per frame")
  p.add_argument("--camera", type=int, default=2, help="camera of --calib (P2, P3, ...)")
  p.add_argument("--init-pose", help="4x4 T_cam_scan text file: the classical mode's guess")
  p.add_argument("--source", help="classical mode: the frames are items of this dataset "
                                   "reader (data/sources.py kinds, e.g. kitti_object)")
  p.add_argument("--root", help="the --source reader's dataset folder")
  p.add_argument("--option", action="append", default=[], help="--source argument key=value")
  p.add_argument("--frames", help="items of --source: i,j,k or start:stop (default all)")
  p.add_argument("--min-frames", type=int, default=3,
                 help="classical mode: distinct frames a result needs to be accepted (1 "
                 "judges one frame alone: on the shared KITTI and tri_dgp frames 0 of 150 "
                 "single-frame trials accepted a result worse than its start, 43-100 %% "
                 "refused; on rendered streets with walls 2-10 m away 1 of 240, 87-100 %% "
                 "refused. Three frames: 0 of 40 KITTI trials worse, none refused; "
                 "benchmarks/RESULTS.md, 'Classical mode, the few-frame search'). A sweep "
                 "that seems stored off its sensor (tri_dgp's, in the vehicle frame) needs 3 "
                 "distinct frames whatever this says: one such frame accepted 2 of 30 worse")
  p.add_argument("--start-translation-error", type=float, default=0.2, metavar="M",
                 help="classical mode: how far the start's translation may be off, metres "
                 "(0.2). Where the translation stays at the start, a result is refused if an "
                 "offset this large could turn its rotation by more than 1 deg at the edges' "
                 "median depth (atan(M / depth): edges nearer than 11 m at 0.2)")
  p.add_argument("--mode", choices=("learned", "classical"), default="learned")
  p.add_argument("--checkpoint", help="training workdir (learned mode)")
  p.add_argument("--params", help="converted weights folder (learned mode)")
  p.add_argument("--preset", default="full", help="model preset of --params")
  p.add_argument("--out", required=True)
  return p


def main(argv: Sequence[str] | None = None) -> int:
  args = parser().parse_args(attach_values(sys.argv[1:] if argv is None else argv))
  try:
    writable_folder(args.out)  # before any work
    if args.mode == "classical":
      from drs_vpt_jax.calib import run  # noqa: PLC0415
      rules = run.CheckConfig(min_frames=args.min_frames,  # checked before any work
                              held_translation_m=args.start_translation_error)
      frames, refs = classical_frames(args)
      per_frame, shown = run.run(frames, rules)
      result, T_ref = per_frame[shown], refs[shown]
    else:
      images, intrinsics, scan, T_ref = load_inputs(args)
      result = run_learned(args, images, intrinsics, scan)
      check_in_view(result.voxels, result.T_final, result.K, result.image.shape[:2],
                    "the registered pose")
      per_frame = []
    record = pose_record(result, T_ref)
    if len(per_frame) > 1:
      record["frames"] = [pose_record(r, ref) for r, ref in zip(per_frame, refs)]
  except (ValueError, BadSample, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  os.makedirs(args.out, exist_ok=True)
  with open(os.path.join(args.out, "pose.json"), "w") as f:
    json.dump(record, f, indent=1)
  paths = write_pictures(args.out, result, T_ref)
  if len(per_frame) > 1:
    paths += [viz.save_png(os.path.join(args.out, f"overlay_frame_{k}.png"), overlay_panel(r))
              for k, r in enumerate(per_frame)]
  print(json.dumps({"pose": os.path.join(args.out, "pose.json"), "pictures": paths,
                    "failed": record["failed"], "errors": record.get("errors")}, indent=1))
  print(verdict(record), file=sys.stderr)
  return 3 if record["failed"] else 0


if __name__ == "__main__":
  sys.exit(main())
