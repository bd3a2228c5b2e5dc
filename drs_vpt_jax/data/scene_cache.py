"""Rendered synthetic scenes on disk: each seed ray cast once, any number of perturbations.

A scene is a function of (SyntheticConfig, seed) alone, and its perturbation is applied to the
scan afterwards (pipeline.ToExample), so a rendered scene serves every epoch and every
perturbation of it. Layout: `<root>/<config digest>/<seed>.npz`, root by default
~/.cache/drs_vpt_jax/scenes, the digest over the config's fields and the generator's version
(another image size, LiDAR or generator is another folder). An entry is written to a temporary file and renamed, so a killed run leaves
none half-written; read back, it must load, carry its own seed and digest and pass
`sample.validate`, else it is rendered again and rewritten (logged, counted in `rerendered`).
`python -m drs_vpt_jax.data.precompute --source synthetic` fills a cache ahead of training.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import tempfile
import zipfile

import numpy as np

from drs_vpt_jax.data.sample import BadSample, Sample, validate
from drs_vpt_jax.data.synthetic import GENERATOR_VERSION, SyntheticScenes, render_sample

log = logging.getLogger(__name__)

DEFAULT_ROOT = "~/.cache/drs_vpt_jax/scenes"
_ARRAYS = ("images", "intrinsics", "T_cam0_cami", "points", "T_cam0_scan")
_OPTIONAL = ("depth", "normals", "intensity")  # stored where the sample has them


def config_digest(scenes: SyntheticScenes) -> str:
  """16 hex digits over the scene generator's config and version (the seed is the file
  name): a changed generator never reads the entries of the old one."""
  fields = json.dumps(dataclasses.asdict(scenes.config) | {"version": GENERATOR_VERSION},
                      sort_keys=True)
  return hashlib.sha256(fields.encode()).hexdigest()[:16]


class CachedScenes:
  """`SyntheticScenes` read through the disk cache (same items, same order)."""

  def __init__(self, scenes: SyntheticScenes, root: str = DEFAULT_ROOT):
    self.scenes, self.digest = scenes, config_digest(scenes)
    self.folder = os.path.join(os.path.expanduser(root), self.digest)
    os.makedirs(self.folder, exist_ok=True)
    self.rendered = self.rerendered = 0  # this process's renders (and of those, bad entries)

  def __len__(self) -> int:
    return len(self.scenes)

  def seed(self, i: int) -> int:
    return self.scenes.first_seed + int(i)

  def path(self, i: int) -> str:
    return os.path.join(self.folder, f"{self.seed(i)}.npz")

  def __getitem__(self, i: int) -> Sample:
    path = self.path(i)
    if os.path.isfile(path):
      try:
        return self._read(path, self.seed(i))
      except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as e:
        log.warning("scene cache: %s is unreadable (%s); rendering it again", path, e)
        self.rerendered += 1
    sample = render_sample(self.seed(i), self.scenes.config)
    self._write(path, sample, self.seed(i))
    self.rendered += 1
    return sample

  def _read(self, path: str, seed: int) -> Sample:
    with np.load(path, allow_pickle=False) as f:
      meta = json.loads(str(f["meta"]))
      if meta["seed"] != seed or meta["digest"] != self.digest:
        raise ValueError(f"holds seed {meta['seed']} of {meta['digest']}, not {seed}")
      arrays = {k: f[k] for k in _ARRAYS + _OPTIONAL if k in f}
    try:
      return validate(Sample(is_metric=meta["is_metric"], dataset=meta["dataset"],
                             scene=meta["scene"], frames=tuple(meta["frames"]),
                             scan_id=meta["scan_id"], **arrays))
    except BadSample as e:
      raise ValueError(str(e)) from e

  def _write(self, path: str, sample: Sample, seed: int) -> None:
    meta = {"seed": seed, "digest": self.digest, "is_metric": sample.is_metric,
            "dataset": sample.dataset, "scene": sample.scene, "frames": list(sample.frames),
            "scan_id": sample.scan_id}
    arrays = {k: getattr(sample, k) for k in _ARRAYS + _OPTIONAL if getattr(sample, k) is not None}
    fd, tmp = tempfile.mkstemp(suffix=".npz.tmp", dir=self.folder)
    try:
      with os.fdopen(fd, "wb") as f:
        np.savez_compressed(f, meta=np.asarray(json.dumps(meta)), **arrays)
      os.replace(tmp, path)
    except BaseException:
      if os.path.exists(tmp):
        os.remove(tmp)
      raise
