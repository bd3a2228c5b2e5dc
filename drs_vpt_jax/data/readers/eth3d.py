"""ETH3D high-resolution multi-view (training scenes): undistorted DSLR images against the
scene's laser scans.

    ROOT/<scene>/images/dslr_images_undistorted/DSC_*.JPG
    ROOT/<scene>/dslr_calibration_undistorted/{cameras,images,points3D}.txt   COLMAP, PINHOLE,
                                  image names relative to images/
    ROOT/<scene>/dslr_scan_eval/scan_alignment.mlp (or scan_clean/)   MeshLab project: per scan
                                  PLY a row-major 4x4 MLMatrix44 mapping it into the COLMAP frame

The layout and conventions are ETH3D's (ETH3D/multi-view-evaluation src/meshlab_project.cc,
ETH3D/dataset-pipeline; docs/data.md). The model is read with pycolmap, the scans with open3d;
the MeshLab project is XML (the standard library's parser: no maintained reader of the format
exists on the registry short of pymeshlab, a whole MeshLab build). Choices:
  - the scan: every scan of the project moved into the COLMAP frame (p = M p_scan), merged and
    reduced to voxel centroids at `voxel` (cached): metric, the paper's laser-scanner clouds;
    `scans="dslr_scan_eval"` (the evaluation's scans and alignment) or "scan_clean";
  - depth: none (ETH3D's ground-truth depth exists only for the distorted images; MapAnything's
    WAI conversion resamples it: read that with kind="wai" for depth supervision);
  - views: one per registered image, or `num_views` walked over shared SfM points as MegaDepth.
"""

from __future__ import annotations

import hashlib
import os
import xml.etree.ElementTree as ElementTree

import numpy as np

from drs_vpt_jax.data.readers.colmap import SfMModel
from drs_vpt_jax.data.depth_maps import DEFAULT_CACHE_DIR, fuse_cached
from drs_vpt_jax.data.io import need, read_scan
from drs_vpt_jax.data.readers.memo import Memo
from drs_vpt_jax.data.sample import BadSample, Sample, make_sample, relative_to_view0

DATASET = "eth3d"


def read_meshlab_project(path: str) -> list[tuple[str, np.ndarray]]:
  """[(scan file, M [4, 4] scan -> global)] of a MeshLab .mlp, files resolved against it."""
  try:
    tree = ElementTree.parse(need(path, DATASET))
  except ElementTree.ParseError as e:
    raise BadSample(f"{DATASET}: cannot parse {path}: {e}") from e
  out = []
  for mesh in tree.getroot().iter("MLMesh"):
    matrix = mesh.find("MLMatrix44")
    try:
      M = np.array(matrix.text.split(), np.float64).reshape(4, 4)
    except (AttributeError, ValueError) as e:
      raise BadSample(f"{DATASET}: {path}: mesh {mesh.get('filename')} has no 4x4 "
                      "MLMatrix44") from e
    if not np.allclose(M[3], [0, 0, 0, 1]) or not np.all(np.isfinite(M)):
      raise BadSample(f"{DATASET}: {path}: the matrix of {mesh.get('filename')} is not rigid")
    out.append((os.path.join(os.path.dirname(path), mesh.get("filename", "")), M))
  if not out:
    raise BadSample(f"{DATASET}: {path} lists no MLMesh")
  return out


class ETH3D(Memo):
  """Random-access source: one sample per registered image of the listed scenes."""

  def __init__(self, root: str, scenes: tuple[str, ...] | None = None, *, num_views: int = 1,
               seed: int = 0, scans: str = "dslr_scan_eval", voxel: float = 0.05,
               cache_dir: str | None = None):
    if scans not in ("dslr_scan_eval", "scan_clean"):
      raise ValueError(f"{DATASET}: scans must be 'dslr_scan_eval' or 'scan_clean', got {scans!r}")
    calibrated = lambda d: os.path.isdir(os.path.join(root, d, "dslr_calibration_undistorted"))
    names = scenes or sorted(filter(calibrated, os.listdir(root) if os.path.isdir(root) else []))
    if not names:
      raise BadSample(f"{DATASET}: no <scene>/dslr_calibration_undistorted under {root}")
    self.root, self.scans, self.voxel = root, scans, voxel
    self.num_views, self.seed = num_views, seed
    self.cache_dir = os.path.expanduser(cache_dir or DEFAULT_CACHE_DIR)
    self.models = [SfMModel(os.path.join(root, s, "dslr_calibration_undistorted"), DATASET, s,
                            os.path.join(root, s, "images")) for s in names]
    self._items = [(k, f) for k, m in enumerate(self.models) for f in range(len(m.names))]

  def __len__(self) -> int:
    return len(self._items)

  def scan_points(self, scene: str) -> np.ndarray:
    """float32 [K, 3] the scene's laser scans in the COLMAP frame, voxel centroids (cached)."""
    return self.memo(("scan", scene), lambda: self._load_scans(scene))

  def _load_scans(self, scene: str) -> np.ndarray:
    project = os.path.join(self.root, scene, self.scans, "scan_alignment.mlp")
    entries = read_meshlab_project(project)
    key = repr([(os.path.abspath(f), os.path.getsize(need(f, DATASET)), M.tolist())
                for f, M in entries])
    cache = os.path.join(self.cache_dir, f"eth3d-{scene}-{self.scans}-{self.voxel:g}-"
                                         f"{hashlib.sha1(key.encode()).hexdigest()[:10]}.npy")
    def clouds():
      for path, M in entries:
        yield read_scan(path, DATASET)[0].astype(np.float64) @ M[:3, :3].T + M[:3, 3]
    return fuse_cached(clouds, self.voxel, cache)

  def __getitem__(self, i: int) -> Sample:
    """Sample of view(s) [V, H, W, 3], K, T_cam0_cami, the laser map, no depth."""
    k, f = self._items[i]
    model = self.models[k]
    views = model.walk(f, self.num_views, np.random.default_rng([self.seed, int(i)]))
    return make_sample(images=model.read_images(views),
                       intrinsics=np.stack([model.K[v] for v in views]),
                       T_cam0_cami=relative_to_view0(model.T_world_cam(views)),
                       points=self.scan_points(model.name),
                       T_cam0_scan=model.T_cam_world[views[0]], is_metric=True, dataset=DATASET,
                       scene=model.name, frames=tuple(model.names[v] for v in views),
                       scan_id=f"{model.name}/{self.scans}")
