"""configs/mix.py: every variant builds its model config; no config names a backend kernel; the
per-chip recipes shard their batch evenly."""

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "configs"))
import mix  # noqa: E402

from drs_vpt_jax.models import drs_vpt  # noqa: E402

VARIANTS = ["full", "synthetic", "synthetic_long"] + [f"full_{chip}" for chip in mix.TPU_RECIPES]


@pytest.mark.parametrize("variant", VARIANTS)
def test_variant_builds_and_names_no_kernel(variant):
  cfg = mix.get_config(variant)
  model = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  assert model.trunk.attention == model.sonata.attention == model.attention == "auto"
  assert "cudnn" not in json.dumps(json.loads(cfg.to_json())).lower()


@pytest.mark.parametrize("chip", sorted(mix.TPU_RECIPES))
def test_tpu_recipe_batch_divides_over_the_hosts_devices(chip):
  recipe, cfg = mix.TPU_RECIPES[chip], mix.get_config(f"full_{chip}")
  assert cfg.data.pipeline.batch_size % recipe["devices_per_host"] == 0
  assert cfg.data.pipeline.batch_size // recipe["devices_per_host"] == recipe["per_device_batch"]
  assert cfg.model.overrides.trunk.remat == recipe["remat"] and cfg.mesh.fsdp == recipe["fsdp"]


def test_full_sources_share_one_view_count():
  """A batch holds one view count (data/pipeline.py): every training source of `full` gives
  the same number of views."""
  cfg = mix.get_config("full")
  views = {name: spec.get("num_views") or (spec.get("scenes") or {}).get("num_views", 1)
           for name, spec in cfg.data.sources.to_dict().items()}
  assert set(views.values()) == {4}, views
  assert set(cfg.data.weights) == set(cfg.data.sources)
