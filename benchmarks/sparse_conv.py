r"""Sonata's xCPE convolution on one CPU thread: dense against the existing-neighbour kernel;
prints JSON.

  XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
    taskset -c 0 python benchmarks/sparse_conv.py [--reps 3] [--encoder]

For each cloud (the shared KITTI sweeps at a 10 cm grid, and benchmarks/ptv3.py's room at
about 5,500 voxels) and each of Sonata's five stages at its width (48 ... 512 channels), the
submanifold 3x3x3 convolution of the stage's voxels, random weights: the dense form
(`ptv3._conv_as_one_matmul`, [N, 27 C] x [27 C, C]), the kernel over the neighbours that exist
(`sparse_conv.subm_conv_cpu`) and, when spconv is importable (it is not a dependency), spconv's
`SubMConv3d` on the same voxels with its rulebook built beforehand, torch on one thread.
Medians; multiply-adds counted over the rows' real neighbours (sparse, spconv) or all 27 slots
of every padded row (dense). With --encoder, the whole Sonata encoder forward (full config)
with `sparse_cpe` on and off, side by side in one process.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

from ptv3 import encoder_inputs, room  # benchmarks/ptv3.py, next to this script
from timing import median_ms  # benchmarks/timing.py

REAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "realdata")
CLOUDS = {"kitti 000000": "kitti_object/training/velodyne/000000.bin",
          "kitti_more 000003": "kitti_object_more/training/velodyne/000003.bin"}
CHANNELS = (48, 96, 192, 384, 512)


def _cloud(name: str) -> tuple[np.ndarray, float]:
  """(points, grid size) of a named cloud: a shared KITTI sweep at 10 cm, the room, or the
  scan of synthetic scene 0 at the pipeline's grid (`ptv3_host.prepare`)."""
  if name == "room":
    return room(5750)
  if name == "synthetic":
    from drs_vpt_jax.data import synthetic
    from drs_vpt_jax.models.ptv3_host.grid_sample import adaptive_grid_size
    points = synthetic.render_sample(0).points.astype(np.float64)
    return points, adaptive_grid_size(points, True)
  points = np.fromfile(os.path.join(REAL, CLOUDS[name]), np.float32).reshape(-1, 4)[:, :3]
  return points.astype(np.float64), 0.1


def _spconv(grid_coord: np.ndarray, x: np.ndarray, W: np.ndarray, b: np.ndarray, reps: int
            ) -> tuple[float, np.ndarray] | None:
  """(median ms, output) of spconv's SubMConv3d with the same weights; None without spconv."""
  try:
    import spconv.pytorch as spconv
    import torch
  except ImportError:
    return None
  torch.set_num_threads(1)
  c = x.shape[1]
  conv = spconv.SubMConv3d(c, c, 3, padding=1, bias=True, indice_key="cpe")
  with torch.no_grad():  # spconv's [C_out, kx, ky, kz, C_in]; offset k = 9 dx + 3 dy + dz
    conv.weight.copy_(torch.from_numpy(W.reshape(3, 3, 3, c, c).transpose(4, 0, 1, 2, 3).copy()))
    conv.bias.copy_(torch.from_numpy(b))
  idx = np.concatenate([np.zeros((len(grid_coord), 1)), grid_coord], 1).astype(np.int32)
  tensor = spconv.SparseConvTensor(torch.from_numpy(x), torch.from_numpy(idx),
                                   (grid_coord.max(0) + 1).tolist(), 1)
  with torch.no_grad():
    tensor = conv(tensor).replace_feature(torch.from_numpy(x))  # the rulebook, built once
    return median_ms(lambda: conv(tensor), reps), conv(tensor).features.numpy()


