"""Stanford 12-Scenes in its released layout (eval_protocols.md 2.4).

    ROOT/ROOM/info.txt     "key = value" lines: m_colorWidth/Height, m_depthWidth/Height,
                           m_depthShift, m_calibrationColorIntrinsic, m_calibrationDepthIntrinsic
                           (4x4 row-major), m_calibration*Extrinsic
    ROOT/ROOM/split.txt    "sequence0 [frames=N]  [start=S ; end=E]", then the other sequences
    ROOT/ROOM/data/frame-NNNNNN.color.jpg   RGB (1296x968 in the release)
                   frame-NNNNNN.depth.png   uint16, m_depthShift units (mm), 0 = invalid (640x480)
                   frame-NNNNNN.pose.txt    4x4 camera-to-world; "INF" where tracking failed
ROOM is e.g. "apt1/kitchen" (building/room).

Choices:
  - Split: test = the first sequence's frames (S..E of the "sequence0" line, or 0..N-1 when the
    line has no start/end), train = every other frame, as DSAC*/ACE do.
  - Frames whose pose.txt holds a non-finite value (INF, nan) are skipped, never served and
    never fused; `skipped[split]` lists them and `num_skipped` counts them.
  - Images are resized (bilinear) to `image_hw`, by default the depth's size (640x480), so that
    a sample's depth and images share a grid without upsampling depth. Their K is the colour
    intrinsics of info.txt (fx and fy kept apart) scaled to that size with pixel centres at
    (c + 0.5) s - 0.5. DSAC*'s protocol uses focal = mean(fx, fy) because its code takes one
    focal; `mean_focal=True` reproduces that (fx and fy differ by 0.4 % in office2/5a).
  - The map (depth_maps.build_map, from the train frames) back-projects the sensor depth with
    the depth intrinsics of info.txt. A view's depth is that depth re-sampled (nearest) onto the
    image's camera: colour and depth share centre and orientation (both extrinsics are the
    identity, which the reader checks), so registering them is a per-axis pixel remap.
"""

from __future__ import annotations

import functools
import os
import re

import numpy as np

from drs_vpt_jax.data.depth_maps import MapConfig, PosedDepthScene
from drs_vpt_jax.data.io import need, read_depth_png, read_image, read_matrix
from drs_vpt_jax.data.sample import BadSample

DATASET = "12scenes"
ROOMS = ("apt1/kitchen", "apt1/living", "apt2/bed", "apt2/kitchen", "apt2/living", "apt2/luke",
         "office1/gates362", "office1/gates381", "office1/lounge", "office1/manolis",
         "office2/5a", "office2/5b")
_POSE = re.compile(r"^frame-(\d+)\.pose\.txt$")
_SEQUENCE = re.compile(r"sequence(\d+)\s*\[frames=(\d+)\](?:\s*\[start=(\d+)\s*;\s*end=(\d+)\])?")


def read_info(path: str) -> dict[str, str]:
  """info.txt as {key: value string}."""
  out = {}
  for line in open(need(path, DATASET)):
    if "=" in line:
      key, value = line.split("=", 1)
      out[key.strip()] = value.strip()
  return out


def _info_matrix(info: dict[str, str], key: str, path: str) -> np.ndarray:
  """A 4x4 row-major matrix entry of info.txt as float64 [4, 4]."""
  try:
    values = np.array(info[key].split(), np.float64)
  except KeyError:
    raise BadSample(f"{DATASET}: {path} has no {key}") from None
  except ValueError as e:
    raise BadSample(f"{DATASET}: cannot parse {key} in {path}: {e}") from e
  if values.size != 16 or not np.all(np.isfinite(values)):
    raise BadSample(f"{DATASET}: {key} in {path} is not 16 finite numbers")
  return values.reshape(4, 4)


def _info_int(info: dict[str, str], key: str, path: str) -> int:
  try:
    return int(info[key])
  except KeyError:
    raise BadSample(f"{DATASET}: {path} has no {key}") from None
  except ValueError as e:
    raise BadSample(f"{DATASET}: cannot parse {key} in {path}: {e}") from e


def read_test_range(path: str) -> range:
  """The frame indices of the first sequence of a split.txt (the test frames)."""
  for line in open(need(path, DATASET)):
    m = _SEQUENCE.search(line)
    if m:
      if m.group(3) is None:
        return range(int(m.group(2)))
      return range(int(m.group(3)), int(m.group(4)) + 1)
  raise BadSample(f"{DATASET}: no 'sequenceN [frames=N]' line in {path}")


def read_pose_or_none(path: str) -> np.ndarray | None:
  """camera-to-world [4, 4] float64, or None where pose.txt flags it invalid (INF / nan)."""
  def finite(token):
    try:
      return bool(np.isfinite(float(token)))
    except ValueError:
      return True  # not a number: read_matrix reports it
  if not all(finite(t) for t in open(need(path, DATASET)).read().split()):
    return None
  return read_matrix(path, DATASET)


