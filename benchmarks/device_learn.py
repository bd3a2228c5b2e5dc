r"""The synthetic training task at an accelerator's batch size, from a carried scene cache.

  python benchmarks/device_learn.py --prepare .scenes [--train-scenes 250]    # here (open3d)
  python benchmarks/device_learn.py --scenes .scenes --out $OUT [--batch 32] [--minutes 5]

`--prepare` renders the `synthetic` config's first --train-scenes training scenes and its 64
held-out scenes into a scene cache folder (data/scene_cache.py; about 130 KiB a scene), to be
carried to a machine without open3d. The run trains `configs/mix.py:synthetic` (the same model,
loss and held-out scenes as `make train`) on those training scenes, each with a fresh
perturbation per example, at --batch, for --steps or --minutes of training, whichever ends
first; evaluates the held-out scenes every --eval-every steps and at the end (head, each level;
median / p90 / worst), prints each table as it has it, and writes results.json, curves.png and
registrations.png to --out. Exits 1 if the cache lacks a scene the run needs (it cannot
render one there).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def synthetic_config():
  spec = importlib.util.spec_from_file_location("mix", os.path.join(HERE, "..", "configs",
                                                                    "mix.py"))
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config("synthetic")


def _sources(cfg, folder: str, train_scenes: int):
  """The config's training and held-out sources read through the cache `folder`."""
  from drs_vpt_jax.data.sources import make_source
  train = dict(cfg.data.sources.synthetic.to_dict(), size=train_scenes, cache=folder)
  held_out = dict(cfg.eval.sources.heldout.to_dict(), cache=folder)
  return make_source(train), make_source(held_out), train, held_out


def prepare(folder: str, train_scenes: int) -> None:
  """Render (or find) the scenes in `folder`; entries of another scene config or generator
  version there are removed: the folder is what travels, and only this digest is read."""
  train, held_out, _, _ = _sources(synthetic_config(), folder, train_scenes)
  for stale in os.listdir(folder):
    if stale != train.digest and len(stale) == 16 and os.path.isdir(os.path.join(folder, stale)):
      print(f"removing {os.path.join(folder, stale)}: scenes of another config or generator",
            flush=True)
      shutil.rmtree(os.path.join(folder, stale))
  start = time.perf_counter()
  for source in (train, held_out):
    for i in range(len(source)):
      source[i]
  size = sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(folder)
             for f in files)
  print(json.dumps({"prepared": folder, "train_scenes": len(train),
                    "heldout_scenes": len(held_out), "mib": size / 2**20,
                    "rendered": train.rendered + held_out.rendered,
                    "seconds": time.perf_counter() - start}), flush=True)


def cached_train_scenes(folder: str) -> int:
  """How many consecutive training scenes (seeds 0, 1, ...) the cache holds; exits if the
  held-out ones are not all there."""
  cfg = synthetic_config()
  train, held_out, _, _ = _sources(cfg, folder, 1)
  n = 0
  while os.path.isfile(train.path(n)):
    n += 1
  missing = [i for i in range(len(held_out)) if not os.path.isfile(held_out.path(i))]
  if n == 0 or missing:
    sys.exit(f"device_learn: the scene cache {held_out.folder} lacks {'training scenes' if n == 0 else ''}"
             f"{' and ' if n == 0 and missing else ''}"
             f"{f'{len(missing)} held-out scenes' if missing else ''}; "
             "prepare it with --prepare (open3d) where open3d is installed")
  return n


def learn_config(args, train_scenes: int):
  cfg = synthetic_config()
  _, _, train, held_out = _sources(cfg, args.scenes, train_scenes)
  cfg.data.sources.synthetic = train
  cfg.eval.sources.heldout = held_out
  cfg.data.pipeline.update(batch_size=args.batch, read_threads=args.read_threads,
                           read_ahead=4 * args.batch)
  cfg.eval.update(every=args.eval_every, batch_size=min(args.batch, 16))
  cfg.eval.batches = 64 // cfg.eval.batch_size
  cfg.optim.update(total_steps=args.steps, warmup_steps=min(100, args.steps // 10))
  cfg.train.update(steps=args.steps, time_limit_s=60.0 * args.minutes, log_every=25,
                   checkpoint_every=args.steps)
  cfg.train.head_refit.examples = 0  # the time-limited run ends before the refit would start
  return cfg


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--prepare", help="render the cache into this folder and exit")
  parser.add_argument("--train-scenes", type=int, default=250)
  parser.add_argument("--scenes", default=".scenes", help="the scene cache folder to read")
  parser.add_argument("--out", default=os.environ.get("OUT", "out/device_learn"))
  parser.add_argument("--workdir", default="/tmp/device_learn")
  parser.add_argument("--batch", type=int, default=32)
  parser.add_argument("--steps", type=int, default=4000)
  parser.add_argument("--minutes", type=float, default=5.0)
  parser.add_argument("--eval-every", type=int, default=500)
  parser.add_argument("--read-threads", type=int, default=12)
  args = parser.parse_args()
  if args.prepare:
    prepare(args.prepare, args.train_scenes)
    return

  import jax
  from drs_vpt_jax import train
  from drs_vpt_jax.utils import cli
  cli.quiet_logs()
  n = cached_train_scenes(args.scenes)
  print(json.dumps({"devices": [str(d) for d in jax.devices()], "jax": jax.__version__,
                    "train_scenes": n, "batch": args.batch}), flush=True)
  cfg = learn_config(args, n)
  shutil.rmtree(args.workdir, ignore_errors=True)  # a fresh run, not a resumed one
  start = time.perf_counter()
  results = train.train(cfg, args.workdir)
  os.makedirs(args.out, exist_ok=True)
  steps = max(r["step"] for r in map(json.loads, open(os.path.join(args.workdir,
                                                                    "metrics.jsonl"))))
  summary = {"benchmark": "device_learn", "date": time.strftime("%Y-%m-%d"),
             "device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
             "batch": args.batch, "train_scenes": n, "steps": steps,
             "examples": steps * args.batch, "wall_s": time.perf_counter() - start,
             "results": results}
  with open(os.path.join(args.out, "device_learn.json"), "w") as f:
    json.dump(summary, f, indent=1)
  for name in ("curves.png", "registrations.png"):
    if os.path.isfile(os.path.join(args.workdir, name)):
      shutil.copy(os.path.join(args.workdir, name), os.path.join(args.out, name))
  print(train.report(results), flush=True)
  print(json.dumps({k: v for k, v in summary.items() if k != "results"}), flush=True)


if __name__ == "__main__":
  main()
