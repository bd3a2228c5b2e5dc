"""The rendered-scene cache (data/scene_cache.py): the same samples as rendering, each scene ray
cast once, bad entries rendered again and never trusted."""

import os
import shutil

import numpy as np

from drs_vpt_jax.data import scene_cache, synthetic
from drs_vpt_jax.data.sources import make_source

SMALL = dict(num_views=1, image_hw=(28, 42), lidar_beams=8, lidar_steps=64, map_views=2,
             map_hw=(12, 16))


def _scenes(size=3, **changes):
  return synthetic.SyntheticScenes(synthetic.SyntheticConfig(**(SMALL | changes)), "train", size)


def _same(a, b):
  for field in ("images", "intrinsics", "T_cam0_cami", "points", "T_cam0_scan", "depth",
                "normals"):
    np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
  assert (a.scene, a.frames, a.scan_id, a.is_metric, a.dataset) == (
      b.scene, b.frames, b.scan_id, b.is_metric, b.dataset)


def test_cached_scenes_equal_rendered_ones_and_are_rendered_once(tmp_path):
  scenes = _scenes()
  cached = scene_cache.CachedScenes(scenes, str(tmp_path))
  first = [cached[i] for i in range(len(scenes))]  # a room, a street, a room
  assert cached.rendered == 3 and len(os.listdir(cached.folder)) == 3
  again = scene_cache.CachedScenes(scenes, str(tmp_path))  # another process, say
  for i, sample in enumerate(first):
    _same(again[i], sample)
    _same(sample, scenes[i])
  assert again.rendered == 0


def test_bad_entries_are_rendered_again(tmp_path):
  scenes = _scenes()
  cached = scene_cache.CachedScenes(scenes, str(tmp_path))
  truth = [cached[i] for i in range(3)]
  with open(cached.path(0), "r+b") as f:  # cut short, as by a full disk
    f.truncate(os.path.getsize(cached.path(0)) // 2)
  shutil.copy(cached.path(2), cached.path(1))  # a valid file of another seed
  with open(cached.path(2), "wb") as f:
    f.write(b"not an npz")
  fresh = scene_cache.CachedScenes(scenes, str(tmp_path))
  for i in range(3):
    _same(fresh[i], truth[i])
  assert fresh.rendered == fresh.rerendered == 3
  assert scene_cache.CachedScenes(scenes, str(tmp_path))[1].scene == truth[1].scene  # rewritten


def test_another_scene_config_is_another_folder_and_sources_take_a_cache(tmp_path):
  a = scene_cache.CachedScenes(_scenes(), str(tmp_path))
  b = scene_cache.CachedScenes(_scenes(image_hw=(28, 56)), str(tmp_path))
  assert a.folder != b.folder
  source = make_source({"kind": "synthetic", "scenes": SMALL, "size": 2, "cache": str(tmp_path)})
  assert isinstance(source, scene_cache.CachedScenes) and source.folder == a.folder
  held_out = make_source({"kind": "synthetic", "scenes": SMALL, "split": "heldout", "size": 2,
                          "cache": str(tmp_path)})
  assert held_out.path(0).endswith(f"{synthetic.HELD_OUT_START}.npz")
  assert isinstance(make_source({"kind": "synthetic", "scenes": SMALL, "size": 2}),
                    synthetic.SyntheticScenes)
