"""Sources by name, for configs: `make_source({"kind": ..., **arguments})`.

  synthetic      SyntheticScenes(SyntheticConfig(**scenes), split, size); with `cache` (a
                 folder) read through scene_cache.CachedScenes: each scene rendered once
  kitti_odometry KittiOdometry(root, sequences, cameras)
  kitti_object   KittiObject(root, split)
  kitti_raw      KittiRaw(root, drives, camera): a raw-release day folder and its drives
  nuscenes       NuScenes(root, version, ...)
  argoverse2     Argoverse2(root, logs, cameras, max_gap_ms, scan_frame, motion_compensate)
  pandaset       PandaSet(root, sequences, cameras, lidar, max_gap_ms)
  oxford_spires  OxfordSpires(root, calibration, sequences, cameras, mode "sweep" / "map", ...)
  grandtour      GrandTour(root, missions, lidar, cameras, max_gap_ms, odometry)
  dgp            DGP(root, camera, lidar, scenes): TRI's DGP scenes (DDAD's format)
  sevenscenes    SevenScenes(root, scene, split) queries, or with num_views: CovisibleSets of
                 the split (training), covisibility cached next to the map cache
  twelvescenes   TwelveScenes(root, room, split), num_views as sevenscenes
  generic        GenericFolder(folders) or GenericFolder(root): a folder of scene.json folders
  wai            Wai(root, scenes, num_views, threshold, depth_key, is_metric, ...): MapAnything's
                 WAI scene folders
  megadepth      MegaDepth(root, scenes, num_views, model, images, depths): SfM points, up to scale
  eth3d          ETH3D(root, scenes, num_views, scans, voxel): DSLR images against the laser scans
  wildrgbd       WildRGBD(root, categories, split, num_views, ...): object videos, fused depth
  scannetpp      ScanNetPP(root, scenes, split, num_views, scan, depth): DSLR against the laser scan

The LiDAR-and-camera kinds (kitti_odometry, nuscenes, argoverse2, pandaset, oxford_spires,
grandtour, dgp) take `num_views` too: N-view samples of one sequence and camera
(covisibility.CovisibleItems), with `covisibility_cache` (default
~/.cache/drs_vpt_jax/covisibility; `python -m drs_vpt_jax.data.precompute` fills it for a
whole root) and `window`.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

from drs_vpt_jax.data import covisibility, scene_cache, synthetic
from drs_vpt_jax.data.readers import (argoverse2, dgp, eth3d, generic, grandtour, kitti, megadepth,
                                      nuscenes, oxford_spires, pandaset, scannetpp, sevenscenes,
                                      twelvescenes, wai, wildrgbd)


def _synthetic(scenes: Mapping | None = None, split: str = "train", size: int = 100_000,
               cache: str | None = None):
  config = synthetic.SyntheticConfig(**{k: tuple(v) if isinstance(v, list) else v
                                        for k, v in (scenes or {}).items()})
  source = synthetic.SyntheticScenes(config, split, size)
  return source if cache is None else scene_cache.CachedScenes(source, cache)


def _posed_depth(reader):
  def make(num_views: int | None = None, seed: int = 0, **kwargs):
    scene = reader(**kwargs)
    if not num_views:
      return scene
    cache = os.path.join(scene.cache_dir, os.path.basename(scene.map_path)[:-4] + "-covis.npy")
    return covisibility.CovisibleSets(scene, num_views, split=scene.split, seed=seed, cache=cache)
  return make


def _sequences(reader, kind: str):
  def make(num_views: int | None = None, seed: int = 0, covisibility_cache: str | None = None,
           window: int | None = covisibility.WINDOW, **kwargs):
    source = reader(**kwargs)
    if not num_views or num_views == 1:
      return source
    folder = covisibility.cache_folder(
        os.path.expanduser(covisibility_cache or covisibility.DEFAULT_CACHE),
        {"kind": kind, **kwargs}, window)
    return covisibility.CovisibleItems(source, num_views, folder, seed, window)
  return make


KINDS = {
    "synthetic": _synthetic,
    "kitti_odometry": _sequences(kitti.KittiOdometry, "kitti_odometry"),
    "kitti_object": kitti.KittiObject,
    "kitti_raw": kitti.KittiRaw,
    "nuscenes": _sequences(nuscenes.NuScenes, "nuscenes"),
    "argoverse2": _sequences(argoverse2.Argoverse2, "argoverse2"),
    "pandaset": _sequences(pandaset.PandaSet, "pandaset"),
    "oxford_spires": _sequences(oxford_spires.OxfordSpires, "oxford_spires"),
    "grandtour": _sequences(grandtour.GrandTour, "grandtour"),
    "dgp": _sequences(dgp.DGP, "dgp"),
    "sevenscenes": _posed_depth(sevenscenes.SevenScenes),
    "twelvescenes": _posed_depth(twelvescenes.TwelveScenes),
    "generic": generic.GenericFolder,
    "wai": wai.Wai,
    "megadepth": megadepth.MegaDepth,
    "eth3d": eth3d.ETH3D,
    "wildrgbd": wildrgbd.WildRGBD,
    "scannetpp": scannetpp.ScanNetPP,
}


def make_source(spec: Mapping[str, Any]):
  """A random-access source from {"kind": name, **constructor arguments}."""
  spec = dict(spec.to_dict() if hasattr(spec, "to_dict") else spec)
  kind = spec.pop("kind", None)
  if kind not in KINDS:
    raise ValueError(f"unknown source kind {kind!r}; expected one of {sorted(KINDS)}")
  spec = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.items()}
  return KINDS[kind](**spec)
