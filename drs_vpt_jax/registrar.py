r"""The inference API: `Registrar.register(images, intrinsics, scan)` -> the pose of the scan.

  reg = Registrar.from_checkpoint("out/train_synthetic")      # a training workdir
  reg = Registrar.from_params("weights/drs_vpt", preset="full")  # converted weights
  result = reg.register(images, intrinsics, scan)            # uint8 [V, H, W, 3], [V, 3, 3], [N, 3]
  result.T_cam0_scan                                         # [4, 4] scan -> camera 0, metres

Shape buckets. Every call is padded to one of a few static shapes, so that a stream of scans
with varying point counts and images of the supported aspect ratios runs a fixed, small set
of compiled programs: images are resized and centre-cropped to the nearest of the model's
aspect sizes (`image_sizes`, K follows); scans above `max_points` are subsampled (seeded), and
the voxel structure is padded to fixed per-stage caps chosen from `point_buckets` by the
number of voxels (`worst_case_caps`, so any cloud of that many voxels fits at every stage).
Programs are compiled ahead of time per (views, image size, point bucket, batch) and kept in
`programs`; `warmup` compiles the shapes a deployment expects.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.data import transforms
from drs_vpt_jax.data.sample import Sample, validate
from drs_vpt_jax.models import drs_vpt
from drs_vpt_jax.models.ptv3_host.prepare import ScanBuilder, check_points, worst_case_caps
from drs_vpt_jax.models.vit import normalize

POINT_BUCKETS = tuple(1024 * m for m in (2, 4, 8, 16, 32, 64))  # level-0 voxels; <= 2x padding


class Registration(NamedTuple):
  """One registration, NumPy, in the frame of camera 0 at the model's input resolution."""
  T_cam0_scan: np.ndarray  # [4, 4] refined (finest level), metres
  T_init: np.ndarray  # [4, 4] the raw scan-pose head, R(Q^P), s t~^P
  T_levels: np.ndarray  # [L, 4, 4] after each pyramid level, coarse to fine
  failed: bool  # a Gauss-Newton step failed at some level (the pose kept its last value)
  failed_levels: np.ndarray  # [L] bool, per level
  scale: float  # s, metres per model unit
  T_cam0_cami: np.ndarray  # [V, 4, 4] camera poses (metric)
  world_points: np.ndarray  # [V, H, W, 3] metric point maps in camera 0
  confidence: np.ndarray  # [V, H, W] W^X >= 1
  images: np.ndarray  # [V, H, W, 3] uint8, the model's input
  intrinsics: np.ndarray  # [V, 3, 3] at the model's input resolution
  voxels: np.ndarray  # [K, 3] the scan's voxel points (scan frame) the alignment projects
  point_features: list  # per level [K, D] F_P
  point_weights: list  # per level [K] W_P
  image_features: list  # per level [h, w, D] F_I of view 0
  image_weights: list  # per level [h, w] W_I


