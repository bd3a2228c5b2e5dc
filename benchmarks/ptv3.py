r"""Sonata/PTv3 on this machine: host structure time and encoder forward; prints JSON.

  python benchmarks/ptv3.py [--sizes 5000,20000,50000,100000] [--reps 3]

Host structure (grid sampling, 4 serializations, patch, neighbour and pooling tables for all 5
stages, then padding) on one core: the shared KITTI sweep (~115k points) at a 10 cm grid, and
room-like clouds (the surface of a 10 x 8 x 3 m box, 4 raw points per voxel, the grid chosen for
about K voxels, so pooling shrinks them about 4x per stage as real dense scans). Encoder forward (full Sonata config, random weights, float32, all cores) on the same
clouds, each in a fresh process so peak RSS is per size; the growth exponent is the slope of
log(time) against log(voxels). The first size (default 5,750 raw -> ~5.5k voxels, the size the
PyTorch reference was timed at) is also run on one thread.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import numpy as np

from timing import median_ms  # benchmarks/timing.py, next to this script

KITTI = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "realdata",
                     "kitti_object", "training", "velodyne", "000000.bin")


ROOM = np.array([10.0, 8.0, 3.0])


def room(num_voxels: int, seed: int = 0) -> tuple[np.ndarray, float]:
  """A densely sampled box surface (4 points per voxel) and the grid giving ~num_voxels voxels."""
  rng = np.random.default_rng(seed)
  area = np.array([ROOM[1] * ROOM[2], ROOM[0] * ROOM[2], ROOM[0] * ROOM[1]])
  n = 4 * num_voxels
  axis = rng.choice(3, n, p=area / area.sum())
  p = rng.uniform(0, 1, (n, 3)) * ROOM
  p[np.arange(n), axis] = rng.integers(0, 2, n) * ROOM[axis]
  return p, float(np.sqrt(2 * area.sum() / num_voxels))


def host(coord: np.ndarray, grid: float, reps: int) -> dict:
  from drs_vpt_jax.models.ptv3_host import structure as st
  perms = st.order_permutations(0)
  build = lambda: st.build_structure(coord, grid, perms)
  s = build()
  caps = st.choose_bucket(s)
  seconds = median_ms(lambda: st.pad_structure(build(), caps, len(coord)), reps) / 1e3
  return {"raw_points": len(coord), "voxels": s.stages[0].size,
          "stage_sizes": [x.size for x in s.stages], "caps": list(caps), "host_s": seconds}


def encoder_inputs(coord: np.ndarray, grid: float):
  """(structure, caps, padded device tables, random level-0 features) of one cloud."""
  import jax
  import jax.numpy as jnp
  from drs_vpt_jax.models.ptv3_host import structure as st
  s = st.build_structure(coord, grid, st.order_permutations(0))
  caps = st.choose_bucket(s)
  padded = jax.tree.map(jnp.asarray, st.pad_structure(s, caps, len(coord)))
  feat = jnp.zeros((caps[0], 9)).at[:s.stages[0].size].set(
      jnp.asarray(np.random.default_rng(0).normal(size=(s.stages[0].size, 9)), jnp.float32))
  return s, caps, padded, feat


def encoder_worker(num_points: int, reps: int) -> dict:
  import jax
  from drs_vpt_jax.models import ptv3
  s, caps, padded, feat = encoder_inputs(*room(num_points))
  model = ptv3.Sonata()
  params = jax.jit(model.init)(jax.random.key(0), feat, padded)["params"]
  fwd = jax.jit(lambda p, f, t: model.apply({"params": p}, f, t)[0])
  start = time.perf_counter()
  fwd(params, feat, padded).block_until_ready()
  first = time.perf_counter() - start
  seconds = median_ms(lambda: fwd(params, feat, padded).block_until_ready(), reps) / 1e3
  return {"raw_points": num_points, "voxels": s.stages[0].size, "caps": list(caps),
          "forward_s": seconds, "first_call_s": first,
          "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--sizes", default="5750,20000,50000,100000")
  parser.add_argument("--reps", type=int, default=3)
  parser.add_argument("--worker", type=int, default=0, help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.worker:
    print(json.dumps(encoder_worker(args.worker, args.reps)))
    return
  sizes = [int(x) for x in args.sizes.split(",")]
  os.sched_setaffinity(0, {0})  # host structure on one core
  host_rows = [host(*room(n), args.reps) | {"cloud": f"room ~{n} voxels"} for n in sizes]
  if os.path.exists(KITTI):
    sweep = np.fromfile(KITTI, np.float32).reshape(-1, 4)[:, :3]
    host_rows.append(host(sweep, 0.10, args.reps) | {"cloud": "KITTI 000000, 10 cm"})
  os.sched_setaffinity(0, set(range(os.cpu_count())))
  def worker(n, single_thread=False):
    cmd = [sys.executable, __file__, f"--worker={n}", f"--reps={args.reps}"]
    env = dict(os.environ)
    if single_thread:
      cmd = ["taskset", "-c", "0"] + cmd
      env["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True, env=env).stdout
    return json.loads(out.strip().splitlines()[-1]) | {"threads": 1 if single_thread else os.cpu_count()}

  enc_rows = [worker(n) for n in sizes]
  single = worker(sizes[0], single_thread=True)
  v = np.log([r["voxels"] for r in enc_rows])
  growth = float(np.polyfit(v, np.log([r["forward_s"] for r in enc_rows]), 1)[0]) if len(v) > 1 else None
  hv = np.log([r["voxels"] for r in host_rows[:len(sizes)]])
  host_growth = float(np.polyfit(hv, np.log([r["host_s"] for r in host_rows[:len(sizes)]]), 1)[0]) \
      if len(sizes) > 1 else None
  print(json.dumps({"benchmark": "ptv3", "date": time.strftime("%Y-%m-%d"),
                    "machine": f"{platform.processor() or platform.machine()}, "
                               f"{os.cpu_count()} cores", "host": host_rows,
                    "host_growth_exponent": host_growth, "encoder": enc_rows,
                    "encoder_single_thread": single,
                    "encoder_growth_exponent": growth}, indent=1))


if __name__ == "__main__":
  main()
