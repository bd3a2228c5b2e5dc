"""The evaluation harness end to end on the synthetic held-out protocol."""

import json
import os
import sys

import numpy as np

from drs_vpt_jax import evaluate

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "configs", "eval"))


def test_synthetic_benchmark_writes_tables(tmp_path, tiny_checkpoint):
  import synthetic
  cfg = synthetic.get_config()
  cfg.sources.heldout.scenes.image_hw = (56, 70)
  cfg.protocol.model_long_side = 70
  cfg.max_samples, cfg.batch_size = 2, 2  # one batch: one compiled program
  results = evaluate.evaluate(cfg, tiny_checkpoint)
  assert set(results["tables"]) == {"head", "level_0", "level_1", "level_2"}
  errors = results["errors"]["heldout"]
  for pose, e in errors.items():
    assert e["rot_deg"].shape == (2,)
    assert np.all(np.isfinite(e["fallback_rot_deg"]))
    # A failed level is scored with the head's pose; a successful one with its own.
    scored = np.where(e["failed"], e["fallback_trans_m"], e["trans_m"])
    assert np.all(np.isfinite(scored)), pose
  np.testing.assert_allclose(errors["head"]["trans_m"], errors["level_0"]["fallback_trans_m"])
  json_path, md_path = evaluate.write(results, str(tmp_path), cfg.table, cfg.name)
  record = json.load(open(json_path))
  assert record["tables"]["level_2"]["pooled"]["num_pairs"] == 2
  table = open(md_path).read()
  assert table.count("| heldout |") == 4 and "raw scan-pose head" in table
