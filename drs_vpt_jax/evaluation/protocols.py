"""Evaluation protocols: per-sample perturbations, point budgets and image preparation.

A `Protocol` turns a reader's Sample into the benchmark's problem. The steps run in this order,
which is the baselines' order:
  1. voxel: one random point per `voxel` cell, in the scan's own frame (seeded per index);
  2. point budget: a random subset of `point_budget` points (seeded per index). When the scan has
     fewer points, they are all kept (the batch pads and masks them, as transforms.sample_points
     does), or with repeat_points=True the whole scan is tiled and the rest drawn at random, as
     CorrI2P does;
  3. perturbation:
       "wide_baseline": the scan is moved into the camera frame, then by P = [R | t] with
         t = (U(-m, m), 0, U(-m, m)) m in camera coordinates and R = Rz Ry Rx, where the only angle
         is the yaw about camera y, U(-max_yaw, max_yaw]. The sample's T_cam0_scan becomes
         inv(P), the ground truth of the moved scan (transforms.move_scan). P depends only on the
         sample index: np.random.SeedSequence([index]), as CoFiI2P seeds it, so sample i gets the
         same offset whatever the order or sharding;
       "none" (relocalization): the scan (the map) stays in its own frame;
  4. image:
       "protocol": drop `crop_top` rows, resize by `image_scale` (the size is rounded half to
         even, as Python's round in CorrI2P), then take a centre crop of `image_hw`. KITTI is
         (0, 0.5, 160x512), nuScenes (100, 0.2, 160x320). Then `to_patch_multiple` makes both sides
         multiples of `patch` (14) for the ViT: an isotropic scale that covers the nearest
         multiple-of-14 size, then a centre crop. 160x512 -> 154x518 (scale 1.0117, 8 rows lost);
         160x320 -> 154x322 (scale 1.0063, 7 rows lost);
       "model": the model's own aspect-bucket resolution: the MapAnything aspect size nearest the
         image's at `model_long_side` (transforms.nearest_size), by scaling to cover and a centre
         crop. 7-Scenes 480x640 -> 392x518.
     K follows exactly: pixel centres map as (c + 0.5) s - 0.5 and crops shift the principal point.
     The baselines use c s, which differs by 0.25 px at scale 0.5. Images are resampled with
     transforms' resampling (Lanczos when shrinking, as in training), not cv2 INTER_LINEAR.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from drs_vpt_jax.data import transforms
from drs_vpt_jax.data.sample import Sample

PERTURBATIONS = ("wide_baseline", "none")
IMAGES = ("protocol", "model")


@dataclasses.dataclass(frozen=True)
class Protocol:
  """One benchmark's preparation and thresholds (see the module docstring). Units: m, degrees."""
  name: str
  perturbation: str = "wide_baseline"  # "wide_baseline" | "none"
  max_translation: float = 10.0  # m, on camera x and z
  max_yaw_deg: float = 180.0  # yaw U(-max, max] about camera y
  # The frame the perturbed scan is handed over in (data/transforms.perturbation_motion):
  # "camera" (the benchmarks': camera 0's, perturbed) or "sensor" (its own sensor's, the rig's
  # extrinsic perturbed; what configs/mix.py:synthetic trains on).
  scan_frame: str = "camera"
  point_budget: int = 40_960
  voxel: float | None = 0.1  # m; None keeps every point
  repeat_points: bool = False  # fill the budget by repeating points (CorrI2P) instead of masking
  image: str = "protocol"  # "protocol" | "model"
  crop_top: int = 0  # rows dropped first ("protocol")
  image_scale: float = 1.0  # then resized by this ("protocol")
  image_hw: tuple[int, int] | None = None  # then centre-cropped to this ("protocol")
  model_long_side: int = 518  # "model": the aspect bucket's long side
  patch: int = 14  # "protocol": sides made multiples of this (0: keep the protocol size)
  translation: str = "trans_m"  # the thresholds' translation metric: "trans_m" | "center_m"
  thresholds: tuple[tuple[float, float], ...] = ((2.0, 5.0), (5.0, 10.0))  # (m, deg)

  def __post_init__(self):
    def bad(field, why):
      raise ValueError(f"Protocol {self.name!r}: {field} {why}, got {getattr(self, field)!r}")
    if self.perturbation not in PERTURBATIONS:
      bad("perturbation", f"must be one of {PERTURBATIONS}")
    if self.scan_frame not in transforms.SCAN_FRAMES:
      bad("scan_frame", f"must be one of {transforms.SCAN_FRAMES}")
    if self.image not in IMAGES:
      bad("image", f"must be one of {IMAGES}")
    if self.translation not in ("trans_m", "center_m"):
      bad("translation", "must be trans_m or center_m")
    if not self.max_translation >= 0:
      bad("max_translation", "must be >= 0")
    if not 0 <= self.max_yaw_deg <= 180:
      bad("max_yaw_deg", "must be in [0, 180]")
    if self.point_budget < 1:
      bad("point_budget", "must be >= 1")
    if self.voxel is not None and not self.voxel > 0:
      bad("voxel", "must be positive or None")
    if self.crop_top < 0:
      bad("crop_top", "must be >= 0")
    if not self.image_scale > 0:
      bad("image_scale", "must be positive")
    if self.image_hw is not None and (len(self.image_hw) != 2 or min(self.image_hw) < 1):
      bad("image_hw", "must be (H, W) > 0 or None")
    if self.patch < 0:
      bad("patch", "must be >= 0")
    if self.model_long_side < 1 or self.model_long_side % transforms.PATCH:
      bad("model_long_side", f"must be a positive multiple of {transforms.PATCH}")
    if not self.thresholds or any(len(t) != 2 or min(t) <= 0 for t in self.thresholds):
      bad("thresholds", "must be non-empty (t_max > 0, r_max > 0) pairs")


