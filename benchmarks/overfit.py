r"""Overfit check: can the model learn registration on a handful of scenes?

  python benchmarks/overfit.py [--config configs/mix.py:synthetic] [--scenes 8] [--steps 600]
      [--workdir out/overfit] [--target 0.3] [--config.model.overrides.sonata_frozen=False ...]

Trains the config on its first `scenes` training scenes, with a fresh perturbation every step,
then scores the scan-pose head (and each refinement level) on new perturbations of the same
scenes against the prior, the unperturbed extrinsic a model that learnt nothing would answer.
A network that can register memorises this; the target is a head median of at most `target`
x the prior's, in rotation and in translation. The config's head refit runs as in training
(`train.head_refit`: its examples are fresh perturbations of the same scenes; the head before
it is the evaluation at `steps` in metrics.jsonl; --config.train.head_refit.examples=0 leaves
it out). Prints JSON; exits 1 when the target is missed.
"""

from __future__ import annotations

import json
import sys

from absl import app, flags
from ml_collections import config_flags

FLAGS = flags.FLAGS


def overfit_config(cfg, scenes: int, steps: int, eval_perturbations: int = 8):
  """`cfg` trained on `scenes` scenes and scored on `eval_perturbations` new perturbations of
  each of them, once, at the end."""
  (name, spec), = cfg.data.sources.items()
  spec.size = scenes
  same = dict(spec.to_dict(), split="train")
  cfg.eval.sources = {"same_scenes": same}
  cfg.eval.batches = scenes * eval_perturbations // cfg.eval.batch_size
  cfg.eval.every = steps
  cfg.train.steps = cfg.optim.total_steps = steps
  cfg.train.checkpoint_every = steps
  cfg.optim.warmup_steps = min(cfg.optim.warmup_steps, steps // 10)
  del name
  return cfg


def summary(results: dict[str, float], target: float) -> dict:
  """Head, levels and prior medians, the head's ratios to the prior and whether it passes."""
  get = lambda pose, metric: results[f"eval/same_scenes/{pose}/{metric}_median"]
  poses = sorted({k.split("/")[2] for k in results if k.startswith("eval/same_scenes/")})
  out = {p: {"rot_deg": get(p, "rot_deg"), "trans_m": get(p, "trans_m")} for p in poses}
  ratio = {m: out["head"][m] / max(out["prior"][m], 1e-9) for m in ("rot_deg", "trans_m")}
  return {"medians": out, "head_over_prior": ratio, "target": target,
          "passed": all(r <= target for r in ratio.values())}


def main(argv):
  del argv
  from drs_vpt_jax import parallel, train  # noqa: PLC0415
  from drs_vpt_jax.utils import cli  # noqa: PLC0415

  cli.quiet_logs()  # no Orbax INFO lines (as train.py)
  parallel.initialize()
  cfg = overfit_config(FLAGS.config, FLAGS.scenes, FLAGS.steps)
  result = summary(train.train(cfg, FLAGS.workdir), FLAGS.target) | {
      "scenes": FLAGS.scenes, "steps": FLAGS.steps, "variant": cfg.variant}
  print(json.dumps(result, indent=1), flush=True)
  if not result["passed"]:
    print(f"overfit: the head is above {FLAGS.target} x the prior", file=sys.stderr)
    sys.exit(1)


if __name__ == "__main__":
  config_flags.DEFINE_config_file("config", "configs/mix.py:synthetic", "Training config.")
  flags.DEFINE_integer("scenes", 8, "Training scenes to memorise.")
  flags.DEFINE_integer("steps", 600, "Training steps.")
  flags.DEFINE_float("target", 0.3, "Pass: head median <= target x the prior's.")
  flags.DEFINE_string("workdir", "out/overfit", "Checkpoints and metrics (delete to restart).")
  app.run(main)