def check_views(images: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """uint8 [V, H, W, 3] and float [V, 3, 3] that make sense, or ValueError naming the input."""
  images, intrinsics = np.asarray(images), np.asarray(intrinsics, np.float64)
  if images.ndim == 3:
    images = images[None]
  if intrinsics.ndim == 2:
    intrinsics = intrinsics[None]
  if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
    raise ValueError(f"images: expected uint8 [V, H, W, 3] RGB, got {images.dtype} "
                     f"{images.shape}")
  v, h, w = images.shape[:3]
  if h < transforms.PATCH or w < transforms.PATCH:
    raise ValueError(f"images: {h} x {w} is smaller than one {transforms.PATCH}-pixel patch")
  if intrinsics.shape != (v, 3, 3):
    raise ValueError(f"intrinsics: expected [{v}, 3, 3] for {v} views, got {intrinsics.shape}")
  if not np.all(np.isfinite(intrinsics)):
    names = {(0, 0): "fx", (1, 1): "fy", (0, 2): "cx", (1, 2): "cy"}
    bad = [f"view {a} {names.get((i, j), f'K[{i},{j}]')}={intrinsics[a, i, j]}"
           for a, i, j in zip(*np.nonzero(~np.isfinite(intrinsics)))]
    raise ValueError(f"intrinsics: not finite: {', '.join(bad)}")
  fx, fy, cx, cy = (intrinsics[:, 0, 0], intrinsics[:, 1, 1], intrinsics[:, 0, 2],
                    intrinsics[:, 1, 2])
  if np.any(fx <= 0) or np.any(fy <= 0) or np.any(np.maximum(fx, fy) > 100 * max(h, w)):
    raise ValueError(f"intrinsics: focal lengths {fx.tolist()}, {fy.tolist()} make no sense "
                     f"for a {h} x {w} image")
  if np.any((cx < 0) | (cx > w) | (cy < 0) | (cy > h)):
    raise ValueError(f"intrinsics: principal point ({cx.tolist()}, {cy.tolist()}) lies outside "
                     f"the {h} x {w} image")
  return images, intrinsics.astype(np.float32)


@dataclasses.dataclass
class Prepared:
  """Host-side inputs of one problem at its bucket."""
  images: np.ndarray  # uint8 [V, h, w, 3]
  intrinsics: np.ndarray  # [V, 3, 3]
  scan: dict  # padded `ScanBuilder` arrays
  bucket: int


class Registrar:
  """A DRS-VPT model with its params, ready to register images to scans (see module doc)."""

  def __init__(self, config: drs_vpt.DRSVPTConfig, params: Any, *, grid_size: float | None = None,
               image_sizes: Sequence[tuple[int, int]] | None = None, max_points: int = 50_000,
               point_buckets: Sequence[int] = POINT_BUCKETS, seed: int = 0):
    self.config = config
    self.params = jax.device_put(params)
    self.model = drs_vpt.DRSVPT(config)
    self.image_sizes = tuple(tuple(s) for s in (image_sizes or transforms.aspect_sizes(518)))
    self.max_points, self.seed, self.grid_size = max_points, seed, grid_size
    self.point_buckets = tuple(sorted(point_buckets))
    self.programs: dict[tuple, Any] = {}
    self.trained_on: tuple[str, ...] = ()  # source kinds of the training run (from_checkpoint)
    self._builders = {b: ScanBuilder(config.num_point_tokens, config.token_order, grid_size,
                                     caps=worst_case_caps(b)) for b in self.point_buckets}
    self._measure = dataclasses.replace(self._builders[self.point_buckets[0]], caps=None)

  @classmethod
  def from_checkpoint(cls, workdir: str, step: int | None = None, **kwargs) -> Registrar:
    """The model of a training workdir (or its checkpoints/ folder), with the training
    config's preset, grid size and image size; params only (no optimizer state)."""
    from drs_vpt_jax.checkpoint import Checkpointer  # noqa: PLC0415
    directory = os.path.normpath(workdir)
    if os.path.basename(directory) == "checkpoints":
      directory = os.path.dirname(directory)
    if not os.path.isdir(os.path.join(directory, "checkpoints")):
      raise FileNotFoundError(f"checkpoint: no checkpoints/ folder in {workdir}")
    ckpt = Checkpointer(directory, async_save=False)
    try:
      step, cfg = ckpt.read_config(step)
      config = drs_vpt.preset(cfg["model"]["preset"], cfg["model"]["overrides"])
      params = ckpt.restore_params(step, drs_vpt.abstract_params(config))
    finally:
      ckpt.close()
    long_side = max(cfg["data"]["pipeline"]["image_hw"])
    sizes = tuple(dict.fromkeys([tuple(cfg["data"]["pipeline"]["image_hw"])]
                                + list(transforms.aspect_sizes(long_side))))
    kwargs = {"grid_size": cfg["data"].get("grid_size"), "image_sizes": sizes,
              "max_points": cfg["data"]["pipeline"]["point_budget"]} | kwargs
    registrar = cls(config, params, **kwargs)
    registrar.trained_on = tuple(sorted({spec.get("kind", name)
                                         for name, spec in cfg["data"]["sources"].items()}))
    return registrar

  @classmethod
  def from_params(cls, directory: str, preset: str = "full", overrides: dict | None = None,
                  **kwargs) -> Registrar:
    """Converted weights (`python -m drs_vpt_jax.convert ...`, params.msgpack + meta.json)."""
    from drs_vpt_jax.convert.io import load_params  # noqa: PLC0415
    params, _ = load_params(directory)
    return cls(drs_vpt.preset(preset, overrides), params, **kwargs)

  # Host side.
  def prepare(self, images: np.ndarray, intrinsics: np.ndarray, scan: np.ndarray) -> Prepared:
    """Validate, resize the views to their aspect bucket and build the scan structure."""
    images, intrinsics = check_views(images, intrinsics)
    points = check_points(scan, "scan")
    rng = np.random.default_rng(self.seed)
    if len(points) > self.max_points:
      points = points[np.sort(rng.choice(len(points), self.max_points, replace=False))]
    v = len(images)
    sample = validate(Sample(images, intrinsics, np.tile(np.eye(4, dtype=np.float32), (v, 1, 1)),
                             points.astype(np.float32), np.eye(4, dtype=np.float32), True,
                             "input", "input", tuple(map(str, range(v)))))
    size = transforms.nearest_size(sample.image_hw, self.image_sizes)
    sample = transforms.resize_and_crop(sample, size)
    built = self._measure.build(points, seed=self.seed)
    voxels = len(built.cloud.stages[0].coord)
    bucket = next((b for b in self.point_buckets if b >= voxels), self.point_buckets[-1])
    if voxels > bucket:  # more voxels than the largest bucket: thinned until it fits
      built = self._builders[bucket].build(points, seed=self.seed)
    return Prepared(sample.images, sample.intrinsics, self._builders[bucket].pad([built]),
                    bucket)

  # Device side.
  def _program(self, key: tuple, images, intrinsics, scan):
    if key not in self.programs:
      fn = forward_fn(self.model)
      self.programs[key] = fn.lower(self.params, images, intrinsics, scan).compile()
    return self.programs[key]

  def run(self, prepared: Sequence[Prepared]) -> drs_vpt.DRSVPTOutput:
    """The model's forward on a batch of prepared problems (same views, size and bucket)."""
    keys = {(p.images.shape, p.bucket) for p in prepared}
    if len(keys) != 1:
      raise ValueError(f"a batch mixes shapes {sorted(keys)}; group problems by shape")
    images = jnp.asarray(np.stack([p.images for p in prepared]))
    intrinsics = jnp.asarray(np.stack([p.intrinsics for p in prepared]))
    scan = jax.tree.map(lambda *x: jnp.asarray(np.concatenate(x)), *[p.scan for p in prepared])
    key = (images.shape, prepared[0].bucket)
    return self._program(key, images, intrinsics, scan)(self.params, images, intrinsics, scan)

  def register(self, images: np.ndarray, intrinsics: np.ndarray, scan: np.ndarray
               ) -> Registration:
    """images uint8 [V, H, W, 3] (or [H, W, 3]); intrinsics [V, 3, 3] at that size; scan
    [N, 3] in its own frame (metres)."""
    return self.register_batch([(images, intrinsics, scan)])[0]

  def register_batch(self, problems: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]
                     ) -> list[Registration]:
    """Several (images, intrinsics, scan) problems; those of one shape run as one batch."""
    prepared = [self.prepare(*p) for p in problems]
    groups: dict[tuple, list[int]] = {}
    for i, p in enumerate(prepared):
      groups.setdefault((p.images.shape, p.bucket), []).append(i)
    results: list[Registration | None] = [None] * len(prepared)
    for index in groups.values():
      out = jax.device_get(self.run([prepared[i] for i in index]))
      for b, i in enumerate(index):
        results[i] = _registration(out, b, prepared[i])
    return results

  def warmup(self, image_hw: tuple[int, int], views: int = 1,
             buckets: Sequence[int] | None = None, batch: int = 1) -> float:
    """Compile the programs for images of about `image_hw` and the given point buckets
    (default all); returns seconds spent."""
    start = time.perf_counter()
    size = transforms.nearest_size(image_hw, self.image_sizes)
    for bucket in buckets or self.point_buckets:
      images = jnp.zeros((batch, views) + size + (3,), jnp.uint8)
      K = jnp.broadcast_to(jnp.asarray(geo.intrinsics(size[1], size[1], size[1] / 2,
                                                      size[0] / 2)), (batch, views, 3, 3))
      scan = jax.tree.map(lambda x: jax.ShapeDtypeStruct((batch,) + x.shape[1:], x.dtype),
                          scan_shapes(self._builders[bucket]))
      self._program(((batch, views) + size + (3,), bucket), images, K, scan)
    return time.perf_counter() - start

  @property
  def num_programs(self) -> int:
    return len(self.programs)


