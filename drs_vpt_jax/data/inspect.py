r"""Check a dataset download before training on it.

  python -m drs_vpt_jax.data.inspect --source kitti_object --root /data/kitti_object --out out/inspect
  python -m drs_vpt_jax.data.inspect --source argoverse2 --root /data/av2/sensor/val \
      --option 'cameras=["ring_front_left"]' --samples 16

Builds the source as a training config does (data/sources.py; `--option key=value`, the value
read as JSON, else as a string), reads `--samples` items spread evenly over it and prints the
number of items, what the reader skipped, and per item the scene, the points in the scan, the
image size, metric or not, and the share of scan points that project into each image with the
reader's ground truth; then the median and the worst. A reader whose conventions do not hold
on a download shows it here: few points in view, and overlays (the first `--pictures` items,
in --out) where the scan does not sit on the image. Exit 0 when every item read and the median
share in view is at least --min-in-view; 1 otherwise, saying which; 2 when the source cannot
be built.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Sequence

import numpy as np

from drs_vpt_jax import viz
from drs_vpt_jax.data.sample import BadSample, Sample
from drs_vpt_jax.data.sources import KINDS, make_source
from drs_vpt_jax.data.transforms import in_view
from drs_vpt_jax.utils.paths import writable_folder


def shares_in_view(sample: Sample) -> list[float]:
  """Per view, the share of the scan's points in front of the camera and inside its image."""
  points = sample.points.astype(np.float64)
  return [float(in_view(points, T, K, sample.image_hw).mean())
          for T, K in zip(_T_cami_scan(sample), sample.intrinsics)]


def _T_cami_scan(sample: Sample) -> np.ndarray:
  """[V, 4, 4] scan -> camera i."""
  T_cam0_cami = sample.T_cam0_cami.astype(np.float64)
  return np.linalg.inv(T_cam0_cami) @ sample.T_cam0_scan.astype(np.float64)


def overlay(sample: Sample) -> np.ndarray:
  """Each view with the scan drawn at the reader's ground truth, coloured by depth."""
  tiles = []
  for image, T, K in zip(sample.images, _T_cami_scan(sample), sample.intrinsics):
    tile, value_range = viz.scan_tiles(image, sample.points, K, {"truth": T})
    tiles += [tile[0], viz.colour_bar(image.shape[0], value_range, "depth m")]
  return viz.panel(tiles)


def parse_options(options: Sequence[str]) -> dict:
  """['key=value', ...] -> {key: JSON value, or the string}."""
  out = {}
  for option in options:
    key, sep, value = option.partition("=")
    if not sep or not key:
      raise ValueError(f"--option: expected key=value, got {option!r}")
    try:
      out[key] = json.loads(value)
    except json.JSONDecodeError:
      out[key] = value
  return out


def report(source, indices: Sequence[int], out: str | None, pictures: int) -> dict:
  """Reads the items, prints a row each, writes the overlays; the summary as a dict."""
  rows, failures = [], []
  print(f"{'item':>6}  {'scene':<28} {'points':>8}  {'image':>11}  metric  in view")
  for n, i in enumerate(indices):
    try:
      s = source[int(i)]
    except BadSample as e:
      failures.append(f"item {i}: {e}")
      print(f"{i:>6}  cannot be read: {e}")
      continue
    share = shares_in_view(s)
    rows.append({"item": int(i), "scene": s.scene, "points": len(s.points),
                 "image_hw": list(s.image_hw), "views": s.num_views, "metric": s.is_metric,
                 "in_view": share})
    print(f"{i:>6}  {s.scene[:28]:<28} {len(s.points):>8}  {s.image_hw[0]:>5}x{s.image_hw[1]:<5}  "
          f"{str(s.is_metric):<6}  {' '.join(f'{100 * x:.1f}%' for x in share)}")
    if out and n < pictures:
      viz.save_png(os.path.join(out, f"item_{i:06d}.png"), overlay(s))
  shares = [min(r["in_view"]) for r in rows]
  return {"items": len(source), "read": len(rows), "failures": failures,
          "skipped": dict(getattr(source, "skipped", {}) or {}),
          "scenes": sorted({r["scene"] for r in rows}),
          "points": [int(np.median([r["points"] for r in rows])), min(r["points"] for r in rows)]
          if rows else [0, 0],
          "in_view": [float(np.median(shares)), float(min(shares))] if rows else [0.0, 0.0],
          "rows": rows}


def parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="python -m drs_vpt_jax.data.inspect", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--source", required=True, choices=sorted(KINDS), help="the source kind")
  p.add_argument("--root", help="the dataset folder (the reader's `root`)")
  p.add_argument("--option", action="append", default=[], help="reader argument key=value")
  p.add_argument("--samples", type=int, default=8, help="items read, spread over the source")
  p.add_argument("--pictures", type=int, default=4, help="overlays written (needs --out)")
  p.add_argument("--out", help="folder for the overlays and summary.json")
  p.add_argument("--min-in-view", type=float, default=0.005,
                 help="the lowest median share of scan points in view that passes")
  return p


MAX_PRINTED = 20  # problems printed; the rest are counted (all of them in summary.json)


def main(argv: Sequence[str] | None = None) -> int:
  args = parser().parse_args(argv)
  try:
    if args.out:
      os.makedirs(writable_folder(args.out), exist_ok=True)  # before reading anything
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  try:
    spec = {"kind": args.source, **({"root": args.root} if args.root else {}),
            **parse_options(args.option)}
    source = make_source(spec)
  except (BadSample, ValueError, TypeError, FileNotFoundError) as e:
    print(f"error: cannot build the {args.source} source: {e}", file=sys.stderr)
    return 2
  if len(source) == 0:
    print(f"error: the {args.source} source has no items", file=sys.stderr)
    return 1
  indices = np.unique(np.linspace(0, len(source) - 1, max(1, min(args.samples, len(source))))
                      .round().astype(int))
  summary = report(source, indices, args.out, args.pictures)
  print(f"{args.source}: {summary['items']} items, {summary['read']} of {len(indices)} read, "
        f"{len(summary['scenes'])} scene(s) among them; points median {summary['points'][0]}, "
        f"fewest {summary['points'][1]}; in view median {100 * summary['in_view'][0]:.1f}%, "
        f"worst {100 * summary['in_view'][1]:.1f}%")
  if summary["skipped"]:
    print(f"skipped by the reader: {summary['skipped']}")
  if args.out:
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "summary.json"), "w") as f:
      json.dump(summary, f, indent=1)
  problems = list(summary["failures"])
  if summary["read"] and summary["in_view"][0] < args.min_in_view:
    problems.append(f"median share of scan points in view {100 * summary['in_view'][0]:.2f}% < "
                    f"{100 * args.min_in_view:.2f}%: the ground truth does not put the scan "
                    "in front of the cameras (a convention or calibration problem?)")
  for problem in problems[:MAX_PRINTED]:
    print(f"problem: {problem}", file=sys.stderr)
  if len(problems) > MAX_PRINTED:
    where = (os.path.join(args.out, "summary.json") + ' ("failures")' if args.out
             else "rerun with --out DIR for the whole list in DIR/summary.json")
    print(f"... {len(problems) - MAX_PRINTED} more problems ({len(problems)} in all): {where}",
          file=sys.stderr)
  return 1 if problems else 0


if __name__ == "__main__":
  sys.exit(main())
