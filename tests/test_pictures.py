"""What a training run leaves to look at: curves.png and registrations.png."""

import json

import numpy as np
from PIL import Image


def test_write_pictures_draws_curves_and_one_row_per_scene(tmp_path):
  from drs_vpt_jax import plots, train
  with open(tmp_path / "metrics.jsonl", "w") as f:
    for step in (0, 25, 50):
      f.write(json.dumps({"step": step, "loss": 10.0 / (step + 1), "rot": 1.0, "reproj": 2.0}) + "\n")
      f.write(json.dumps({"step": step, "eval/heldout/head/rot_deg_median": 20.0 - step / 5,
                          "eval/heldout/prior/rot_deg_median": 10.0,
                          "eval/heldout/head/trans_m_median": 1.0}) + "\n")
    f.write(json.dumps({"step": 250, "head_refit_steps": 200.0,
                        "eval/heldout/head/rot_deg_median": 5.0}) + "\n")
  records = plots.read_metrics(str(tmp_path / "metrics.jsonl"))
  (steps, values), (refit_steps, refit_values) = plots.eval_series(
      records, "eval/heldout/head/rot_deg_median")
  assert list(steps) == [0, 25, 50] and list(refit_steps) == [50] and list(refit_values) == [5.0]
  rng = np.random.default_rng(0)
  K = np.array([[40.0, 0, 21], [0, 40.0, 14], [0, 0, 1]], np.float32)
  batch = {"images": rng.integers(0, 255, (3, 1, 28, 42, 3)).astype(np.uint8),
           "intrinsics": np.tile(K, (3, 1, 1, 1)),
           "scan": {"coord_0": rng.uniform([-1, -1, 3], [1, 1, 5], (3, 50, 3)).astype(np.float32),
                    "valid_0": np.ones((3, 50), bool)}}
  eye = np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))
  moved = eye.copy()
  moved[:, 0, 3] = 0.5

  def poses_fn(params, b):  # keys come back sorted, as from jit
    return {"head": moved, "level_0": eye, "prior": moved, "truth": eye}

  paths = train.write_pictures(str(tmp_path), poses_fn, None, [batch], scenes=2)
  assert [p.rsplit("/", 1)[1] for p in paths] == ["curves.png", "registrations.png"]
  curves = np.asarray(Image.open(paths[0]))
  assert curves.shape[0] > 100 and curves.std() > 10
  rows = np.asarray(Image.open(paths[1]).convert("RGB"))
  # 2 scenes of 4 poses, each tile the image upscaled 2x (56 x 84) under a 16 px title.
  assert rows.shape[0] == 2 * (56 + 16) + 6 and rows.shape[1] == 4 * 84 + 3 * 6


def test_registration_row_puts_the_truth_first_and_draws_the_scan():
  from drs_vpt_jax import viz
  image = np.full((28, 42, 3), 128, np.uint8)
  K = np.array([[40.0, 0, 21], [0, 40.0, 14], [0, 0, 1]])
  points = np.random.default_rng(1).uniform([-1, -1, 3], [1, 1, 5], (80, 3))
  far = np.eye(4)
  far[2, 3] = -100.0  # behind the camera: nothing drawn
  row = viz.registration_row(image, points, K, {"truth": np.eye(4), "lost": far})
  left, right = row[16:, :84], row[16:, 90:]
  assert np.any(left != 128) and np.all(right == 128)