def forward_fn(model: drs_vpt.DRSVPT):
  """The jitted inference program: (params, uint8 images, intrinsics, scan) -> the output."""
  return jax.jit(lambda p, im, K, s: model.apply({"params": p}, normalize(im), K, s))


def scan_shapes(builder: ScanBuilder) -> dict:
  """Array shapes [1, ...] of a padded scan at `builder`'s caps (from a tiny cloud)."""
  points = np.random.default_rng(0).uniform(-1, 1, (64, 3))
  return builder.pad([builder.build(points)])


def _registration(out: drs_vpt.DRSVPTOutput, b: int, prepared: Prepared) -> Registration:
  views, pyr = out.views, out.pyramids
  R = np.asarray(geo.quat_to_matrix(jnp.asarray(views.quat[b])))
  s = float(out.scale[b])
  T_cami = np.tile(np.eye(4, dtype=np.float32), (len(R), 1, 1))
  T_cami[:, :3, :3], T_cami[:, :3, 3] = R, s * views.t_tilde[b]
  valid = np.asarray(prepared.scan["valid_0"][0], bool)
  return Registration(
      T_cam0_scan=np.asarray(out.T_cam0_scan[b]), T_init=np.asarray(out.T_init[b]),
      T_levels=np.asarray(out.alignment.T_levels[:, b]),
      failed=bool(out.alignment.failed[b]),
      failed_levels=np.asarray(out.alignment.failed_levels[:, b]), scale=s, T_cam0_cami=T_cami,
      world_points=s * np.asarray(views.world_points[b]),
      confidence=np.asarray(views.confidence[b]), images=prepared.images,
      intrinsics=prepared.intrinsics, voxels=np.asarray(prepared.scan["coord_0"][0])[valid],
      point_features=[np.asarray(f[b])[valid] for f in pyr.point_features],
      point_weights=[np.asarray(w[b])[valid] for w in pyr.point_weights],
      image_features=[np.asarray(f[b]) for f in pyr.image_features],
      image_weights=[np.asarray(w[b]) for w in pyr.image_weights])

