"""The alignment demo runs end to end and writes its picture and numbers."""

import json
import os

import numpy as np
from PIL import Image

from conftest import HANG_GUARD_S
from drs_vpt_jax.align import demo


def test_demo_refines_and_writes_overlay(tmp_path):
  result = demo.run(str(tmp_path), seed=1, points=800, dim=8, image_hw=(96, 128), rot_deg=4.0,
                    trans_m=0.5)
  assert result["levels"][0]["rot_deg"] > 3.9
  assert result["levels"][-1]["rot_deg"] < 0.05 and not result["failed"]
  image = np.asarray(Image.open(result["png"]))
  assert image.shape[1] > 2 * 128 and image.std() > 10
  with open(os.path.join(tmp_path, "result.json")) as f:
    assert json.load(f)["levels"] == result["levels"]


def test_demo_cli_reads_the_config_file(tmp_path):
  """`make demo-features`: the module entry point with configs/align.py and overrides."""
  import subprocess
  import sys
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  out = subprocess.run(
      [sys.executable, "-m", "drs_vpt_jax.align.demo", "--config=configs/align.py",
       f"--out={tmp_path}", "--config.demo.points=500", "--config.demo.height=84",
       "--config.demo.width=112", "--config.demo.dim=8", "--config.align.num_iters=4"],
      cwd=root, capture_output=True, text=True, timeout=HANG_GUARD_S,
      env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert out.returncode == 0, out.stderr[-2000:]
  with open(os.path.join(tmp_path, "result.json")) as f:
    result = json.load(f)
  assert result["levels"][-1]["rot_deg"] < 0.05 and "4 iterations" in out.stdout


def test_config_typos_are_rejected():
  import pytest
  from configs import align as align_config
  from drs_vpt_jax.align import configs_from_dict
  cfg = align_config.get_config()
  align, loss = configs_from_dict(cfg)
  assert align.robust.scale == 0.1 and loss.clamp == 50.0
  cfg.align.num_itres = 3
  with pytest.raises(TypeError, match="num_itres"):
    configs_from_dict(cfg)


def test_calib_demo_aligns_a_rig_of_rendered_streets(tmp_path):
  """`make demo`: the classical mode from a 1-2 deg / 10-20 cm start on 16 rendered sweeps,
  judged by the self-check as `register` judges (measured 0.036 deg / 6 mm, accepted)."""
  from drs_vpt_jax.calib import demo as calibration_demo
  assert calibration_demo.main(["--out", str(tmp_path)]) == 0
  with open(os.path.join(tmp_path, "result.json")) as f:
    result = json.load(f)
  assert result["start"]["rot_deg"] >= 1.0 and result["start"]["trans_m"] >= 0.1
  assert result["verdict"] == "improved" and result["frames_used"] >= 8 and not result["failed"]
  assert result["classical"]["rot_deg"] < 0.2 and result["classical"]["trans_m"] < 0.02
  picture = np.asarray(Image.open(result["png"]))
  assert picture.shape[0] > 3 * 256 and picture.shape[1] > 832 and picture.std() > 10
