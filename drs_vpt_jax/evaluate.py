r"""Evaluate a trained model on a benchmark protocol.

  python -m drs_vpt_jax.evaluate --config configs/eval/synthetic.py --checkpoint out/train_synthetic
  python -m drs_vpt_jax.evaluate --config configs/eval/kitti_odometry.py --checkpoint DIR \
      --config.root=/data/kitti_odometry [--config.max_samples=200] [--out DIR]

For every source of the config (a split, a scene or a room) and every sample index i: the
reader's sample becomes the benchmark problem (`evaluation.protocols.prepare_sample`: voxel,
point budget, the perturbation seeded by i, the protocol's image), the `Registrar` registers
it, and `evaluation.metrics` scores the raw scan-pose head and the pose after each pyramid
level against the ground truth. A level whose Gauss-Newton solve reported a failure counts as
a failure: it is never a hit, and its mean/median error is the raw head's (the pose the
refinement started from). Writes DIR/results.json (per-sample errors, per-scene summaries,
the aggregate rows) and DIR/results.md (tables laid out as the paper's), and prints the table
of the refined pose. Which baseline computes what, and how ours differs: the docstrings of
configs/eval/*.py and ../shared/reference/eval_protocols.md.
"""

from __future__ import annotations

import json
import os
import sys
from typing import Any

from absl import flags
import numpy as np
from ml_collections import config_flags
import tqdm

from drs_vpt_jax.data.sources import make_source
from drs_vpt_jax.evaluation import metrics
from drs_vpt_jax.evaluation.protocols import Protocol, prepare_sample, protocol_from_config
from drs_vpt_jax.utils import cli


def registrar_for(cfg, image_hw: tuple[int, int], checkpoint: str | None, params: str | None):
  """A Registrar that keeps the protocol's image size and point budget."""
  from drs_vpt_jax.data.transforms import aspect_sizes  # noqa: PLC0415
  from drs_vpt_jax.registrar import Registrar  # noqa: PLC0415
  protocol = protocol_from_config(cfg.protocol)
  kwargs = {"image_sizes": (tuple(image_hw),) + aspect_sizes(protocol.model_long_side),
            "max_points": protocol.point_budget}
  if checkpoint:
    return Registrar.from_checkpoint(checkpoint, **kwargs)
  if params:
    return Registrar.from_params(params, cfg.model.preset, cfg.model.overrides.to_dict(),
                                 grid_size=cfg.grid_size, **kwargs)
  raise ValueError("give --checkpoint DIR (a training workdir) or --params DIR (converted weights)")


def register_source(make_registrar, protocol: Protocol, source, count: int, batch_size: int,
                    desc: str) -> dict[str, np.ndarray]:
  """Poses of `count` samples: T_gt [N, 4, 4], T_head [N, 4, 4], T_levels [L, N, 4, 4],
  failed_levels [L, N] (a level failed, or any before it)."""
  out: dict[str, list] = {"T_gt": [], "T_head": [], "T_levels": [], "failed": []}
  registrar = None
  with tqdm.tqdm(total=count, desc=desc, unit="pair", file=sys.stderr) as bar:
    for start in range(0, count, batch_size):
      samples = [prepare_sample(protocol, source[i], i)
                 for i in range(start, min(start + batch_size, count))]
      registrar = registrar or make_registrar(samples[0].image_hw)
      results = registrar.register_batch([(s.images, s.intrinsics, s.points) for s in samples])
      for s, r in zip(samples, results):
        out["T_gt"].append(s.T_cam0_scan)
        out["T_head"].append(r.T_init)
        out["T_levels"].append(r.T_levels)
        out["failed"].append(r.failed_levels)
      bar.update(len(samples))
  arrays = {k: np.asarray(v, np.float64) for k, v in out.items() if k != "failed"}
  arrays["T_levels"] = np.swapaxes(arrays["T_levels"], 0, 1)
  arrays["failed_levels"] = np.logical_or.accumulate(np.asarray(out["failed"], bool).T, axis=0)
  return arrays


def score(poses: dict[str, np.ndarray], protocol: Protocol) -> dict[str, dict[str, Any]]:
  """{pose name: per-pair errors} for the raw head and each level."""
  scored = {"head": metrics.pose_errors(poses["T_head"], poses["T_gt"], T_init=poses["T_head"])}
  for i, (T, failed) in enumerate(zip(poses["T_levels"], poses["failed_levels"])):
    scored[f"level_{i}"] = metrics.pose_errors(T, poses["T_gt"], failed, T_init=poses["T_head"])
  return scored


