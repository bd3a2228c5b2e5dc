"""ScanNet++ (v1 / v2) DSLR images against the scene's laser scan, depth rendered from its mesh.

    ROOT/data/<scene>/dslr/resized_images/DSC*.JPG        fisheye (OPENCV_FISHEYE)
    ROOT/data/<scene>/dslr/colmap/{cameras,images,points3D}.txt   world -> camera (OpenCV) in
                                                          the scans' frame, metres
    ROOT/data/<scene>/dslr/nerfstudio/transforms.json     per frame is_bad (frames skipped)
    ROOT/data/<scene>/scans/pc_aligned.ply, mesh_aligned_0.05.ply
    ROOT/splits/<split>.txt                               scene ids (nvs_sem_train, ...)

The layout is the toolkit's (scannetpp/scannetpp common/scene_release.py, dslr/undistort.py,
common/render.py; docs/data.md). The poses come from the COLMAP model (pycolmap), which is in
the scans' frame; nerfstudio/transforms.json is in a re-axed world (x <-> y, z flipped, OpenGL
cameras), so it is read only for its is_bad flags. Choices:
  - images: undistorted to a pinhole camera of the same size with OpenCV's fisheye model, as
    the toolkit's undistort.py (balance 0; its principal point is not forced to the centre);
  - the scan: the laser point cloud (`scan="pc_aligned"`, voxel centroids at `voxel`, cached) or
    the mesh's vertices (`"mesh"`): metric;
  - depth: rendered from mesh_aligned_0.05.ply at the undistorted camera (open3d ray casting;
    MapAnything renders the same mesh with nvdiffrast), `depth=False` skips it;
  - views: `num_views` walked over shared SfM points (colmap/points3D.txt), as MegaDepth.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter

import numpy as np

from drs_vpt_jax.data.readers.colmap import SfMModel
from drs_vpt_jax.data.depth_maps import DEFAULT_CACHE_DIR, fuse_cached
from drs_vpt_jax.data.io import need, read_scan
from drs_vpt_jax.data.readers.memo import Memo
from drs_vpt_jax.data.raycast import mesh_scene, z_depth
from drs_vpt_jax.data.sample import BadSample, Sample, make_sample, relative_to_view0
from drs_vpt_jax.data.readers.undistort import undistortion

DATASET = "scannetpp"
MESH = os.path.join("scans", "mesh_aligned_0.05.ply")


class ScanNetPP(Memo):
  """Random-access source: one sample per good registered DSLR image of the listed scenes."""

  def __init__(self, root: str, scenes: tuple[str, ...] | None = None, *,
               split: str | None = None, num_views: int = 1, seed: int = 0,
               scan: str = "pc_aligned", voxel: float = 0.02, depth: bool = True,
               cache_dir: str | None = None):
    if scan not in ("pc_aligned", "mesh"):
      raise ValueError(f"{DATASET}: scan must be 'pc_aligned' or 'mesh', got {scan!r}")
    self.root, self.scan, self.voxel, self.with_depth = root, scan, voxel, depth
    self.num_views, self.seed, self.skipped = num_views, seed, Counter()
    self.cache_dir = os.path.expanduser(cache_dir or DEFAULT_CACHE_DIR)
    names = list(scenes or self._split(split))
    if not names:
      raise BadSample(f"{DATASET}: no scene with dslr/colmap under {root}/data")
    self.models = [SfMModel(self._path(s, "dslr", "colmap"), DATASET, s,
                            self._path(s, "dslr", "resized_images"), pinhole_only=False)
                   for s in names]
    self._items = [(k, f) for k, m in enumerate(self.models) for f in self._good(m)]

  def _path(self, scene: str, *parts: str) -> str:
    return os.path.join(self.root, "data", scene, *parts)

  def _split(self, split: str | None) -> list[str]:
    if split is not None:
      path = need(os.path.join(self.root, "splits", f"{split}.txt"), DATASET)
      return [line.strip() for line in open(path) if line.strip()]
    data = os.path.join(self.root, "data")
    return sorted(d for d in (os.listdir(data) if os.path.isdir(data) else [])
                  if os.path.isdir(self._path(d, "dslr", "colmap")))

  def _good(self, model: SfMModel) -> list[int]:
    """Image indices not flagged is_bad in nerfstudio/transforms.json (all if it is absent)."""
    path = self._path(model.name, "dslr", "nerfstudio", "transforms.json")
    bad = set()
    if os.path.isfile(path):
      try:
        frames = json.load(open(path)).get("frames", [])
        bad = {os.path.basename(f["file_path"]) for f in frames if f.get("is_bad")}
      except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise BadSample(f"{DATASET}: cannot read {path}: {e!r}") from e
    self.skipped["frames flagged is_bad"] += sum(os.path.basename(n) in bad for n in model.names)
    return [f for f, n in enumerate(model.names) if os.path.basename(n) not in bad]

  def __len__(self) -> int:
    return len(self._items)

  def _camera(self, model: SfMModel, v: int):
    """The Undistortion of image v's camera (memoised per camera)."""
    key = ("camera", model.name, model.models[v], tuple(model.params[v]), model.hw[v])
    if model.models[v] not in ("OPENCV_FISHEYE", "OPENCV", "PINHOLE"):
      raise BadSample(f"{DATASET}: {model.name}: camera model {model.models[v]} is not read")
    return self.memo(key, lambda: undistortion(model.models[v], model.K[v],
                                               model.params[v][4:], model.hw[v]))

  def scan_points(self, scene: str) -> np.ndarray:
    return self.memo(("scan", scene), lambda: self._load_scan(scene))

  def _load_scan(self, scene: str) -> np.ndarray:
    path = need(self._path(scene, "scans", "pc_aligned.ply" if self.scan == "pc_aligned"
                           else "mesh_aligned_0.05.ply"), DATASET)
    key = hashlib.sha1(f"{os.path.abspath(path)}|{os.path.getsize(path)}".encode()).hexdigest()
    cache = os.path.join(self.cache_dir, f"scannetpp-{scene}-{self.scan}-{self.voxel:g}-"
                                         f"{key[:10]}.npy")
    return fuse_cached(lambda: [read_scan(path, DATASET)[0]], self.voxel, cache)

  def _depth(self, model: SfMModel, v: int, K: np.ndarray) -> np.ndarray:
    path = need(self._path(model.name, MESH), DATASET)
    try:
      scene = self.memo(("mesh", model.name), lambda: mesh_scene(path))
    except ValueError as e:
      raise BadSample(f"{DATASET}: {e}") from e
    return z_depth(scene, np.linalg.inv(model.T_cam_world[v]), K, model.hw[v])

  def __getitem__(self, i: int) -> Sample:
    """Sample: pinhole view(s) [V, H, W, 3] and K, T_cam0_cami, the laser scan, mesh depth."""
    k, f = self._items[i]
    model = self.models[k]
    views = model.walk(f, self.num_views, np.random.default_rng([self.seed, int(i)]))
    cameras = [self._camera(model, v) for v in views]
    images = [c(image) for c, image in zip(cameras, model.read_images(views))]
    depth = np.stack([self._depth(model, v, c.K) for v, c in zip(views, cameras)]) \
        if self.with_depth else None
    return make_sample(images=np.stack(images), intrinsics=np.stack([c.K for c in cameras]),
                       T_cam0_cami=relative_to_view0(model.T_world_cam(views)),
                       points=self.scan_points(model.name),
                       T_cam0_scan=model.T_cam_world[views[0]], is_metric=True, dataset=DATASET,
                       scene=model.name, frames=tuple(model.names[v] for v in views),
                       scan_id=f"{model.name}/{self.scan}", depth=depth)
