"""Grain pipelines: determinism, exact resume, disjoint complete shards, bad samples, workers."""

import dataclasses

import numpy as np
import pytest

from drs_vpt_jax.data import pipeline, synthetic
from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.models.ptv3_host.prepare import ScanBuilder

SCENES = synthetic.SyntheticConfig(num_views=2, image_hw=(56, 70), lidar_beams=16,
                                   lidar_steps=256, map_views=2, map_hw=(30, 40))
CONFIG = pipeline.PipelineConfig(batch_size=2, image_hw=(28, 42), point_budget=1500, seed=3)
BUILDER = ScanBuilder(num_tokens=32, grid_size=0.2)


class Flaky:
  """A synthetic source whose listed indices are broken."""

  def __init__(self, size, bad=()):
    self.inner = synthetic.SyntheticScenes(SCENES, "train", size=size)
    self.bad = set(bad)

  def __len__(self):
    return len(self.inner)

  def __getitem__(self, i):
    if i in self.bad:
      raise BadSample(f"synthetic: broken sample {i}")
    return self.inner[i]


def _batches(it, n):
  return [next(it) for _ in range(n)]


def _same(a, b):
  flat = lambda d: {k: v for k, v in d.items() if k != "scan"} | {
      f"scan/{k}": v for k, v in d["scan"].items()}
  fa, fb = flat(a), flat(b)
  return fa.keys() == fb.keys() and all(np.array_equal(fa[k], fb[k]) for k in fa)


def _pipe(config=CONFIG, sources=None, **kw):
  sources = sources or {"a": Flaky(6), "b": Flaky(4)}
  return pipeline.build_pipeline(sources, {"a": 2.0, "b": 1.0}, config, BUILDER, **kw)


def test_batches_have_the_model_layout():
  batch = next(iter(_pipe()))
  assert batch["images"].shape == (2, 2, 28, 42, 3) and batch["images"].dtype == np.uint8
  assert batch["intrinsics"].shape == (2, 2, 3, 3) and batch["depth"].shape == (2, 2, 28, 42)
  assert batch["points"].shape == (2, 1500, 3) and batch["point_mask"].shape == (2, 1500)
  assert batch["scan"]["valid_0"].shape[0] == 2 and batch["scan"]["token_voxel"].shape == (2, 32)
  # The perturbed scan still maps onto view 0 through its ground truth.
  assert np.all(np.abs(batch["T_cam0_scan"][:, :3, 3]) < 200)


def test_the_prior_is_the_extrinsic_without_the_perturbation():
  import dataclasses
  for frame in ("camera", "sensor"):
    batch = next(iter(_pipe(dataclasses.replace(CONFIG, scan_frame=frame, max_translation=1.0,
                                                max_yaw_deg=20.0))))
    for e in range(2):  # same sample, unperturbed: the rig's own extrinsic (or identity)
      raw = Flaky(6).inner[int(batch["index"][e])] if batch["dataset_id"][e] == 0 else \
          Flaky(4).inner[int(batch["index"][e])]
      expected = np.eye(4) if frame == "camera" else raw.T_cam0_scan
      np.testing.assert_allclose(batch["T_cam0_scan_prior"][e], expected, atol=1e-5)
      # The truth is the prior moved by at most 20 degrees and sqrt(2) m in the camera.
      delta = batch["T_cam0_scan"][e] @ np.linalg.inv(batch["T_cam0_scan_prior"][e])
      angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
      assert angle <= 20.01 and np.linalg.norm(delta[:3, 3]) <= np.sqrt(2) + 1e-4


def test_same_seed_same_order_and_resume_is_exact():
  a = _batches(iter(_pipe()), 3)
  b = _batches(iter(_pipe()), 3)
  assert all(_same(x, y) for x, y in zip(a, b))
  other = next(iter(_pipe(dataclasses.replace(CONFIG, seed=4))))
  assert not _same(a[0], other)
  it = iter(_pipe())
  next(it)
  state = it.get_state()
  want = _batches(it, 2)
  fresh = iter(_pipe())
  fresh.set_state(state)
  got = _batches(fresh, 2)
  assert all(_same(x, y) for x, y in zip(want, got))


