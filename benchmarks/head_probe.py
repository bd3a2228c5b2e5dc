r"""What the scan-pose head can read from the point tokens, alone (issue 36's head plateau).

  python benchmarks/head_probe.py [--train 2000] [--steps 3000] [--blocks 0]
      [--features sonata,input,sonata_fourier] [--config configs/mix.py:synthetic]

Caches the point tokens of `train` training examples and of the 64 held-out scenes of the
synthetic config (one fresh perturbation each, in the scan's sensor frame), then trains only a
pose head on them: the token features -> LayerNorm -> Dense(dim) -> `blocks` transformer
blocks over the tokens (0: none, the trunk's local blocks otherwise) -> `PoseHead`, with the
model's L_rot + scale-normalised L_translation (the true scene scale, so no scale head is in
the way). No image. Token features, per `--features` entry:

  sonata          Sonata at its random initialisation, frozen (what the synthetic config's trunk
                  receives)
  input           Sonata's input features at the token voxels (coord / scale, 0, normal)
  sonata_fourier  sonata, plus sin / cos of the coord / scale at `--frequencies` octaves
  sonata_coord    sonata, plus coord / scale
  sonata_plus_input  sonata through the LayerNorm and Dense, plus its own Dense of input
                  (the model's `point_input_embed`)
  trunk           with `--checkpoint`: that trained model's trunk outputs at the point tokens
                  (what its scan-pose head reads; the image enters through the trunk)

With `--checkpoint DIR` (a training workdir) the examples, Sonata and the model are that run's
(its config replaces `--config`): whether the trained trunk still carries what the inputs
carry tells a head that cannot read it from one whose trunk lost it.

Prints JSON: per features, the held-out and the seen (training) head medians, p90 and their
ratios to the prior (the unperturbed extrinsic). Answers whether the plateau is the features or
the budget: a probe that beats the prior on held-out scans with no image reads the
perturbation from the scan's geometry.
"""

from __future__ import annotations

import json
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import app, flags
from ml_collections import config_flags

from drs_vpt_jax import geometry as geo
from drs_vpt_jax import head_refit, losses
from drs_vpt_jax import train as training
from drs_vpt_jax.models import drs_vpt
from drs_vpt_jax.models.heads.pose import PoseHead
from drs_vpt_jax.models.ptv3 import Sonata
from drs_vpt_jax.models.vit import Block, ViTConfig, layer_norm

_CONFIG = config_flags.DEFINE_config_file("config", "configs/mix.py:synthetic")
_TRAIN = flags.DEFINE_integer("train", 2000, "training examples to cache (one per scene)")
_STEPS = flags.DEFINE_integer("steps", 3000, "probe steps")
_BATCH = flags.DEFINE_integer("batch", 16, "probe batch")
_BLOCKS = flags.DEFINE_integer("blocks", 0, "transformer blocks over the tokens")
_DIM = flags.DEFINE_integer("dim", 64, "probe width")
_FEATURES = flags.DEFINE_list("features", ["sonata", "input", "sonata_fourier"], "variants")
_FREQUENCIES = flags.DEFINE_integer("frequencies", 6, "octaves of the Fourier features")
_SEED = flags.DEFINE_integer("seed", 0, "probe seed")
_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "a training workdir (features 'trunk')")


def cache_tokens(cfg, model_config, count: int, split: str, params=None
                 ) -> dict[str, np.ndarray]:
  """Per example: Sonata's token features, the input features at the tokens, token_valid,
  T_cam0_scan, the prior and the scene scale (mean distance of the scan from camera 0); with
  trained `params`, also the trunk's point outputs ("trunk")."""
  train_pipe, evals = training.build_pipelines(cfg, model_config)
  pipe = train_pipe if split == "train" else evals[0][1]
  trained = params is not None
  if not trained:
    params = drs_vpt.init_params(model_config, jax.random.key(cfg.seed))["params"]
  else:
    model = drs_vpt.DRSVPT(model_config)
    trunk = jax.jit(lambda p, b: head_refit.trunk_outputs(model, p, b)["points"])
  sonata = Sonata(model_config.sonata)
  encode = jax.jit(jax.vmap(lambda p, scan: sonata.apply({"params": p}, scan["feat"], scan)[0],
                            in_axes=(None, 0)))
  rows, it = [], iter(pipe)
  while sum(len(r["valid"]) for r in rows) < count:
    batch = jax.tree.map(jnp.asarray, next(it))
    scan = batch["scan"]
    tokens = lambda x: drs_vpt.gather_rows(x, scan["token_voxel"])
    cam = geo.transform(batch["T_cam0_scan"], scan["coord_0"])
    dist = jnp.where(scan["valid_0"], jnp.linalg.norm(cam, axis=-1), 0.0)
    rows.append({"sonata": tokens(encode(params["sonata"], scan)), "input": tokens(scan["feat"]),
                 "valid": scan["token_valid"], "T": batch["T_cam0_scan"],
                 "prior": batch["T_cam0_scan_prior"],
                 "z": jnp.sum(dist, 1) / jnp.sum(scan["valid_0"], 1)}
                | ({"trunk": trunk(params, batch)} if trained else {}))
  return {k: np.concatenate([np.asarray(r[k]) for r in rows])[:count] for k in rows[0]}


