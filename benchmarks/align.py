r"""Speed of the Gauss-Newton alignment on this machine; prints one JSON object.

  python benchmarks/align.py [--reps 20] [--points 5000,20000,50000] [--batches 1,8] [--torch]

For each thread setting (1 thread pinned to one core, then all cores), K (scan points) and
batch size, a fresh worker process (so earlier cases' memory cannot slow later ones) measures,
with D = 24 channels and a 392x518 finest map (levels 1/4, 1/2, 1):
  - iter_ms: one GN iteration at the finest level (linearise, IRLS, solve, update), median,
    as the refinement runs it (on CPU the fused normal equations, align/fused.py);
  - iter_ms_xla: the same iteration on XLA's ops (`AlignConfig(fused_cpu=False)`);
  - refine_ms: the full 3-level x 5-iteration refinement, median;
  - flops and bytes per iteration of the XLA path from XLA's cost analysis (it cannot see
    into the fused custom call; XLA counts a gather's whole
    operand, so its bytes overstate the traffic), the compulsory traffic (points, point
    features and weights once, four feature taps and four confidence taps per point), and the
    fraction of the machine's bound, max(flops / peak, compulsory bytes / bandwidth) with both
    peaks measured here, that the XLA path's median reaches (`fraction_of_bound`; the fused
    pass does less arithmetic than XLA counts, so for it only the memory bound is taken:
    `fraction_of_memory_bound`, above 1 where the data stay in cache);
  - with --torch, the same iteration in PyTorch as PixLoc computes it (benchmarks/pixloc_torch.py),
    in the same process, and the speed-ups of both JAX paths over it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

SINGLE_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def _times_ms(fn, reps: int) -> np.ndarray:
  fn()  # warm-up (compilation, caches)
  times = []
  for _ in range(reps):
    start = time.perf_counter()
    fn()
    times.append(time.perf_counter() - start)
  return np.asarray(times) * 1e3


def _median_ms(fn, reps: int) -> float:
  return float(np.median(_times_ms(fn, reps)))


def _machine_bounds(reps: int) -> dict:
  """Measured peak: float32 matmul GFLOP/s and streaming bandwidth GB/s, under XLA."""
  import jax
  import jax.numpy as jnp
  a = jnp.ones((1024, 1024), jnp.float32)
  mm = jax.jit(lambda x: x @ x)
  t_mm = _median_ms(lambda: mm(a).block_until_ready(), reps) / 1e3
  big = jnp.ones((64 * 2**20 // 4,), jnp.float32)  # 64 MiB, well past the caches
  scale = jax.jit(lambda x: x * 1.0001)
  t_bw = _median_ms(lambda: scale(big).block_until_ready(), reps) / 1e3
  return {"peak_gflops": 2 * 1024**3 / t_mm / 1e9, "bandwidth_gbs": 2 * big.nbytes / t_bw / 1e9}


def _worker(args) -> dict:
  import jax
  from drs_vpt_jax import align
  from drs_vpt_jax import geometry as geo
  from drs_vpt_jax.align import synthetic

  bounds = _machine_bounds(args.reps)
  config = align.AlignConfig(normalize_features=False)
  rows = []
  for batch in args.batches:
    for n in args.points:
      d = 24
      p = synthetic.make_problem(0, batch=batch, num_points=n, dim=d, image_hw=(392, 518))
      T0 = synthetic.perturb(p.T_gt, 5.0, 0.8, np.random.default_rng(1))
      fine = p.levels[-1]
      K_fine = align.level_intrinsics(p.K, p.image_hw, fine.image_features.shape[1:3])

      def iteration(T, P, level, K, config=config):
        xi, ok, _ = align.gn_step(T, P, level, K, 0.0, config)
        return geo.matmul(geo.se3_exp(xi), T), ok

      xla = dataclasses.replace(config, fused_cpu=False)
      step = jax.jit(jax.vmap(iteration))
      step_xla = jax.jit(jax.vmap(lambda *a: iteration(*a, config=xla)))
      step_args = (T0, p.points, fine, K_fine)
      # XLA counts a loop body once, so count the same arithmetic without point blocking.
      one_block = dataclasses.replace(xla, chunk_size=n)
      cost = jax.jit(jax.vmap(lambda *a: iteration(*a, config=one_block))).lower(
          *step_args).compile().cost_analysis()
      cost = cost[0] if isinstance(cost, list) else cost
      refine = jax.jit(lambda T, P, lv, K: align.refine(T, P, lv, K, p.image_hw, config))
      iter_times = _times_ms(lambda: step(*step_args)[0].block_until_ready(), args.reps)
      row = {
          "batch": batch, "points": n,
          "iter_ms": float(np.median(iter_times)), "iter_ms_min": float(iter_times.min()),
          "iter_ms_xla": _median_ms(lambda: step_xla(*step_args)[0].block_until_ready(),
                                    args.reps),
          "refine_ms": _median_ms(
              lambda: refine(T0, p.points, p.levels, p.K).T_cam_scan.block_until_ready(),
              max(3, args.reps // 4)),
          "flops_per_iter": float(cost.get("flops", float("nan"))),
          "bytes_per_iter": float(cost.get("bytes accessed", float("nan"))),
          "compulsory_bytes_per_iter": 4.0 * batch * n * (3 + d + 1 + 4 * d + 4),
      }
      bound_s = max(row["flops_per_iter"] / (bounds["peak_gflops"] * 1e9),
                    row["compulsory_bytes_per_iter"] / (bounds["bandwidth_gbs"] * 1e9))
      row["fraction_of_bound"] = bound_s / (row["iter_ms_xla"] / 1e3)
      row["fraction_of_memory_bound"] = (row["compulsory_bytes_per_iter"] / (
          bounds["bandwidth_gbs"] * 1e9)) / (row["iter_ms"] / 1e3)
      if args.torch:
        row["torch_iter_ms"] = _torch_iter_ms(p, step_args, args.reps, args.threads)
        row["speedup_vs_torch"] = row["torch_iter_ms"] / row["iter_ms"]
        row["speedup_vs_torch_xla"] = row["torch_iter_ms"] / row["iter_ms_xla"]
      rows.append(row)
      print(json.dumps(row), file=sys.stderr, flush=True)
  return {"threads": args.threads, "bounds": bounds, "rows": rows}


def _torch_iter_ms(p, step_args, reps: int, threads: int) -> float:
  import torch
  sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
  from pixloc_torch import gn_iteration
  torch.set_num_threads(threads)
  T0, P, level, K = step_args
  T0, P, K, fp, wp = (torch.from_numpy(np.asarray(x)) for x in
                      (T0, P, K, level.point_features, level.point_weights))
  fmap = torch.from_numpy(np.asarray(level.image_features)).permute(0, 3, 1, 2).contiguous()
  wmap = torch.from_numpy(np.asarray(level.image_weights))[:, None].contiguous()
  R, t = T0[:, :3, :3].contiguous(), T0[:, :3, 3].contiguous()
  with torch.no_grad():
    return _median_ms(lambda: gn_iteration(R, t, P, fp, wp, fmap, wmap, K), reps)


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--reps", type=int, default=20)
  parser.add_argument("--points", type=lambda s: [int(x) for x in s.split(",")],
                      default=[5000, 20000, 50000])
  parser.add_argument("--batches", type=lambda s: [int(x) for x in s.split(",")], default=[1, 8])
  parser.add_argument("--torch", action="store_true", help="also time the PyTorch iteration")
  parser.add_argument("--threads", type=int, default=0, help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.threads:  # worker
    print(json.dumps(_worker(args)))
    return

  results = []
  for threads in (1, os.cpu_count()):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    prefix = [sys.executable, __file__, f"--threads={threads}", f"--reps={args.reps}"]
    if threads == 1:
      env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + SINGLE_THREAD_FLAGS).strip()
      env["OMP_NUM_THREADS"] = "1"
      prefix = ["taskset", "-c", "0"] + prefix
    merged = None
    for batch in args.batches:
      for n in args.points:
        cmd = prefix + [f"--points={n}", f"--batches={batch}"] + (["--torch"] if args.torch else [])
        out = subprocess.run(cmd, env=env, check=True, stdout=subprocess.PIPE, text=True).stdout
        one = json.loads(out.strip().splitlines()[-1])
        merged = one if merged is None else {**merged, "rows": merged["rows"] + one["rows"]}
    results.append(merged)
  print(json.dumps({"benchmark": "align", "date": time.strftime("%Y-%m-%d"),
                    "machine": f"{platform.processor() or platform.machine()}, "
                               f"{os.cpu_count()} cores", "D": 24, "finest_hw": [392, 518],
                    "levels": [0.25, 0.5, 1.0], "iters_per_level": 5, "results": results},
                   indent=1))


if __name__ == "__main__":
  main()
