"""open3d imports from a plain install (libusb preloaded from the wheel) and works."""

import numpy as np

from drs_vpt_jax.utils.o3d import import_open3d


def test_open3d_imports_and_voxel_downsamples():
  o3d = import_open3d()
  pts = np.random.default_rng(0).uniform(0, 1, (2000, 3))
  cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
  down = cloud.voxel_down_sample(0.25)
  voxels = np.unique(np.floor((pts - pts.min(0) + 0.125) / 0.25).astype(int), axis=0)
  assert len(down.points) == len(voxels)  # brute force; open3d puts the grid origin half a voxel below the min bound