def summarize(errors: dict[str, dict[str, dict]], protocol: Protocol,
              groups: dict[str, tuple[str, ...]]) -> dict[str, dict]:
  """{pose: per_scene_table} over scenes (or over `groups` of scenes, pooled within a group)."""
  tables = {}
  for pose in next(iter(errors.values())):
    by_scene = {scene: errors[scene][pose] for scene in errors}
    if groups:
      by_scene = {g: metrics.pool_errors([by_scene[s] for s in members])
                  for g, members in groups.items()}
    summaries = {scene: metrics.summarize(e, None, protocol.thresholds, protocol.translation)
                 for scene, e in by_scene.items()}
    pooled = metrics.summarize(metrics.pool_errors(list(by_scene.values())), None,
                               protocol.thresholds, protocol.translation)
    tables[pose] = metrics.per_scene_table(summaries, pooled)
  return tables


def evaluate(cfg, checkpoint: str | None = None, params: str | None = None) -> dict:
  """Run the benchmark of `cfg`; returns {"protocol", "tables", "errors"}."""
  protocol = protocol_from_config(cfg.protocol)
  holder: dict[str, Any] = {}

  def make_registrar(image_hw):
    if "registrar" not in holder:
      holder["registrar"] = registrar_for(cfg, image_hw, checkpoint, params)
    return holder["registrar"]

  errors = {}
  for scene, spec in cfg.sources.items():
    source = make_source(spec)
    count = len(source) if cfg.max_samples is None else min(len(source), cfg.max_samples)
    poses = register_source(make_registrar, protocol, source, count, cfg.batch_size, scene)
    errors[scene] = score(poses, protocol)
  tables = summarize(errors, protocol, {k: tuple(v) for k, v in cfg.groups.items()})
  return {"protocol": dict(cfg.protocol), "tables": tables, "errors": errors}


def markdown(results: dict, layout: str, name: str) -> str:
  titles = {"head": "raw scan-pose head"}
  levels = [p for p in results["tables"] if p.startswith("level_")]
  titles |= {p: f"refined, after pyramid level {p[6:]}" for p in levels}
  order = [levels[-1], "head"] + levels[:-1]
  return "\n".join(metrics.markdown_table(results["tables"][p], layout,
                                          f"{name}: {titles[p]}") for p in order)


def _jsonable(x):
  if isinstance(x, dict):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, np.ndarray):
    return _jsonable(x.tolist())
  if isinstance(x, (float, np.floating)):
    return None if not np.isfinite(x) else float(x)  # JSON has no inf: null
  if isinstance(x, np.integer):
    return int(x)
  if isinstance(x, np.bool_):
    return bool(x)
  return x


def write(results: dict, out_dir: str, layout: str, name: str) -> tuple[str, str]:
  os.makedirs(out_dir, exist_ok=True)
  json_path, md_path = os.path.join(out_dir, "results.json"), os.path.join(out_dir, "results.md")
  with open(json_path, "w") as f:
    json.dump(_jsonable(results), f, indent=1)
  with open(md_path, "w") as f:
    f.write(markdown(results, layout, name))
  return json_path, md_path


def main(argv):
  del argv
  cli.quiet_logs()
  cfg, f = flags.FLAGS.config, flags.FLAGS
  checkpoint = f.checkpoint or cfg.get("checkpoint")
  out = f.out or os.path.join(checkpoint or f.params or ".", "eval", cfg.name)
  try:
    results = evaluate(cfg, checkpoint, f.params)
  except (ValueError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  paths = write(results, out, cfg.table, cfg.name)
  print(markdown(results, cfg.table, cfg.name).split("\n\n**")[0])
  print(f"wrote {paths[0]} and {paths[1]}")
  return 0


FLAGS_HELP = """\
  --config FILE[:VARIANT]  the benchmark config (configs/eval/*.py; required)
  --checkpoint DIR         a training workdir to evaluate
  --params DIR             converted weights instead of --checkpoint
  --out DIR                output folder (default CHECKPOINT/eval/NAME)"""

if __name__ == "__main__":
  config_flags.DEFINE_config_file("config", None, "Benchmark config (configs/eval/*.py).")
  flags.DEFINE_string("checkpoint", None, "Training workdir to evaluate.")
  flags.DEFINE_string("params", None, "Converted weights folder (instead of --checkpoint).")
  flags.DEFINE_string("out", None, "Output folder (default CHECKPOINT/eval/NAME).")
  cli.run(lambda argv: sys.exit(main(argv)), __doc__, "configs/eval/synthetic.py", FLAGS_HELP,
          "python -m drs_vpt_jax.evaluate --config configs/eval/synthetic.py "
          "--checkpoint out/train_synthetic --config.max_samples=16")
