r"""What N-view sampling of a LiDAR sequence costs on the host: the covisibility matrices and the
samples of `covisibility.CovisibleItems`, on reader fixtures in the release layout.

  python benchmarks/reader_access.py [--repeats 5] [--num-views 3]

Fixtures (the reader tests' writers): KITTI odometry sequence 00 from the shared real frames
(1242 x 375 PNGs, 120k-point sweeps; needs ../shared/realdata) and an Argoverse 2 log (feather
sweeps, small JPEGs). Per fixture: seconds to build the matrices from an empty cache (each
item's scan as a depth map) and seconds per N-view sample (median over repeats of reading every
item). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [os.path.join(ROOT, "tests")]


def _fixtures(root: str) -> dict:
  import pathlib  # noqa: PLC0415

  import test_data_argoverse2  # noqa: PLC0415
  import test_data_kitti  # noqa: PLC0415
  out = {}
  kitti_root = os.path.join(root, "kitti")
  test_data_kitti._odometry_fixture(kitti_root)
  out["kitti_odometry"] = lambda: _reader("kitti_odometry", root=kitti_root, sequences=("00",))
  av2 = pathlib.Path(root) / "av2"
  test_data_argoverse2._write_log(av2, sweeps=tuple(range(0, 600_000_000, 100_000_000)))
  out["argoverse2"] = lambda: _reader("argoverse2", root=str(av2))
  return out


def _reader(kind: str, **kwargs):
  """The single-view reader of `kind` (the covisibility wrapper left off)."""
  from drs_vpt_jax.data import sources  # noqa: PLC0415
  return sources.make_source({"kind": kind, **kwargs})


def measure(make_source, num_views: int, repeats: int, cache_root: str) -> dict:
  from drs_vpt_jax.data import covisibility  # noqa: PLC0415
  source = make_source()
  build = []
  for r in range(repeats):
    folder = os.path.join(cache_root, f"{id(source)}-{r}")
    start = time.perf_counter()
    items = covisibility.CovisibleItems(source, num_views, folder)
    build.append(time.perf_counter() - start)
  per_sample = []
  for _ in range(repeats):
    start = time.perf_counter()
    for i in range(len(items)):
      items[i]
    per_sample.append((time.perf_counter() - start) / len(items))
  return {"items": len(items), "num_views": num_views,
          "matrices_s": statistics.median(build), "sample_s": statistics.median(per_sample)}


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument("--num-views", type=int, default=3)
  args = p.parse_args()
  with tempfile.TemporaryDirectory() as root:
    results = {name: measure(make, args.num_views, args.repeats, os.path.join(root, "cache"))
               for name, make in _fixtures(root).items()}
  print(json.dumps(results, indent=1))


if __name__ == "__main__":
  main()