def protocol_from_config(config: Mapping[str, Any]) -> Protocol:
  """A Protocol from a config's `protocol` dict (a ConfigDict or a plain dict)."""
  c = dict(config.to_dict() if hasattr(config, "to_dict") else config)
  unknown = set(c) - {f.name for f in dataclasses.fields(Protocol)}
  if unknown:
    raise ValueError(f"protocol config: unknown fields {sorted(unknown)}")
  if c.get("image_hw") is not None:
    c["image_hw"] = tuple(int(x) for x in c["image_hw"])
  if "thresholds" in c:
    c["thresholds"] = tuple((float(t), float(r)) for t, r in c["thresholds"])
  return Protocol(**c)


def _rng(index: int, stream: int | None = None) -> np.random.Generator:
  if int(index) != index or index < 0:
    raise ValueError(f"index must be a non-negative integer, got {index!r}")
  entropy = [int(index)] if stream is None else [int(index), stream]
  return np.random.default_rng(np.random.SeedSequence(entropy))


def rotation_zyx(rx: float, ry: float, rz: float) -> np.ndarray:
  """R = Rz(rz) Ry(ry) Rx(rx) [3, 3], angles in radians (the baselines' angles2rotation_matrix)."""
  c, s = np.cos([rx, ry, rz]), np.sin([rx, ry, rz])
  Rx = np.array([[1, 0, 0], [0, c[0], -s[0]], [0, s[0], c[0]]])
  Ry = np.array([[c[1], 0, s[1]], [0, 1, 0], [-s[1], 0, c[1]]])
  Rz = np.array([[c[2], -s[2], 0], [s[2], c[2], 0], [0, 0, 1]])
  return Rz @ Ry @ Rx