def conv_rows(name: str, reps: int) -> list[dict]:
  import jax
  from drs_vpt_jax.models import ptv3, sparse_conv
  from drs_vpt_jax.models.ptv3_host import structure as st
  if not sparse_conv.available():
    raise SystemExit("the sparse convolution kernel did not build (see the warning above)")
  coord, grid = _cloud(name)
  s = st.build_structure(coord, grid, st.order_permutations(0))
  padded = st.pad_structure(s, st.choose_bucket(s), len(coord))
  rng = np.random.default_rng(0)
  dense, sparse = jax.jit(ptv3._conv_as_one_matmul), jax.jit(sparse_conv.subm_conv_cpu)
  rows = []
  for stage, c in enumerate(CHANNELS):
    neighbours = padded[f"neighbours_{stage}"]
    cap, n = len(neighbours), s.stages[stage].size
    pairs = int((s.stages[stage].neighbours < n).sum())
    x = np.zeros((cap, c), np.float32)
    x[:n] = rng.normal(size=(n, c))
    W = (rng.normal(size=(27 * c, c)) / np.sqrt(27 * c)).astype(np.float32)
    b = rng.normal(size=c).astype(np.float32)
    args = (x, neighbours, W, b)
    run = lambda f: jax.block_until_ready(f(*args))
    ref, out = np.asarray(run(dense)), np.asarray(run(sparse))
    row = {"cloud": name, "stage": stage, "voxels": n, "cap": cap, "channels": c,
           "neighbours_per_voxel": pairs / n, "dense_gmac": cap * 27 * c * c / 1e9,
           "sparse_gmac": pairs * c * c / 1e9,
           "max_rel_err": float(np.abs(out - ref).max() / np.abs(ref).max()),
           "dense_ms": median_ms(lambda: run(dense), reps),
           "sparse_ms": median_ms(lambda: run(sparse), reps)}
    row["dense_over_sparse"] = row["dense_ms"] / row["sparse_ms"]
    reference = _spconv(s.stages[stage].grid_coord, x[:n], W, b, reps)
    if reference is not None:
      ms, y = reference
      row |= {"spconv_ms": ms, "spconv_over_sparse": ms / row["sparse_ms"],
              "spconv_max_rel_err": float(np.abs(y - out[:n]).max() / np.abs(y).max())}
    rows.append(row)
    print(json.dumps(row), file=sys.stderr, flush=True)
  return rows


def encoder_row(name: str, reps: int) -> dict:
  import dataclasses
  import jax
  from drs_vpt_jax.models import ptv3
  s, caps, padded, feat = encoder_inputs(*_cloud(name))
  row = {"cloud": name, "voxels": s.stages[0].size, "caps": list(caps)}
  params, outputs = None, {}
  for sparse in (False, True):
    model = ptv3.Sonata(dataclasses.replace(ptv3.PTv3Config(), sparse_cpe=sparse))
    params = params or jax.jit(model.init)(jax.random.key(0), feat, padded)["params"]
    fwd = jax.jit(lambda p, f, t: model.apply({"params": p}, f, t)[0])
    outputs[sparse] = np.asarray(fwd(params, feat, padded))
    row["sparse_s" if sparse else "dense_s"] = median_ms(
        lambda: fwd(params, feat, padded).block_until_ready(), reps) / 1e3
  ref = outputs[False]
  row["max_rel_err"] = float(np.abs(outputs[True] - ref).max() / np.abs(ref).max())
  row["dense_over_sparse"] = row["dense_s"] / row["sparse_s"]
  print(json.dumps(row), file=sys.stderr, flush=True)
  return row


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--reps", type=int, default=3)
  parser.add_argument("--clouds", default="kitti 000000,kitti_more 000003,room")
  parser.add_argument("--encoder", action="store_true", help="also time the whole encoder")
  args = parser.parse_args()
  clouds = args.clouds.split(",")
  result = {"benchmark": "sparse_conv", "date": time.strftime("%Y-%m-%d"),
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "conv": [r for name in clouds for r in conv_rows(name, args.reps)]}
  if args.encoder:
    result["encoder"] = [encoder_row(name, args.reps) for name in clouds]
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
