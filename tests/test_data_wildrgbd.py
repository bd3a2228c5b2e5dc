"""WildRGB-D object videos in the release layout: rgb/ and depth/ PNGs (uint16 mm), a metadata
JSON with K column-major, cam_poses.txt (id + row-major camera-to-world), nvs_list.json."""

import json
import os

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.sources import make_source
from drs_vpt_jax.data.readers.wildrgbd import WildRGBD

HW = (48, 64)
K = np.array([[55.0, 0, 32.0], [0, 55.0, 24.0], [0, 0, 1]])


def _T(i):
  """camera-to-world of frame i: circling the object at the origin, 1.2 m away."""
  a = np.radians(10.0 * i)
  T = np.eye(4)
  T[:3, :3] = Rotation.from_euler("y", -10.0 * i, degrees=True).as_matrix()
  T[:3, 3] = (1.2 * np.sin(a), 0.0, -1.2 * np.cos(a))
  return T


def _sphere_depth(T, radius=0.3):
  """z-depth of a sphere at the origin seen by camera T (0 where the ray misses)."""
  v, u = np.mgrid[:HW[0], :HW[1]]
  d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(HW)], -1)
  dw = d @ T[:3, :3].T
  o = T[:3, 3]
  a, b, c = (dw * dw).sum(-1), 2 * dw @ o, o @ o - radius ** 2
  disc = b * b - 4 * a * c
  s = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
  return np.where(disc > 0, s, 0.0)  # s is the z-depth: d has z = 1


def write_scene(root, category="mug", scene="scene_000", frames=6, split=True):
  folder = os.path.join(root, category, "scenes", scene)
  for d in ("rgb", "depth", "masks"):
    os.makedirs(os.path.join(folder, d))
  json.dump({"w": HW[1], "h": HW[0], "K": K.T.reshape(-1).tolist()},
            open(os.path.join(folder, "metadata"), "w"))  # column-major, as released
  lines = []
  for i in range(frames):
    depth_mm = np.round(_sphere_depth(_T(i)) * 1000).astype(np.uint16)
    Image.fromarray(depth_mm).save(os.path.join(folder, "depth", f"{i:05d}.png"))
    Image.fromarray(np.full((*HW, 3), 40 + 10 * i, np.uint8)).save(
        os.path.join(folder, "rgb", f"{i:05d}.png"))
    lines.append(" ".join([str(i)] + [f"{x:.9f}" for x in _T(i).reshape(-1)]))
  open(os.path.join(folder, "cam_poses.txt"), "w").write("\n".join(lines) + "\n")
  if split:
    json.dump({"train": [f"scenes/{scene}"], "val": []},
              open(os.path.join(root, category, "nvs_list.json"), "w"))
  return folder


def test_frames_map_and_column_major_intrinsics(tmp_path):
  write_scene(tmp_path)
  ds = WildRGBD(str(tmp_path), cache_dir=str(tmp_path / "cache"))
  assert len(ds) == 6
  s = ds[3]
  np.testing.assert_allclose(s.intrinsics[0], K)  # transposed back from the release's order
  np.testing.assert_allclose(s.T_cam0_scan, np.linalg.inv(_T(3)), atol=1e-6)
  assert s.is_metric and s.frames == ("00003",) and s.scene == "mug/scenes/scene_000"
  np.testing.assert_allclose(np.linalg.norm(s.points, axis=1), 0.3, atol=0.01)  # on the sphere
  valid = s.depth[0] > 0
  np.testing.assert_allclose(s.depth[0][valid], _sphere_depth(_T(3))[valid], atol=1e-3)


def test_views_split_and_bad_input(tmp_path):
  write_scene(tmp_path)
  ds = make_source({"kind": "wildrgbd", "root": str(tmp_path), "num_views": 3,
                    "cache_dir": str(tmp_path / "cache")})
  s = ds[0]
  assert s.num_views == 3 and len(set(s.frames)) == 3
  with pytest.raises(BadSample, match="no scene of split 'val'"):
    WildRGBD(str(tmp_path), split="val")
  folder = write_scene(tmp_path / "b", split=False)
  meta = os.path.join(folder, "metadata")
  json.dump({"w": HW[1], "h": HW[0], "K": K.reshape(-1).tolist()}, open(meta, "w"))  # row-major
  with pytest.raises(BadSample, match="not a pinhole matrix"):
    WildRGBD(str(tmp_path / "b"))
