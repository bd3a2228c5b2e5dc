"""Microsoft 7-Scenes in its official layout (eval_protocols.md 2.3).

    ROOT/SCENE/TrainSplit.txt, TestSplit.txt     lines "sequence1", "sequence3", ...
    ROOT/SCENE/seq-NN/frame-NNNNNN.color.png      640x480 RGB (.color.jpg accepted: copies in
                                                  the wild re-encode the colour frames)
                      frame-NNNNNN.depth.png      uint16 mm, 0 and 65535 invalid
                      frame-NNNNNN.pose.txt       4x4 camera-to-world, metres

Choices:
  - Queries are the test split's frames (`split="train"` serves the training frames instead);
    the scan is the map fused from every `MapConfig.stride`-th training frame's depth
    (depth_maps.build_map: 2 cm voxel centroids by default, cached on disk).
  - Intrinsics fx = fy = 585, cx = 320, cy = 240: the depth camera's, with which the published
    (KinectFusion, "dSLAM") poses were made. The colour image is treated as registered to the
    depth (a misalignment of about 2.5 cm remains, as most users of the data accept); ACE's
    RGB-registered variant (focal 525, pose . inv(d_to_rgb)) is not what this reads.
  - Frames are the (sequence, index) pairs of the pose files found in each listed sequence, in
    order; a frame's id is "seq-NN/frame-NNNNNN".
  - A missing file or sequence, or a pose with non-finite values, raises BadSample naming the
    path (7-Scenes has no invalid poses, so nothing is skipped).
"""

from __future__ import annotations

import os
import re

import numpy as np

from drs_vpt_jax.data.depth_maps import MapConfig, PosedDepthScene
from drs_vpt_jax.data.io import need, read_depth_png, read_image, read_matrix
from drs_vpt_jax.data.sample import BadSample

DATASET = "7scenes"
SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
K_DEPTH = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
_SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
_POSE = re.compile(r"^frame-(\d+)\.pose\.txt$")


def read_split(path: str) -> list[str]:
  """Sequence directory names ("seq-01", ...) listed in a TrainSplit.txt / TestSplit.txt."""
  names = []
  for line in open(need(path, DATASET)):
    line = line.strip()
    if not line:
      continue
    m = re.fullmatch(r"sequence\s*(\d+)", line, re.IGNORECASE)
    if m is None:
      raise BadSample(f"{DATASET}: cannot parse {line!r} in {path} (expected 'sequenceN')")
    names.append(f"seq-{int(m.group(1)):02d}")
  return names


class SevenScenes(PosedDepthScene):
  """One 7-Scenes scene: `frames(split)`, `map_points()`, `sample(frames)`, len / getitem."""

  dataset = DATASET

  def __init__(self, root: str, scene: str, split: str = "test",
               map_config: MapConfig | None = None, cache_dir: str | None = None):
    """root: the folder holding the scene folders; scene: e.g. "redkitchen"."""
    self.scene = scene
    self.root = os.path.join(root, scene)
    self._setup(split, map_config, cache_dir)

  def frames(self, split: str) -> list[tuple[str, int]]:
    """(sequence, frame index) of every posed frame of the split's sequences, in order."""
    out = []
    for seq in read_split(os.path.join(self.root, _SPLIT_FILES[split])):
      folder = os.path.join(self.root, seq)
      if not os.path.isdir(folder):
        raise BadSample(f"{DATASET}: missing sequence folder {folder}")
      index = sorted(int(m.group(1)) for m in map(_POSE.match, os.listdir(folder)) if m)
      if not index:
        raise BadSample(f"{DATASET}: no frame-*.pose.txt in {folder}")
      out += [(seq, i) for i in index]
    return out

  def frame_id(self, frame: tuple[str, int]) -> str:
    return f"{frame[0]}/frame-{frame[1]:06d}"

  def _path(self, frame: tuple[str, int], suffix: str) -> str:
    return os.path.join(self.root, self.frame_id(frame) + suffix)

  def _image(self, frame):
    png = self._path(frame, ".color.png")
    jpg = self._path(frame, ".color.jpg")
    return read_image(jpg if not os.path.isfile(png) and os.path.isfile(jpg) else png,
                      DATASET), K_DEPTH

  def _posed_depth(self, frame):
    depth = read_depth_png(self._path(frame, ".depth.png"), DATASET)
    return depth, K_DEPTH, read_matrix(self._path(frame, ".pose.txt"), DATASET)