def perturbation(protocol: Protocol, index: int) -> np.ndarray:
  """P float64 [4, 4] acting on camera-frame points for sample `index` (identity for "none").
  The seed is np.random.SeedSequence([index]); the draws are yaw first, then tx, then tz."""
  rng = _rng(index)
  P = np.eye(4)
  if protocol.perturbation == "none":
    return P
  yaw = np.deg2rad(protocol.max_yaw_deg) * (1.0 - 2.0 * rng.random())  # (-max, max]
  m = protocol.max_translation
  P[:3, :3] = rotation_zyx(0.0, yaw, 0.0)
  P[0, 3], P[2, 3] = rng.uniform(-m, m), rng.uniform(-m, m)
  return P


def scan_motion(protocol: Protocol, T_cam0_scan: np.ndarray, index: int) -> np.ndarray:
  """A [4, 4], the map from the reader's scan frame to the prepared scan's frame: P T_cam0_scan
  in the camera frame, T^-1 P T in the sensor frame (identity for "none"). A[:3, 3] is the
  original scan origin (the sensor) in the prepared frame."""
  if protocol.perturbation == "none":
    return np.eye(4)
  return transforms.perturbation_motion(perturbation(protocol, index), T_cam0_scan,
                                        protocol.scan_frame)


def budget_indices(num_points: int, budget: int, rng: np.random.Generator,
                   repeat: bool = False) -> np.ndarray:
  """Sorted indices of `budget` random points; with fewer points, all of them (or, if repeat,
  the scan tiled, then the rest drawn without replacement, so that exactly `budget` remain)."""
  if num_points < 1:
    raise ValueError("num_points must be >= 1")
  if num_points >= budget:
    return np.sort(rng.choice(num_points, budget, replace=False))
  if not repeat:
    return np.arange(num_points)
  tiles, rest = divmod(budget, num_points)
  extra = rng.choice(num_points, rest, replace=False)
  return np.sort(np.concatenate([np.tile(np.arange(num_points), tiles), extra]))


def subsample(protocol: Protocol, sample: Sample, index: int) -> Sample:
  """Voxel downsample (if protocol.voxel), then the point budget, both seeded by index."""
  if protocol.voxel:
    seed = int(_rng(index, 1).integers(1 << 31))
    sample = transforms.subset(sample, transforms.voxel_downsample(sample.points, protocol.voxel,
                                                                   seed))
  keep = budget_indices(len(sample.points), protocol.point_budget, _rng(index, 2),
                        protocol.repeat_points)
  return transforms.subset(sample, keep)


