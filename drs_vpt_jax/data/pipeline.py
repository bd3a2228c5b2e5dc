"""Grain pipelines: sources -> mixed, sharded, shuffled, transformed, batched, checkpointable.

    per source: MapDataset.source(SafeSource(src))            # bad samples replaced and counted
    MapDataset.mix(sources, weights)                           # deterministic weighted interleave
      [shard_index::shard_count]                               # per host, disjoint and complete
      .shuffle(seed).repeat(epochs)                            # seeded; a new order per epoch
      .random_map(ToExample(config, builder))                  # per-element rng: resumable
      .to_iter_dataset(read).batch(B, batch_fn=Collate(builder)) # common Sonata caps per batch
      .mp_prefetch(workers)                                    # optional worker processes
The iterator's `get_state()` / `set_state()` restores exactly the batches that would have come
next (Grain's own state; checkpoint.py saves it with the train state).

`builder` is the model's host-side scan preparation (models/ptv3_host/prepare.ScanBuilder),
passed in so that data code does not import the models: `build(points, is_metric, seed,
sensor_origin)` per sample, `pad(list)` per batch.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, Protocol, Sequence

import grain
import numpy as np

from drs_vpt_jax.data import transforms
from drs_vpt_jax.data.sample import BadSample, Sample

log = logging.getLogger(__name__)


class Source(Protocol):
  def __len__(self) -> int: ...
  def __getitem__(self, index: int) -> Sample: ...


class Builder(Protocol):
  def build(self, points: np.ndarray, *, is_metric: bool, seed: int,
            sensor_origin: tuple[float, float, float], normals: np.ndarray | None) -> Any: ...
  def pad(self, built: list) -> dict[str, np.ndarray]: ...


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
  batch_size: int  # per host
  image_hw: tuple[int, int] = (224, 294)  # every sample is resized and cropped to this
  point_budget: int = 20_000  # raw points kept per scan (after `voxel`), padded with a mask
  # Sonata's fixed per-stage caps as fractions of point_budget; None: every stage can hold the
  # whole budget (models/ptv3_host/prepare.worst_case_caps).
  stage_ratios: tuple[float, ...] | None = None
  voxel: float | None = None  # a fixed voxel before the budget (e.g. 0.1 m for KITTI)
  perturbation: str = "wide_baseline"  # "none" | "wide_baseline" | "so3"
  max_translation: float = 10.0  # metres, for the perturbation
  max_yaw_deg: float = 180.0  # the protocol's full turn; smaller for easy curricula
  # The frame the perturbed scan is given in: "camera" (the protocol: camera 0's, so every
  # ground truth is the perturbation's inverse) or "sensor" (the scan's own, as a rig hands it
  # over: the ground truth is the rig's extrinsic perturbed; transforms.perturbation_motion).
  scan_frame: str = "camera"
  random_crop: bool = True  # training: random crop offsets; False: centred (evaluation)
  seed: int = 0
  epochs: int | None = None  # None: repeat forever
  num_workers: int = 0  # Grain worker processes (0: in the main process)
  # Read-ahead in each process: threads making examples, and examples made ahead of the batch
  # being taken. Grain's defaults (16 threads, 500 examples) make hundreds of examples that a
  # short run never uses, beside the step's tracing and compile: on 2 cores they made the tiny
  # train step trace 2.3x slower (benchmarks/RESULTS.md, "Test suite").
  read_threads: int = 2
  read_ahead: int = 8
  skip_bad: bool = True  # replace bad samples (counted in the batch) instead of raising
  max_retries: int = 10

  def __post_init__(self):
    if self.perturbation not in ("none", "wide_baseline", "so3"):
      raise ValueError(f"perturbation must be none, wide_baseline or so3, got {self.perturbation!r}")
    if self.scan_frame not in transforms.SCAN_FRAMES:
      raise ValueError(f"scan_frame must be one of {transforms.SCAN_FRAMES}, got {self.scan_frame!r}")
    if self.read_threads < 0 or self.read_ahead < 0:
      raise ValueError(f"read_threads and read_ahead must be >= 0 (0: none), got "
                       f"{self.read_threads} and {self.read_ahead}")


class SafeSource:
  """A source whose bad samples are replaced by another one (deterministically); items are
  (sample, number skipped, index in the source, dataset id)."""

  def __init__(self, source: Source, dataset_id: int, skip_bad: bool, max_retries: int):
    self.source, self.dataset_id = source, dataset_id
    self.skip_bad, self.max_retries = skip_bad, max_retries

  def __len__(self) -> int:
    return len(self.source)

  def __getitem__(self, index: int) -> tuple[Sample, int, int, int]:
    for attempt in range(self.max_retries + 1):
      i = (int(index) + attempt * 7919) % len(self.source)  # a prime stride: no short cycles
      try:
        return self.source[i], attempt, i, self.dataset_id
      except BadSample as e:
        if not self.skip_bad:
          raise
        log.warning("skipping bad sample: %s", e)
    raise BadSample(f"{self.max_retries + 1} bad samples in a row, the last at index {i}")


class ToExample(grain.transforms.RandomMap):
  """Sample -> one example: perturbed scan, images at the pipeline size, a point budget, the
  built (unpadded) scan structure. T_cam0_scan_prior is the no-learning answer: the pose the
  scan would have without the perturbation (the rig's extrinsic, or identity in camera frame)."""

  def __init__(self, config: PipelineConfig, builder: Builder):
    self.config, self.builder = config, builder

  def random_map(self, item: tuple[Sample, int, int, int], rng: np.random.Generator) -> dict:
    sample, skipped, index, dataset_id = item
    c = self.config
    origin, T_prior = np.zeros(3), sample.T_cam0_scan
    if c.perturbation != "none":
      P = transforms.wide_baseline_perturbation(rng, c.max_translation, c.perturbation == "so3",
                                                np.deg2rad(c.max_yaw_deg))
      A = transforms.perturbation_motion(P, sample.T_cam0_scan, c.scan_frame)
      A_unperturbed = transforms.perturbation_motion(np.eye(4), sample.T_cam0_scan, c.scan_frame)
      T_prior = (sample.T_cam0_scan @ np.linalg.inv(A_unperturbed)).astype(np.float32)
      sample, origin = transforms.move_scan(sample, A), A[:3, 3]
    sample = transforms.resize_and_crop(sample, c.image_hw, rng if c.random_crop else None)
    if c.voxel:
      sample = transforms.subset(sample, transforms.voxel_downsample(
          sample.points, c.voxel, int(rng.integers(1 << 31))))
    keep, mask = transforms.sample_points(len(sample.points), c.point_budget, rng)
    points = np.where(mask[:, None], sample.points[keep], 0.0).astype(np.float32)
    normals = None if sample.normals is None else sample.normals[keep][mask]
    built = self.builder.build(points[mask], is_metric=sample.is_metric,
                               seed=int(rng.integers(1 << 31)), sensor_origin=tuple(origin),
                               normals=normals)
    depth = sample.depth if sample.depth is not None else np.zeros(
        (sample.num_views,) + c.image_hw, np.float32)
    return {"images": sample.images, "intrinsics": sample.intrinsics,
            "T_cam0_cami": sample.T_cam0_cami, "depth": depth,
            "has_depth": np.asarray(sample.depth is not None),
            "T_cam0_scan": sample.T_cam0_scan, "T_cam0_scan_prior": T_prior,
            "is_metric": np.asarray(sample.is_metric),
            "points": points, "point_mask": mask, "skipped": np.asarray(skipped, np.int32),
            "dataset_id": np.asarray(dataset_id, np.int32),
            "index": np.asarray(index, np.int32), "_built": built}


@dataclasses.dataclass(frozen=True)
class Collate:
  """Stack examples; pad their scan structures to the batch's common caps."""
  builder: Builder

  def __call__(self, examples: Sequence[dict]) -> dict:
    views = {e["images"].shape[0] for e in examples}
    if len(views) > 1:
      raise ValueError(f"a batch mixes view counts {sorted(views)}; use one per pipeline")
    keys = [k for k in examples[0] if k != "_built"]
    batch = {k: np.stack([e[k] for e in examples]) for k in keys}
    return batch | {"scan": self.builder.pad([e["_built"] for e in examples])}


def build_pipeline(sources: dict[str, Source], weights: dict[str, float] | None,
                   config: PipelineConfig, builder: Builder, shard_index: int = 0,
                   shard_count: int = 1) -> grain.IterDataset:
  """The batched IterDataset; iterate it (iter(...)) for a checkpointable iterator.
  A batch's dataset_id indexes `sources` in its order."""
  names = list(sources)
  weights = [float((weights or {}).get(n, 1.0)) for n in names]
  datasets = [grain.MapDataset.source(SafeSource(sources[n], k, config.skip_bad,
                                                 config.max_retries))
              for k, n in enumerate(names)]
  ds = datasets[0] if len(datasets) == 1 else grain.MapDataset.mix(datasets, weights)
  ds = ds[shard_index::shard_count].shuffle(seed=config.seed).repeat(config.epochs)
  ds = ds.random_map(ToExample(config, builder), seed=config.seed)
  read = grain.ReadOptions(num_threads=config.read_threads, prefetch_buffer_size=config.read_ahead)
  it = ds.to_iter_dataset(read).batch(config.batch_size, drop_remainder=True,
                                  batch_fn=Collate(builder))
  if config.num_workers:
    it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=config.num_workers))
  return it


