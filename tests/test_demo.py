"""The alignment demo runs end to end and writes its picture and numbers."""

import json
import os

import numpy as np
from PIL import Image

from drs_vpt_jax.align import demo


def test_demo_refines_and_writes_overlay(tmp_path):
  result = demo.run(str(tmp_path), seed=1, points=800, dim=8, image_hw=(96, 128), rot_deg=4.0,
                    trans_m=0.5, iters=5)
  assert result["levels"][0]["rot_deg"] > 3.9
  assert result["levels"][-1]["rot_deg"] < 0.05 and not result["failed"]
  image = np.asarray(Image.open(result["png"]))
  assert image.shape[1] > 2 * 128 and image.std() > 10
  with open(os.path.join(tmp_path, "result.json")) as f:
    assert json.load(f)["levels"] == result["levels"]
