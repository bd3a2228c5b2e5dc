"""configs/mix.py:synthetic at the size of the tests that check training's mechanics (resume,
the time limit, the two-process FSDP step, the TPU compile): one 56 x 70 view, 300 scan points,
and the tiny preset with three Sonata stages and two pyramid levels. Every kind of module and
step of the tiny model is in it (Sonata's pooling and unpooling, the coarse-to-fine
refinement), in a smaller program: its TPU compile and trace 126 -> 89 s, alone
(benchmarks/RESULTS.md, "Test suite, sessions 29-30"). A config file for `python -m
drs_vpt_jax.train --config tests/small_config.py`, whose flags cannot add override keys."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "configs"))
import mix  # noqa: E402

SONATA = {"channels": (16, 16, 32), "depths": (1, 1, 1), "heads": (1, 1, 2)}
PYRAMID = {"image_channels": (32, 16)}


def get_config(arg: str = "synthetic"):
  cfg = mix.get_config(arg)
  cfg.data.sources.synthetic.scenes.image_hw = (56, 70)
  cfg.data.pipeline.image_hw = (56, 70)
  cfg.data.pipeline.point_budget = 300
  cfg.model.overrides.sonata = SONATA
  cfg.model.overrides.pyramid = PYRAMID
  return cfg
