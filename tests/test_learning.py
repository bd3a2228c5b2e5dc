"""The scan path can learn registration (the fast version of benchmarks/overfit.py).

The tiny model's scan path, Sonata at its random initialisation (frozen, as in the synthetic
default) -> point tokens -> the scan pose head, memorises the rotation of four scenes' scans
from a fresh perturbation per example: on new perturbations of the same scenes its median
error must fall well below the prior (the unperturbed extrinsic). This is the path whose
information a centred or scrambled input would cut (benchmarks/RESULTS.md, "Registration
learnt"); the full model's version is the benchmark.
"""

import dataclasses
import functools
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax

from conftest import OPTIMISED_CODEGEN

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class Cached:
  """A source that renders each scene once."""

  def __init__(self, source):
    self.source = source

  def __len__(self):
    return len(self.source)

  @functools.lru_cache(maxsize=None)
  def __getitem__(self, i):
    return self.source[i]


def _examples(split_seed: int, batches: int):
  sys.path.insert(0, os.path.join(ROOT, "configs"))
  import mix
  from drs_vpt_jax import train
  from drs_vpt_jax.data import pipeline
  from drs_vpt_jax.data.synthetic import SyntheticConfig, SyntheticScenes
  from drs_vpt_jax.models import drs_vpt
  cfg = mix.get_config("synthetic")
  model_config = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  pipe, builder = train.pipeline_and_builder(cfg, model_config)
  pipe = dataclasses.replace(pipe, batch_size=8, image_hw=(56, 70), point_budget=800,
                             seed=split_seed)
  scenes = SyntheticConfig(num_views=1, image_hw=(56, 70), lidar_beams=16, lidar_steps=256,
                           map_views=3, map_hw=(30, 40))
  source = Cached(SyntheticScenes(scenes, "train", size=4))
  it = iter(pipeline.build_pipeline({"s": source}, None, pipe, builder))
  return model_config, [next(it) for _ in range(batches)]


def test_scan_pose_head_memorises_the_perturbation_of_a_few_scenes():
  from drs_vpt_jax import geometry as geo
  from drs_vpt_jax.models.drs_vpt import gather_rows
  from drs_vpt_jax.models.heads.pose import PoseHead
  from drs_vpt_jax.models.ptv3 import Sonata
  model_config, train_batches = _examples(0, 16)
  _, test_batches = _examples(1, 3)
  sonata, head = Sonata(model_config.sonata), PoseHead(model_config.pose_width)
  first = jax.tree.map(lambda x: jnp.asarray(x[0]), train_batches[0]["scan"])
  sonata_params = sonata.init(jax.random.key(0), first["feat"], first, True)["params"]
  features = jax.jit(lambda s: sonata.apply({"params": sonata_params}, s["feat"], s, True)[0],
                     compiler_options=OPTIMISED_CODEGEN)

  def inputs(batch):  # point tokens of the frozen Sonata, the rotation to learn
    scan = jax.tree.map(jnp.asarray, batch["scan"])
    voxel = jnp.stack([features(jax.tree.map(lambda x: x[e], scan)) for e in range(8)])
    return (gather_rows(voxel, scan["token_voxel"]), scan["token_valid"],
            geo.matrix_to_quat(jnp.asarray(batch["T_cam0_scan"])[:, :3, :3]))

  train_set, test_set = [inputs(b) for b in train_batches], [inputs(b) for b in test_batches]
  params = head.init(jax.random.key(1), *train_set[0][:2])["params"]
  tx = optax.adam(1e-3)
  opt = tx.init(params)

  def loss(p, tokens, valid, q_gt):
    q = head.apply({"params": p}, tokens, valid)[0]
    return jnp.mean(jnp.minimum(jnp.linalg.norm(q - q_gt, axis=-1),
                                jnp.linalg.norm(q + q_gt, axis=-1)))

  @functools.partial(jax.jit, compiler_options=OPTIMISED_CODEGEN)
  def step(p, o, example):
    g = jax.grad(loss)(p, *example)
    u, o = tx.update(g, o, p)
    return optax.apply_updates(p, u), o

  def median_error(p):
    q = jnp.concatenate([head.apply({"params": p}, t, v)[0] for t, v, _ in test_set])
    q_gt = jnp.concatenate([x[2] for x in test_set])
    return float(np.median(np.rad2deg(2 * np.arccos(np.clip(np.abs(np.sum(q * q_gt, -1)), 0, 1)))))

  prior = np.concatenate([np.asarray(geo.pose_error(jnp.asarray(b["T_cam0_scan_prior"]),
                                                    jnp.asarray(b["T_cam0_scan"]))[0])
                          for b in test_batches])
  untrained = median_error(params)
  for i in range(600):
    params, opt = step(params, opt, train_set[i % len(train_set)])
  trained, prior = median_error(params), float(np.median(np.rad2deg(prior)))
  print(f"median rotation error: untrained {untrained:.1f}, trained {trained:.1f}, "
        f"prior {prior:.1f} deg")
  assert untrained > 30.0  # it starts knowing nothing, not even the rig
  assert trained < 0.7 * prior, (trained, prior)