def token_features(data: dict, name: str, octaves: int) -> np.ndarray:
  coord = data["input"][..., :3]
  if name in ("sonata", "input", "trunk"):
    if name not in data:
      raise ValueError(f"features {name!r} need --checkpoint")
    return data[name]
  if name == "sonata_plus_input":
    return np.concatenate([data["sonata"], data["input"]], -1)
  if name == "sonata_coord":
    return np.concatenate([data["sonata"], coord], -1)
  if name == "sonata_fourier":
    angles = coord[..., None] * (np.pi * 2.0 ** np.arange(octaves))  # [..., 3, octaves]
    angles = angles.reshape(coord.shape[:-1] + (-1,))
    return np.concatenate([data["sonata"], np.sin(angles), np.cos(angles)], -1)
  raise ValueError(f"unknown features {name!r}")


class Probe(nn.Module):
  dim: int
  blocks: int
  embedded: int = 0  # trailing channels embedded by their own Dense and added (not normed)

  @nn.compact
  def __call__(self, tokens, valid):
    split = tokens.shape[-1] - self.embedded
    x = nn.Dense(self.dim)(layer_norm("norm")(tokens[..., :split]))
    if self.embedded:
      x = x + nn.Dense(self.dim, name="input_embed")(tokens[..., split:])
    for i in range(self.blocks):
      x = jnp.where(valid[..., None],
                    Block(ViTConfig(self.dim, 1, 2, 4 * self.dim, layerscale=False),
                          name=f"block_{i}")(x, valid), 0.0)
    return PoseHead(32)(x, valid)


def errors(T: jax.Array, T_gt: jax.Array) -> tuple[np.ndarray, np.ndarray]:
  rot, trans = geo.pose_error(T, T_gt)
  return np.rad2deg(np.asarray(rot)), np.asarray(trans)


def stats(rot: np.ndarray, trans: np.ndarray, prior: tuple[np.ndarray, np.ndarray]) -> dict:
  q = lambda x: [round(float(np.median(x)), 3), round(float(np.percentile(x, 90)), 3)]
  return {"rot_deg": q(rot), "trans_m": q(trans),
          "over_prior": [round(float(np.median(rot) / np.median(prior[0])), 3),
                         round(float(np.median(trans) / np.median(prior[1])), 3)]}


def fit(train: dict, held: dict, name: str) -> dict:
  x_train = jnp.asarray(token_features(train, name, _FREQUENCIES.value))
  x_held = jnp.asarray(token_features(held, name, _FREQUENCIES.value))
  train, held = (jax.tree.map(jnp.asarray, d) for d in (train, held))
  embedded = train["input"].shape[-1] if name == "sonata_plus_input" else 0
  probe = Probe(_DIM.value, _BLOCKS.value, embedded)
  params = probe.init(jax.random.key(_SEED.value), x_train[:2], train["valid"][:2])
  tx = optax.adamw(optax.warmup_cosine_decay_schedule(
      0.0, 1e-3, min(100, _STEPS.value // 10), _STEPS.value, 5e-5))
  opt = tx.init(params)

  def predict(params, x, valid, z):
    quat, t = probe.apply(params, x, valid)
    return geo.make_pose(geo.quat_to_matrix(quat), t * z[:, None])

  def loss_fn(params, x, valid, T, z):
    quat, t = probe.apply(params, x, valid)
    quat_gt, loss = geo.matrix_to_quat(T[:, :3, :3]), losses.LossConfig()
    rot = jnp.minimum(losses.criterion(quat - quat_gt, loss), losses.criterion(quat + quat_gt, loss))
    return jnp.mean(rot + losses.criterion(t - T[:, :3, 3] / z[:, None], loss))

  @jax.jit  # the examples are arguments, not constants baked into the program
  def step(params, opt, rows, idx):
    grads = jax.grad(loss_fn)(params, *(r[idx] for r in rows))
    updates, opt = tx.update(grads, opt, params)
    return optax.apply_updates(params, updates), opt

  rows = tuple(jnp.asarray(r) for r in (x_train, train["valid"], train["T"], train["z"]))
  rng = np.random.default_rng(_SEED.value)
  start = time.perf_counter()
  for _ in range(_STEPS.value):
    params, opt = step(params, opt, rows, rng.choice(len(x_train), _BATCH.value, replace=False))
  seconds = time.perf_counter() - start
  score = lambda d, x: errors(predict(params, x, d["valid"], d["z"]), d["T"])
  seen = {k: v[:len(held["T"])] for k, v in train.items()}
  return {"heldout": stats(*score(held, x_held), errors(held["prior"], held["T"])),
          "seen": stats(*score(seen, x_train[:len(held["T"])]), errors(seen["prior"], seen["T"])),
          "train_seconds": round(seconds, 1)}


def main(argv):
  del argv
  params = None
  if _CHECKPOINT.value:
    from basin import load  # benchmarks/basin.py, next to this script  # noqa: PLC0415
    cfg, model, params, _ = load(_CHECKPOINT.value)
    model_config = model.config
  else:
    cfg = _CONFIG.value
    model_config = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  cfg.data.sources.synthetic.size = _TRAIN.value
  start = time.perf_counter()
  train = cache_tokens(cfg, model_config, _TRAIN.value, "train", params)
  held = cache_tokens(cfg, model_config, cfg.eval.batches * cfg.eval.batch_size, "heldout",
                      params)
  result = {"train_examples": _TRAIN.value, "heldout_examples": len(held["T"]),
            "steps": _STEPS.value, "batch": _BATCH.value, "blocks": _BLOCKS.value,
            "cache_seconds": round(time.perf_counter() - start, 1),
            "prior_heldout": stats(*errors(held["prior"], held["T"]),
                                   errors(held["prior"], held["T"]))}
  for name in _FEATURES.value:
    result[name] = fit(train, held, name)
    print(json.dumps({name: result[name]}), file=sys.stderr, flush=True)
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  jax.config.parse_flags_with_absl()
  app.run(main)
