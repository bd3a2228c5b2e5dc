r"""End-to-end latency of `Registrar.register` and its breakdown, for a model preset.

  python benchmarks/register.py [--preset tiny] [--views 1] [--hw 375,1242] [--points 20000]
      [--reps 10]

A KITTI-like problem (an image of --hw resized to the model's aspect bucket at long side 518,
--points scan points from benchmarks/ptv3.py's room) with random params. Prints JSON with
median ms over --reps after compilation:
  - host:    `Registrar.prepare` (validation, image resize, voxel structure, padding);
  - forward: the jitted model without the alignment, device time (block_until_ready);
  - device:  the jitted model with the 3-level x 5-iteration alignment;
  - refine:  device - forward;
  - total:   `register` end to end (prepare + device + copies back to NumPy);
and compile seconds per program, the bucket and the number of programs.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
from timing import median_ms  # benchmarks/timing.py, next to this script
from ptv3 import room  # benchmarks/ptv3.py, next to this script


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--preset", default="tiny")
  parser.add_argument("--views", type=int, default=1)
  parser.add_argument("--hw", default="375,1242")
  parser.add_argument("--points", type=int, default=20_000)
  parser.add_argument("--reps", type=int, default=10)
  args = parser.parse_args()

  import jax
  import jax.numpy as jnp

  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.models.vit import normalize
  from drs_vpt_jax.registrar import Registrar

  config = drs_vpt.preset(args.preset)
  points, grid = room(args.points // 4)  # 4 surface points per voxel
  registrar = Registrar(config, drs_vpt.init_params(config, jax.random.key(0))["params"],
                        grid_size=grid, max_points=args.points)
  h, w = (int(x) for x in args.hw.split(","))
  rng = np.random.default_rng(0)
  images = rng.integers(0, 255, (args.views, h, w, 3), np.uint8)
  K = np.tile([[0.6 * w, 0.0, w / 2], [0.0, 0.6 * w, h / 2], [0.0, 0.0, 1.0]], (args.views, 1, 1))

  start = time.perf_counter()
  prepared = registrar.prepare(images, K, points)
  batch = (jnp.asarray(prepared.images[None]), jnp.asarray(prepared.intrinsics[None]),
           jax.tree.map(jnp.asarray, prepared.scan))
  registrar.run([prepared])
  compile_device_s = time.perf_counter() - start
  forward = jax.jit(lambda p, im, k, s: registrar.model.apply({"params": p}, normalize(im), k, s,
                                                              align=False))
  start = time.perf_counter()
  forward = forward.lower(registrar.params, *batch).compile()
  compile_forward_s = time.perf_counter() - start

  block = lambda out: jax.block_until_ready(out.T_cam0_scan)
  times = {
      "host_ms": median_ms(lambda: registrar.prepare(images, K, points), args.reps),
      "forward_ms": median_ms(lambda: block(forward(registrar.params, *batch)), args.reps),
      "device_ms": median_ms(lambda: block(registrar.run([prepared])), args.reps),
      "total_ms": median_ms(lambda: registrar.register(images, K, points), args.reps)}
  times["refine_ms"] = times["device_ms"] - times["forward_ms"]
  print(json.dumps({
      "preset": args.preset, "backend": jax.default_backend(), "cpu": platform.processor(),
      "views": args.views, "image_hw_in": [h, w], "image_hw_model": list(prepared.images.shape[1:3]),
      "points": args.points, "voxels": int(prepared.scan["valid_0"].sum()),
      "bucket": prepared.bucket, "programs": registrar.num_programs, "reps": args.reps,
      "compile_s": {"register": compile_device_s, "forward_only": compile_forward_s}} | times,
      indent=1))


if __name__ == "__main__":
  main()