def blank_batch(config: PipelineConfig, builder: Builder, views: int) -> dict:
  """One batch of this pipeline's shapes and dtypes (batch_size examples of `views` blank
  images and a small cloud), through the same transforms as real data: the shapes a train
  step compiles for, without reading a dataset (ahead-of-time compilation, drs_vpt_jax.aot)."""
  h, w = config.image_hw
  K = np.array([[w, 0.0, w / 2], [0.0, w, h / 2], [0.0, 0.0, 1.0]], np.float32)
  points = np.random.default_rng(0).uniform(-2.0, 2.0, (256, 3)) + np.array([0.0, 0.0, 6.0])
  sample = Sample(np.zeros((views, h, w, 3), np.uint8), np.tile(K, (views, 1, 1)),
                  np.tile(np.eye(4, dtype=np.float32), (views, 1, 1)), points.astype(np.float32),
                  np.eye(4, dtype=np.float32), True, "blank", "blank",
                  tuple(map(str, range(views))), depth=np.ones((views, h, w), np.float32))
  example = ToExample(dataclasses.replace(config, perturbation="none", random_crop=False),
                      builder)
  item = example.random_map((sample, 0, 0, 0), np.random.default_rng(0))
  return Collate(builder)([item] * config.batch_size)


def host_shard() -> tuple[int, int]:
  """(process index, process count) of this JAX process."""
  import jax  # noqa: PLC0415
  return jax.process_index(), jax.process_count()

