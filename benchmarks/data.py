r"""Host data throughput per worker: samples per second through the whole per-sample path.

  python benchmarks/data.py [--samples 20] [--one-core]

Per sample (pipeline.ToExample, as a Grain worker runs it): read or render, perturb, resize and
crop the images, sample the point budget, estimate normals and build the Sonata host structure
with the point tokens (models/ptv3_host/prepare.ScanBuilder). Sources:
  - synthetic: procedural scenes (half rooms, half streets), 2 views of 224 x 294, 20k points;
  - kitti: the shared real KITTI frames (object layout, ~120k points per sweep), 0.1 m voxel as
    the benchmark, 20k points, 1 view at 168 x 518.
--one-core pins the process to CPU 0. Prints JSON (median seconds per sample and samples/s).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

import numpy as np

KITTI = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "realdata",
                     "kitti_object")


def _rate(source, config, builder, samples: int) -> dict:
  from drs_vpt_jax.data import pipeline
  to_example = pipeline.ToExample(config, builder)
  times, parts = [], {}
  for i in range(samples + 1):
    start = time.perf_counter()
    item = pipeline.SafeSource(source, 0, True, 3)[i % len(source)]
    read = time.perf_counter()
    example = to_example.random_map(item, np.random.default_rng(i))
    if i:  # the first call pays for imports and open3d start-up
      times.append(time.perf_counter() - start)
      parts.setdefault("read_s", []).append(read - start)
  median = float(np.median(times))
  return {"median_s": median, "samples_per_s": 1.0 / median,
          "read_or_render_median_s": float(np.median(parts["read_s"])),
          "voxels_last": int(len(example["_built"].feat))}


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--samples", type=int, default=20)
  parser.add_argument("--one-core", action="store_true")
  args = parser.parse_args()
  if args.one_core:
    os.sched_setaffinity(0, {0})

  from drs_vpt_jax.data import pipeline, synthetic
  from drs_vpt_jax.data.readers import kitti
  from drs_vpt_jax.models.ptv3_host.prepare import ScanBuilder
  builder = ScanBuilder(num_tokens=5000)
  syn = synthetic.SyntheticScenes(synthetic.SyntheticConfig(num_views=2, image_hw=(224, 294)))
  syn_config = pipeline.PipelineConfig(batch_size=1, image_hw=(224, 294), point_budget=20_000)
  kitti_config = dataclasses.replace(syn_config, image_hw=(168, 518), voxel=0.1)
  print(json.dumps({
      "benchmark": "data", "date": time.strftime("%Y-%m-%d"),
      "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
      "one_core": args.one_core, "samples": args.samples,
      "synthetic_2x224x294_20k": _rate(syn, syn_config, builder, args.samples),
      "kitti_real_voxel0.1_20k": _rate(kitti.KittiObject(KITTI), kitti_config, builder,
                                       args.samples),
  }, indent=1))


if __name__ == "__main__":
  main()