def _rescale(sample: Sample, hw: tuple[int, int]) -> Sample:
  """Every view resized to hw = (H, W); K per axis with (c + 0.5) s - 0.5."""
  (h, w), (new_h, new_w) = sample.image_hw, hw
  if (h, w) == (new_h, new_w):
    return sample
  sx, sy = new_w / w, new_h / h
  size = (new_w, new_h)
  images = np.stack([transforms._resize(im, size, False) for im in sample.images])
  depth = None if sample.depth is None else np.stack(
      [transforms._resize(d, size, True) for d in sample.depth])
  K = sample.intrinsics.astype(np.float64).copy()
  K[:, 0, 0] *= sx
  K[:, 1, 1] *= sy
  K[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
  K[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
  return sample.replace(images=images, depth=depth, intrinsics=K.astype(np.float32))


def _crop(sample: Sample, top: int, left: int, hw: tuple[int, int]) -> Sample:
  h, w = sample.image_hw
  if top < 0 or left < 0 or top + hw[0] > h or left + hw[1] > w:
    raise ValueError(f"{sample.name}: cannot crop {hw} at ({top}, {left}) from {(h, w)}")
  cut = lambda a: None if a is None else a[:, top:top + hw[0], left:left + hw[1]]
  K = sample.intrinsics.astype(np.float64).copy()
  K[:, 0, 2] -= left
  K[:, 1, 2] -= top
  return sample.replace(images=np.ascontiguousarray(cut(sample.images)), depth=cut(sample.depth),
                        intrinsics=K.astype(np.float32))


def protocol_image(protocol: Protocol, sample: Sample) -> Sample:
  """The baselines' image: drop crop_top rows, resize by image_scale, centre crop image_hw."""
  h, w = sample.image_hw
  sample = _crop(sample, protocol.crop_top, 0, (h - protocol.crop_top, w))
  h, w = sample.image_hw
  sample = _rescale(sample, (round(h * protocol.image_scale), round(w * protocol.image_scale)))
  if protocol.image_hw is None:
    return sample
  (h, w), (ch, cw) = sample.image_hw, protocol.image_hw
  return _crop(sample, (h - ch) // 2, (w - cw) // 2, (ch, cw))


def patch_multiple_size(hw: tuple[int, int], patch: int = transforms.PATCH) -> tuple[int, int]:
  """(H, W) with each side rounded to the nearest multiple of `patch` (at least one patch)."""
  return tuple(max(patch, int(round(x / patch)) * patch) for x in hw)


def to_patch_multiple(sample: Sample, patch: int = transforms.PATCH) -> Sample:
  """The image scaled isotropically to cover patch_multiple_size, then centre-cropped; K follows."""
  if patch == 0:
    return sample
  return transforms.resize_and_crop(sample, patch_multiple_size(sample.image_hw, patch))


def model_image(protocol: Protocol, sample: Sample) -> Sample:
  """The nearest MapAnything aspect size at model_long_side, by scaling to cover and cropping."""
  size = transforms.nearest_size(sample.image_hw, transforms.aspect_sizes(protocol.model_long_side))
  return transforms.resize_and_crop(sample, size)


def prepare_image(protocol: Protocol, sample: Sample) -> Sample:
  """The image the model sees under the protocol: the protocol's crop then a patch multiple, or
  the model's aspect bucket."""
  if protocol.image == "model":
    return model_image(protocol, sample)
  return to_patch_multiple(protocol_image(protocol, sample), protocol.patch)


def prepare_sample(protocol: Protocol, sample: Sample, index: int) -> Sample:
  """The benchmark problem of the reader's sample `index`. It is voxelized, budgeted, perturbed
  and has the protocol image. Its T_cam0_scan is the ground truth of the prepared scan."""
  if not isinstance(sample, Sample):
    raise ValueError(f"sample must be a Sample, got {type(sample).__name__}")
  sample = subsample(protocol, sample, index)
  if protocol.perturbation != "none":
    sample = transforms.move_scan(sample, scan_motion(protocol, sample.T_cam0_scan, index))
  return prepare_image(protocol, sample)


_OPTIONAL = {"voxel": float, "image_hw": tuple}  # Protocol fields that may be None


def benchmark_config(name: str, root: str | None, table: str, sources: dict,
                     groups: dict | None = None, **protocol):
  """The ConfigDict every configs/eval/*.py returns: name, root, cache_dir, checkpoint, model,
  grid size, batch size, a per-source sample limit, the table layout, the Protocol fields (its
  defaults unless given; None ones as typed placeholders, overridable) and groups.

  sources: (root, cache_dir) references -> {source name: make_source spec}, so that
  --config.root= reaches every source.
  """
  import ml_collections  # noqa: PLC0415
  from ml_collections import config_dict  # noqa: PLC0415
  c = ml_collections.ConfigDict()
  c.name = name
  c.root = config_dict.placeholder(str) if root is None else root
  c.cache_dir = config_dict.placeholder(str)  # the indoor readers' fused-map cache
  c.checkpoint = config_dict.placeholder(str)
  c.model = dict(preset="full", overrides={})
  c.grid_size = config_dict.placeholder(float)  # None: the model's adaptive grid
  c.batch_size = 1
  c.max_samples = config_dict.placeholder(int)  # per source; None = all
  c.table = table
  fields = dataclasses.asdict(Protocol(name=name, **protocol))
  c.protocol = {k: config_dict.placeholder(_OPTIONAL[k]) if v is None else v
                for k, v in fields.items()}
  c.sources = sources(c.get_ref("root"), c.get_ref("cache_dir"))
  c.groups = groups or {}
  return c