def test_host_shards_are_disjoint_and_complete():
  config = dataclasses.replace(CONFIG, batch_size=1, epochs=1, point_budget=300)
  ids = lambda **kw: [(int(b["dataset_id"][0]), int(b["index"][0])) for b in _pipe(config, **kw)]
  shards = [ids(shard_index=k, shard_count=2) for k in range(2)]
  everything = ids()  # one epoch of the 2:1 mix (Grain's mix stops when a source runs out)
  assert len(everything) == 9 and len(set(everything)) == 9
  assert not set(shards[0]) & set(shards[1])
  assert sorted(shards[0] + shards[1]) == sorted(everything)


def test_bad_samples_are_replaced_and_counted_or_raise():
  config = dataclasses.replace(CONFIG, batch_size=1, epochs=1, point_budget=300)
  sources = {"a": Flaky(5, bad={1, 3})}
  batches = list(_pipe(config, sources))
  assert sum(int(b["skipped"][0]) for b in batches) == 2
  assert all(int(b["index"][0]) not in (1, 3) for b in batches)
  strict = dataclasses.replace(config, skip_bad=False)
  with pytest.raises(BadSample, match="broken sample"):
    list(_pipe(strict, sources))


def test_worker_processes_give_the_same_batches():
  config = dataclasses.replace(CONFIG, point_budget=300)
  want = _batches(iter(_pipe(config)), 2)
  got = _batches(iter(_pipe(dataclasses.replace(config, num_workers=1))), 2)
  assert all(_same(x, y) for x, y in zip(want, got))


class Counted:
  """A cheap source that counts the samples read from it."""

  def __init__(self, size):
    self.sample = synthetic.SyntheticScenes(SCENES, "train", size=1)[0]
    self.size, self.reads = size, 0

  def __len__(self):
    return self.size

  def __getitem__(self, i):
    self.reads += 1
    return self.sample


def test_read_ahead_is_bounded_and_keeps_the_batches():
  """Taking one batch reads at most batch + read_ahead (+ one in flight per thread) samples,
  not Grain's default 500; the read-ahead changes no batch."""
  import time
  config = dataclasses.replace(CONFIG, point_budget=300, read_threads=2, read_ahead=3)
  source = Counted(1000)
  it = iter(_pipe(config, {"a": source}))
  first = next(it)
  time.sleep(0.5)  # let the threads fill what they may
  assert config.batch_size <= source.reads <= config.batch_size + 3 + 2
  none = dataclasses.replace(config, read_threads=0, read_ahead=0)
  assert _same(first, next(iter(_pipe(none, {"a": Counted(1000)}))))
  with pytest.raises(ValueError, match="read_threads and read_ahead"):
    dataclasses.replace(config, read_ahead=-1)


def test_blank_batch_has_the_shapes_and_dtypes_of_real_batches():
  """What ahead-of-time compilation feeds the train step (drs_vpt_jax.aot) is what the pipeline
  gives at fixed caps: every key, shape and dtype, scan structure included."""
  builder = dataclasses.replace(BUILDER, caps=(2048, 2048, 1024, 512, 256))
  real = next(iter(pipeline.build_pipeline({"a": Flaky(4)}, None, CONFIG, builder)))
  blank = pipeline.blank_batch(CONFIG, builder, views=SCENES.num_views)
  flat = lambda d: {k: v for k, v in d.items() if k != "scan"} | {
      f"scan/{k}": v for k, v in d["scan"].items()}
  shapes = lambda d: {k: (np.shape(v), np.asarray(v).dtype) for k, v in flat(d).items()}
  assert shapes(blank) == shapes(real)
