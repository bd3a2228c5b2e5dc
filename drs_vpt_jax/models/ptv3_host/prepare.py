"""Raw scans -> every array the model needs for them (host side, NumPy).

grid size (adaptive unless given) -> Sonata structure -> input features and log(scene scale) of
the level-0 voxels (`build_scan`); then static per-stage caps (a bucket), padding and the
trunk's point tokens (`pad_scan`). `prepare_scan` does both for one cloud at its own bucket;
`prepare_batch` pads several clouds to one common bucket and stacks them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from drs_vpt_jax.models.ptv3_host import features, structure as st
from drs_vpt_jax.models.ptv3_host.grid_sample import adaptive_grid_size
from drs_vpt_jax.models.ptv3_host.tokens import point_tokens


@dataclasses.dataclass
class BuiltScan:
  cloud: st.CloudStructure
  feat: np.ndarray  # [M, 9] Sonata input features of the M level-0 voxels
  log_scale: float  # log(scene scale)
  grid_size: float


def check_points(points: np.ndarray, name: str = "scan") -> np.ndarray:
  """float64 [N, 3] or a ValueError naming `name` and what is wrong."""
  points = np.asarray(points)
  if points.ndim != 2 or points.shape[1] != 3:
    raise ValueError(f"{name}: expected points of shape [N, 3], got {points.shape}")
  bad = ~np.all(np.isfinite(points), axis=1)
  if bad.any():
    raise ValueError(f"{name}: {int(bad.sum())} of {len(points)} points are NaN or infinite")
  if len(points) < 2:
    raise ValueError(f"{name}: needs at least 2 points, got {len(points)}")
  return points.astype(np.float64)


def build_scan(points: np.ndarray, *, is_metric: bool = True, grid_size: float | None = None,
               normals: np.ndarray | None = None, seed: int = 0) -> BuiltScan:
  """Structure and features of raw points [N, 3] (scan frame). normals: per raw point, else
  estimated on the voxels."""
  points = check_points(points)
  if grid_size is None:
    grid_size = adaptive_grid_size(points, is_metric)
  cloud = st.build_structure(points, grid_size, st.order_permutations(seed), seed)
  voxels = points[cloud.sample.index]
  voxel_normals = (features.estimate_normals(voxels) if normals is None
                   else np.asarray(normals, np.float32)[cloud.sample.index])
  feat, log_scale = features.sonata_features(voxels, voxel_normals)
  return BuiltScan(cloud, feat, log_scale, float(grid_size))


def pad_scan(built: BuiltScan, caps: tuple[int, ...], num_tokens: int,
             token_order: str = "hilbert") -> dict[str, np.ndarray]:
  """Fixed-shape model inputs at per-stage caps.

  Keys: everything of `pad_structure` except raw_to_voxel (coord_0 [N_0, 3] are the voxel
  points the alignment projects), feat [N_0, 9], log_scale [], grid_size [], and the token
  tables of `point_tokens`.
  """
  padded = st.pad_structure(built.cloud, caps, raw_cap=len(built.cloud.sample.inverse))
  del padded["raw_to_voxel"]
  feat = np.zeros((caps[0], built.feat.shape[1]), np.float32)
  feat[:len(built.feat)] = built.feat
  return padded | point_tokens(built.cloud, num_tokens, caps[0], token_order) | {
      "feat": feat, "log_scale": np.asarray(built.log_scale, np.float32),
      "grid_size": np.asarray(built.grid_size, np.float32)}


def prepare_scan(points: np.ndarray, *, num_tokens: int, token_order: str = "hilbert",
                 buckets: tuple[int, ...] = st.BUCKETS, **build) -> dict[str, np.ndarray]:
  """One cloud at its own bucket; `build`: keyword arguments of `build_scan`."""
  built = build_scan(points, **build)
  return pad_scan(built, st.choose_bucket(built.cloud, buckets), num_tokens, token_order)


def common_caps(built: list[BuiltScan], buckets: tuple[int, ...] = st.BUCKETS
                ) -> tuple[int, ...]:
  """The smallest per-stage caps that hold every cloud (each stage: max over the clouds)."""
  return tuple(int(c) for c in np.max([st.choose_bucket(b.cloud, buckets) for b in built], 0))


def prepare_batch(points: list[np.ndarray], *, num_tokens: int, token_order: str = "hilbert",
                  buckets: tuple[int, ...] = st.BUCKETS, seeds: list[int] | None = None,
                  **build) -> dict[str, np.ndarray]:
  """Several clouds padded to their common caps and stacked [B, ...]."""
  seeds = list(range(len(points))) if seeds is None else seeds
  built = [build_scan(p, seed=s, **build) for p, s in zip(points, seeds)]
  caps = common_caps(built, buckets)
  return st.stack_padded([pad_scan(b, caps, num_tokens, token_order) for b in built])


# Stage sizes over raw points measured on the six shared KITTI sweeps at 50k points and the
# adaptive grid (at most .78 / .53 / .27 / .12 / .05), and on a KITTI sweep at 1.9 cm (.83 / .55
# / .28 / .12 of level 0); dense depth maps pool about 4x per stage. These bounds hold all of
# them; ScanBuilder thins the rare cloud that overflows.
LIDAR_STAGE_RATIOS = (1.0, 1.0, 0.5, 0.25, 0.125)


def worst_case_caps(max_points: int, num_stages: int = st.NUM_STAGES,
                    stage_ratios: tuple[float, ...] | None = None) -> tuple[int, ...]:
  """Caps that hold any cloud of at most max_points raw points at every stage (pooling never
  adds points): one static shape for a whole pipeline. stage_ratios bound stage s at
  ratio * max_points instead (e.g. LIDAR_STAGE_RATIOS: 3.5x fewer Sonata rows at 50k points)."""
  ratios = stage_ratios or (1.0,) * num_stages
  if len(ratios) != num_stages or not all(0 < r <= 1 for r in ratios):
    raise ValueError(f"stage_ratios: expected {num_stages} ratios in (0, 1], got {ratios}")
  return tuple(st.stage_cap(max(1, int(np.ceil(r * max_points)))) for r in ratios)


@dataclasses.dataclass(frozen=True)
class ScanBuilder:
  """The model's host-side scan preparation, split for data pipelines: `build` per sample (in
  a worker), `pad` per batch. Picklable; carries only settings.

  caps: fixed per-stage caps, so that every batch has one shape and the train step compiles
  once (`worst_case_caps(point_budget)` always fits); None pads each batch to its own common
  caps from the bucket ladder (fewer rows, but one program per distinct caps). A cloud that
  overflows fixed caps is thinned (every other point, repeatedly) until it fits.
  """
  num_tokens: int
  token_order: str = "hilbert"
  grid_size: float | None = None  # None: adaptive (5 mm - 10 cm, median-NN if not metric)
  buckets: tuple[int, ...] = st.BUCKETS
  caps: tuple[int, ...] | None = None

  def build(self, points: np.ndarray, *, is_metric: bool = True, seed: int = 0,
            sensor_origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
            normals: np.ndarray | None = None) -> BuiltScan:
    """normals [N, 3] if known (e.g. rendered), else estimated facing `sensor_origin`."""
    points = check_points(points)
    if normals is None:
      normals = features.estimate_normals(points, sensor_origin=sensor_origin)
    while True:
      built = build_scan(points, is_metric=is_metric, grid_size=self.grid_size,
                         normals=normals, seed=seed)
      sizes = [s.size for s in built.cloud.stages]
      if self.caps is None or all(n <= c for n, c in zip(sizes, self.caps)):
        return built
      points, normals = points[::2], normals[::2]

  def pad(self, built: list[BuiltScan]) -> dict[str, np.ndarray]:
    caps = self.caps or common_caps(built, self.buckets)
    return st.stack_padded([pad_scan(b, caps, self.num_tokens, self.token_order) for b in built])
