"""WAI scenes written as MapAnything's processing writes them: scene_meta.json (ETH3D's keys),
PNG images, single-channel float16 ZIP EXR depth (OpenCV's "Y" channel, written here with
OpenEXR), and a precomputed float32 covisibility matrix in covisibility/v0/."""

import json
import os

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from drs_vpt_jax.data.sample import BadSample
from drs_vpt_jax.data.sources import make_source
from drs_vpt_jax.data.readers.wai import Wai

OpenEXR = pytest.importorskip("OpenEXR")
HW = (48, 64)
K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
WALL_Z = 4.0  # a wall at world z = 4 m, every camera looking at it from near z = 0


def _T(i):
  """camera-to-world of frame i: along world x, turned a little about y."""
  T = np.eye(4)
  T[:3, :3] = Rotation.from_euler("y", 3.0 * i, degrees=True).as_matrix()
  T[:3, 3] = (0.15 * i, 0.02 * i, 0.05 * (i % 2))
  return T


def _wall_depth(T):
  """z-depth of the wall z = WALL_Z seen by camera T."""
  v, u = np.mgrid[:HW[0], :HW[1]]
  rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(HW)], -1)
  world_dirs = rays @ T[:3, :3].T
  return (WALL_Z - T[2, 3]) / world_dirs[..., 2]


def _write_exr(path, depth):
  header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
  with OpenEXR.File(header, {"Y": depth.astype(np.float16)}) as f:
    f.write(path)


def write_scene(root, name="courtyard", frames=4, scale_type="metric", covisibility=None,
                camera_model="PINHOLE"):
  folder = os.path.join(root, name)
  for d in ("images", "depth"):
    os.makedirs(os.path.join(folder, d))
  entries = []
  for i in range(frames):
    Image.fromarray(np.full((*HW, 3), 30 * i, np.uint8)).save(
        os.path.join(folder, "images", f"DSC_{i:04d}.png"))
    depth = _wall_depth(_T(i))
    depth[:5, :5] = 0.0  # invalid
    depth[-3:, -3:] = -1.0  # "ambiguous" (MapAnything's undistortion border)
    _write_exr(os.path.join(folder, "depth", f"DSC_{i:04d}.exr"), depth)
    entries.append({"frame_name": f"DSC_{i:04d}", "image": f"images/DSC_{i:04d}.png",
                    "file_path": f"images/DSC_{i:04d}.png", "depth": f"depth/DSC_{i:04d}.exr",
                    "transform_matrix": _T(i).tolist(), "h": HW[0], "w": HW[1],
                    "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                    "is_portrait": "False"})
  meta = {"scene_name": name, "dataset_name": "eth3d", "version": 0.1, "shared_intrinsics": False,
          "camera_model": camera_model, "camera_convention": "opencv", "scale_type": scale_type,
          "scene_modalities": {}, "frames": entries,
          "frame_modalities": {"image": {"frame_key": "image", "format": "image"},
                               "depth": {"frame_key": "depth", "format": "depth"}}}
  json.dump(meta, open(os.path.join(folder, "scene_meta.json"), "w"))
  if covisibility is not None:
    os.makedirs(os.path.join(folder, "covisibility", "v0"))
    np.save(os.path.join(folder, "covisibility", "v0",
                         f"pairwise_covisibility--{frames}x{frames}.npy"),
            np.asarray(covisibility, np.float32))
  return folder


def test_scene_frames_depth_and_map(tmp_path):
  write_scene(tmp_path)
  ds = Wai(str(tmp_path), cache_dir=str(tmp_path / "cache"))
  assert len(ds) == 4
  s = ds[2]
  assert s.images.shape == (1, *HW, 3) and s.is_metric and s.frames == ("DSC_0002",)
  np.testing.assert_allclose(s.intrinsics[0], K)
  np.testing.assert_allclose(s.T_cam0_scan, np.linalg.inv(_T(2)), atol=1e-6)
  want = _wall_depth(_T(2))
  valid = s.depth[0] > 0
  assert not valid[:5, :5].any() and not valid[-3:, -3:].any()  # invalid and ambiguous
  np.testing.assert_allclose(s.depth[0][valid], want[valid], rtol=2e-3)  # float16 on disk
  # The fused map lies on the wall, and the sample's pose puts it in front of the camera.
  np.testing.assert_allclose(s.points[:, 2], WALL_Z, atol=0.03)
  cam = s.points @ s.T_cam0_scan[:3, :3].T + s.T_cam0_scan[:3, 3]
  assert (cam[:, 2] > 0).all()


def test_precomputed_covisibility_drives_the_sampler(tmp_path):
  """Frames {0, 1} and {2, 3} see each other, the two pairs not (the stored matrix says so,
  although the wall is in every view): 2-view samples stay inside a pair."""
  block = np.array([[0.9, 0.8, 0.0, 0.0], [0.8, 0.9, 0.0, 0.0], [0.0, 0.0, 0.9, 0.7],
                    [0.0, 0.0, 0.7, 0.9]])
  write_scene(tmp_path, covisibility=block)
  spec = {"kind": "wai", "root": str(tmp_path), "num_views": 2, "cache_dir": str(tmp_path / "c")}
  pairs = {tuple(sorted(make_source(spec | {"seed": seed})[i].frames))
           for seed in range(3) for i in range(4)}
  assert pairs == {("DSC_0000", "DSC_0001"), ("DSC_0002", "DSC_0003")}
  ds = make_source(spec)
  s = ds[0]
  T_world = [_T(int(f[-1])) for f in s.frames]
  np.testing.assert_allclose(s.T_cam0_cami[1], np.linalg.inv(T_world[0]) @ T_world[1], atol=1e-6)
  np.testing.assert_array_equal(ds.sources[0].matrix, block.astype(np.float32))  # read as stored
  assert not [f for f in os.listdir(tmp_path / "c") if f.endswith("-covis.npy")]  # none computed


def test_computed_covisibility_and_scale_type(tmp_path):
  write_scene(tmp_path, name="0000_0", scale_type="colmap")
  ds = Wai(str(tmp_path), num_views=3, cache_dir=str(tmp_path / "cache"))
  assert not ds[0].is_metric  # MegaDepth's arbitrary SfM scale: no scale loss
  matrix = ds.sources[0].matrix
  assert matrix.shape == (4, 4) and np.all(matrix[np.triu_indices(4, 1)] > 0.3)  # all see the wall
  assert any(f.endswith("-covis.npy") for f in os.listdir(tmp_path / "cache"))
  assert not os.path.exists(tmp_path / "0000_0" / "covisibility")  # never into the dataset


def test_bad_input_names_the_problem(tmp_path):
  write_scene(tmp_path, camera_model="OPENCV_FISHEYE")
  with pytest.raises(BadSample, match="camera model 'OPENCV_FISHEYE'.*undistortion"):
    Wai(str(tmp_path))
  folder = write_scene(tmp_path / "b")
  os.remove(os.path.join(folder, "depth", "DSC_0001.exr"))
  with pytest.raises(BadSample, match="missing file .*DSC_0001.exr"):
    Wai(str(tmp_path / "b"), cache_dir=str(tmp_path / "cache"))[1]
  open(os.path.join(folder, "depth", "DSC_0002.exr"), "wb").write(b"not an exr")
  with pytest.raises(BadSample, match="cannot read depth .*DSC_0002.exr"):
    Wai(str(tmp_path / "b"), cache_dir=str(tmp_path / "cache"))[2]
  with pytest.raises(BadSample, match="no <scene>/scene_meta.json"):
    Wai(str(tmp_path / "b" / "courtyard" / "images"))
