"""The refinement's path on oracle features (align/oracle.py): rendered geometry whose energy
has its minimum exactly at the truth, so the fixed point there measures the path itself."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align import oracle
from drs_vpt_jax.align.refine import refine
from drs_vpt_jax.align.residuals import l2_normalize
from drs_vpt_jax.align.types import AlignConfig
from drs_vpt_jax.data import synthetic
from drs_vpt_jax.models.heads.pyramid import level_pixel_maps

# The synthetic training config's scenes (configs/mix.py): 112 x 154 images, an 8 x 11 grid.
SCENES = synthetic.SyntheticConfig(num_views=1, image_hw=(112, 154), lidar_beams=16,
                                   lidar_steps=512, map_views=3, map_hw=(45, 60))
SEEDS = [synthetic.HELD_OUT_START + i for i in range(4)]  # rooms and streets, held out


@functools.lru_cache(maxsize=None)  # each scene rendered once for the tests below
def _oracle(seed):
  sample = synthetic.render_sample(seed, SCENES)
  depth, normals = synthetic.view0_geometry(seed, SCENES)
  maps = level_pixel_maps((8, 11))
  levels = oracle.oracle_levels(depth, normals, sample.points,
                                sample.T_cam0_scan.astype(np.float64), sample.intrinsics[0],
                                (8, 11), maps)
  return sample, levels, maps


def _errors(sample, levels, maps, T_starts, config):
  """Per start of T_starts [S, 4, 4] (one batch), the (rotation deg, translation m) error
  after each level [L, S]."""
  starts = jnp.asarray(T_starts, jnp.float32)
  points = jnp.broadcast_to(jnp.asarray(sample.points), (len(starts),) + sample.points.shape)
  batched = [jax.tree.map(lambda x: jnp.broadcast_to(x, (len(starts),) + x.shape[1:]), lv)
             for lv in levels]
  K = jnp.broadcast_to(jnp.asarray(sample.intrinsics[:1]), (len(starts), 3, 3))
  T_levels = jax.jit(lambda T, lv: refine(T, points, lv, K, SCENES.image_hw, config, 0.0,
                                          maps).T_levels)(starts, batched)
  rot, trans = geo.pose_error(T_levels, jnp.asarray(sample.T_cam0_scan)[None, None])
  return np.rad2deg(np.asarray(rot)), np.asarray(trans)


def _moved(T, rot_deg, trans_m, seed):
  from scipy.spatial.transform import Rotation
  rng = np.random.default_rng(seed)
  axis, direction = rng.normal(size=3), rng.normal(size=3)
  delta = np.eye(4)
  delta[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.deg2rad(rot_deg)).as_matrix()
  delta[:3, 3] = direction / np.linalg.norm(direction) * trans_m
  return delta @ T


@pytest.mark.parametrize("fused_cpu", [True, False], ids=["fused", "xla"])
def test_oracle_fixed_point_is_the_truth_and_near_starts_return_to_it(fused_cpu):
  """Started at the truth every level stays within 0.1 deg / 1 cm of it (measured: 2e-5 deg,
  2e-6 m, float32 rounding), and from 2 deg / 10 cm off the finest level returns there.
  Normalising each cell before interpolating (the path before this test) moved it by up to
  0.27 deg / 3.7 cm on these scenes."""
  config = AlignConfig(fused_cpu=fused_cpu)
  for seed in SEEDS:
    sample, levels, maps = _oracle(seed)
    assert float(levels[0].point_weights.sum()) > 200, seed
    starts = np.stack([sample.T_cam0_scan, _moved(sample.T_cam0_scan, 2.0, 0.1, seed)])
    rot, trans = _errors(sample, levels, maps, starts, config)  # both starts in one batch
    assert rot[:, 0].max() <= 0.1 and trans[:, 0].max() <= 0.01, (seed, rot, trans)
    assert rot[-1, 1] <= 0.1 and trans[-1, 1] <= 0.01, (seed, rot, trans)


def test_normalising_cells_before_sampling_moves_the_fixed_point():
  """The old order (unit cells, interpolated, compared with unit point features) on the same
  oracle: the blend of unit cells is shorter than 1 between cell centres, so the truth is
  no longer a zero of the residuals."""
  sample, levels, maps = _oracle(SEEDS[2])
  unit = [l._replace(image_features=l2_normalize(l.image_features),
                     point_features=l2_normalize(l.point_features)) for l in levels]
  rot, _ = _errors(sample, unit, maps, sample.T_cam0_scan[None],
                   AlignConfig(normalize_features=False))
  assert rot[-1, 0] > 0.1, rot


def test_oracle_rejects_an_unknown_point_side():
  sample = synthetic.render_sample(SEEDS[0], SCENES)
  with pytest.raises(ValueError, match="point_side"):
    oracle.oracle_levels(sample.depth[0], np.zeros(sample.depth.shape[1:] + (3,)),
                         sample.points, sample.T_cam0_scan, sample.intrinsics[0], (8, 11),
                         level_pixel_maps((8, 11)), point_side="pixels")