def _scaled(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
  """K [3, 3] of an image resized by (sx, sy): f' = f s, c' = (c + 0.5) s - 0.5."""
  out = np.array(K, np.float64)
  out[0, [0, 2]] = [K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5]
  out[1, [1, 2]] = [K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5]
  return out


class TwelveScenes(PosedDepthScene):
  """One 12-Scenes room: `frames(split)`, `map_points()`, `sample(frames)`, len / getitem."""

  dataset = DATASET

  def __init__(self, root: str, room: str, split: str = "test",
               map_config: MapConfig | None = None, cache_dir: str | None = None,
               image_hw: tuple[int, int] | None = None, mean_focal: bool = False):
    """root: the folder holding the buildings; room: e.g. "apt1/kitchen".
    image_hw: (H, W) of the served images (default: the depth's size)."""
    self.scene = room
    self.root = os.path.join(root, room)
    self._setup(split, map_config, cache_dir)
    info_path = os.path.join(self.root, "info.txt")
    info = read_info(info_path)
    for key in ("m_calibrationColorExtrinsic", "m_calibrationDepthExtrinsic"):
      if key in info and not np.allclose(_info_matrix(info, key, info_path), np.eye(4)):
        raise BadSample(f"{DATASET}: {key} in {info_path} is not the identity (unsupported)")
    self.color_hw = (_info_int(info, "m_colorHeight", info_path),
                     _info_int(info, "m_colorWidth", info_path))
    self.depth_hw = (_info_int(info, "m_depthHeight", info_path),
                     _info_int(info, "m_depthWidth", info_path))
    self.depth_shift = float(info.get("m_depthShift", 1000))
    K_color = _info_matrix(info, "m_calibrationColorIntrinsic", info_path)[:3, :3]
    if mean_focal:
      K_color[0, 0] = K_color[1, 1] = (K_color[0, 0] + K_color[1, 1]) / 2
    self.K_depth = _info_matrix(info, "m_calibrationDepthIntrinsic", info_path)[:3, :3]
    self.image_hw = tuple(image_hw or self.depth_hw)
    self.K_image = _scaled(K_color, self.image_hw[1] / self.color_hw[1],
                           self.image_hw[0] / self.color_hw[0])

  @functools.cached_property
  def _poses(self) -> dict[int, np.ndarray | None]:
    """Every frame of data/ with its pose (None: invalid), in index order."""
    folder = os.path.join(self.root, "data")
    if not os.path.isdir(folder):
      raise BadSample(f"{DATASET}: missing folder {folder}")
    index = sorted(int(m.group(1)) for m in map(_POSE.match, os.listdir(folder)) if m)
    if not index:
      raise BadSample(f"{DATASET}: no frame-*.pose.txt in {folder}")
    return {i: read_pose_or_none(self._path(i, ".pose.txt")) for i in index}

  @functools.cached_property
  def _split(self) -> dict[str, list[int]]:
    test = read_test_range(os.path.join(self.root, "split.txt"))
    return {"test": [i for i in self._poses if i in test],
            "train": [i for i in self._poses if i not in test]}

  @property
  def skipped(self) -> dict[str, tuple[int, ...]]:
    """Frames of each split left out for an invalid (non-finite) pose."""
    return {s: tuple(i for i in f if self._poses[i] is None) for s, f in self._split.items()}

  @property
  def num_skipped(self) -> int:
    return sum(len(f) for f in self.skipped.values())

  def frames(self, split: str) -> list[int]:
    """Frame indices of the split with a valid pose, in order."""
    return [i for i in self._split[split] if self._poses[i] is not None]

  def frame_id(self, frame: int) -> str:
    return f"frame-{frame:06d}"

  def _path(self, frame: int, suffix: str) -> str:
    return os.path.join(self.root, "data", self.frame_id(frame) + suffix)

  def _image(self, frame):
    path = self._path(frame, ".color.jpg")
    image = read_image(path, DATASET)
    if image.shape[:2] != self.color_hw:
      raise BadSample(f"{DATASET}: {path} is {image.shape[1]}x{image.shape[0]}, info.txt says "
                      f"{self.color_hw[1]}x{self.color_hw[0]}")
    if self.image_hw != self.color_hw:
      from PIL import Image  # noqa: PLC0415
      size = (self.image_hw[1], self.image_hw[0])
      image = np.asarray(Image.fromarray(image).resize(size, Image.Resampling.BILINEAR))
    return image, self.K_image

  def _posed_depth(self, frame):
    path = self._path(frame, ".depth.png")
    depth = read_depth_png(path, DATASET, scale=self.depth_shift)
    if depth.shape != self.depth_hw:
      raise BadSample(f"{DATASET}: {path} is {depth.shape[1]}x{depth.shape[0]}, info.txt says "
                      f"{self.depth_hw[1]}x{self.depth_hw[0]}")
    T = self._poses.get(frame)
    if T is None:
      raise BadSample(f"{DATASET}: frame {frame} of {self.root} has no valid pose")
    return depth, self.K_depth, T
