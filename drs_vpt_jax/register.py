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
frames of a rig (align/calibrate.py): repeat --scan/--image pairs (one --calib for all or one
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
result (align/classical_check.py: the start is written back unchanged, with the reason; its
"verdict" also lists the directions the edges do not constrain and per-axis sigmas). A
non-finite pose is never written.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import TYPE_CHECKING, NamedTuple, Sequence

import jax.numpy as jnp
import numpy as np

from drs_vpt_jax import geometry as geo
from drs_vpt_jax import viz
from drs_vpt_jax.data.io import read_image, read_scan
from drs_vpt_jax.data.sample import BadSample, intrinsics_problem
from drs_vpt_jax.models.ptv3_host.prepare import check_points
from drs_vpt_jax.utils.paths import writable_folder

if TYPE_CHECKING:  # imported where used: the learned mode does not load the classical code
  from drs_vpt_jax.align import classical_check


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
  verdict: dict | None = None  # the classical mode's self-check (align/classical_check.py)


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
  from drs_vpt_jax.data.kitti import read_calibration  # noqa: PLC0415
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
  """The classical mode's frames (align.calibrate.Frame) and their reference poses (or None):
  the items `--frames` of a dataset reader (--source/--root/--option; the reference is the
  reader's calibration), or the --scan/--image pairs (one --calib or --intrinsics for all, or
  one --calib per frame). The guess is --init-pose for every frame, else the reference."""
  from drs_vpt_jax.align.calibrate import Frame  # noqa: PLC0415
  from drs_vpt_jax.data.kitti import read_calibration  # noqa: PLC0415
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


def run_classical(frames: list, rules: classical_check.CheckConfig) -> tuple[list, int]:
  """Calibrate the frames jointly and check the result by `rules` (a CheckConfig): (each
  frame's Result, the frame whose pictures are drawn: the first one used; only it carries the
  feature maps)."""
  from drs_vpt_jax.align import calibrate, classical, classical_check  # noqa: PLC0415
  config = classical.ClassicalConfig()
  c = calibrate.calibrate(frames, config)
  if not c.used.any():
    counts = ", ".join(str(len(e.points)) for e in c.edges)
    raise ValueError(f"--mode classical: {counts} scan depth-edge points in view under the "
                     f"initial guess, fewer than the {config.min_edge_points} it needs in at "
                     "least one frame (a scan with few depth discontinuities, or one that barely "
                     "overlaps the image)")
  v = classical_check.check(c, frames, rules)
  verdict = {k: x for k, x in v._asdict().items() if k not in ("T_cam_scan", "weak")} | {
      "unconstrained": list(v.weak), "frames_used": c.used.tolist()}
  shown = int(np.argmax(c.used))
  results = [Result(f.image, f.K, e.points, f.T_init, v.T_cam_scan[k], c.T_stages[:, k],
                    v.status == "rejected", [], [], {}, verdict)
             for k, (f, e) in enumerate(zip(frames, c.edges))]
  f, e = frames[shown], c.edges[shown]
  h, w = f.image.shape[:2]
  maps = [m[:h * m.shape[0] // c.canvas[0], :w * m.shape[1] // c.canvas[1], :1]
          for m in e.image_features]  # the chamfer maps
  # An edge point's target value on the chamfer map is 0 (on an edge).
  targets = [np.zeros((len(e.points), 1), np.float32) for _ in maps]
  confidences = {f"chamfer map level {i}": m[..., 0] for i, m in enumerate(maps)} | {
      "edge map (full resolution)": classical.edge_strength(classical.grayscale(f.image), 1.0)}
  results[shown] = results[shown]._replace(image_features=maps, point_features=targets,
                                           confidences=confidences)
  return results, shown


def check_in_view(points: np.ndarray, T: np.ndarray, K: np.ndarray, image_hw: tuple[int, int],
                  pose: str) -> None:
  """ValueError when no point of the scan projects into the image under T (at `pose`)."""
  from drs_vpt_jax.data.transforms import in_view  # noqa: PLC0415
  if not in_view(np.asarray(points, np.float64), T, K, image_hw).any():
    raise ValueError(f"the scan does not project into the image under {pose} (no point in front "
                     "of the camera and inside the image): check the intrinsics, the pose and "
                     "that the scan and the image overlap; nothing written")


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


def pose_record(result: Result, T_ref: np.ndarray | None) -> dict:
  """JSON-able poses (and errors against T_ref); ValueError on a non-finite pose."""
  from drs_vpt_jax.evaluation.metrics import pose_errors  # noqa: PLC0415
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


def _project(T: np.ndarray, K: np.ndarray, points: np.ndarray, hw: tuple[int, int]):
  """(uv [N, 2], depth [N], in image [N]) of scan points under T (geometry.camera)."""
  p = geo.transform(jnp.asarray(T, jnp.float32), jnp.asarray(points, jnp.float32))
  uv, valid = geo.project(p, jnp.asarray(K, jnp.float32), hw)
  return np.asarray(uv), np.asarray(p[:, 2]), np.asarray(valid)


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
    uv, z, valid = _project(T, result.K, result.voxels, hw)
    if depth_range is None:
      depth_range = (float(np.percentile(z[valid], 2)), float(np.percentile(z[valid], 98))
                     ) if valid.any() else (0.0, 1.0)
    overlays.append(viz.overlay_points(result.image, uv, z, valid, radius=2,
                                       value_range=depth_range, depth=z))
  return viz.panel(overlays, ["scan by depth, before refinement", "after refinement"])


def write_pictures(out_dir: str, result: Result, T_ref: np.ndarray | None,
                   min_width: int = 640) -> list[str]:
  """overlay.png, similarity.png, features.png, confidence.png in out_dir."""
  paths = [viz.save_png(os.path.join(out_dir, "overlay.png"), overlay_panel(result, min_width))]
  result = _upscaled(result, min_width)
  hw = result.image.shape[:2]

  # The query: a scan point seen near the image centre under the reference (else final) pose.
  uv, z, valid = _project(result.T_final if T_ref is None else T_ref, result.K, result.voxels, hw)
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
  uv, z, valid = _project(result.T_final, result.K, result.voxels, hw)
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
  from PIL import Image  # noqa: PLC0415
  return np.asarray(Image.fromarray(rgb).resize((hw[1], hw[0]), Image.NEAREST))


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
                 help="classical mode: frames a result needs to be accepted (1 accepts one "
                 "frame on its cost test alone: worse than its start in 17-21 %% of the "
                 "accepted single-frame KITTI trials, benchmarks/RESULTS.md)")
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
      from drs_vpt_jax.align.classical_check import CheckConfig  # noqa: PLC0415
      rules = CheckConfig(min_frames=args.min_frames)  # checked before any work
      frames, refs = classical_frames(args)
      per_frame, shown = run_classical(frames, rules)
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
