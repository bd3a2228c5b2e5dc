"""Procedural synthetic scenes: the embedded default that lets training run anywhere.

A scene is a set of boxes and cylinders (open3d meshes) in a z-up world, fully determined by an
integer seed:
  - "room": floor, ceiling and four walls (a box seen from inside), furniture boxes, cylinders;
  - "street": a ground plane, building blocks along both sides, poles, cars as boxes.
The scan (`scan`: by default a map cloud in rooms, a LiDAR sweep in streets) is either
  - a map cloud back-projected from the depth of `map_views` viewpoints near camera 0 looking
    all around, or
  - a spinning-LiDAR sweep (360 degrees, `lidar_beams` beams from -25 to +3 degrees),
given in the frame of a sensor rigidly mounted on camera 0 as on a real rig (RIGS): a KITTI- or
nuScenes-like LiDAR (x forward or right, z up, behind and above the camera) or an RGB-D depth
camera beside the colour one, each mount jittered by up to 2 degrees and 3 cm per scene.
Images are ray cast with open3d's RaycastingScene: each object has a colour and a checker
texture in world coordinates, shaded Lambertian under one directional light (plus ambient), so
the geometry is visible in the image; depth is the z-depth of the same rays. View 0 looks at the
scene; views 1.. are moved by up to `baseline` metres and 25 degrees of yaw and are kept only if
they overlap view 0 by 25 % (covisibility.overlap), trying again otherwise.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from drs_vpt_jax.data import covisibility
from drs_vpt_jax.data.depth_maps import back_project
from drs_vpt_jax.data.raycast import camera_rays
from drs_vpt_jax.data.sample import Sample, make_sample, relative_to_view0
from drs_vpt_jax.utils.o3d import import_open3d

DATASET = "synthetic"
HELD_OUT_START = 1_000_000  # seeds >= this are the held-out split
# Bumped whenever a seed's scene changes (the scene cache keys its entries by it too).
GENERATOR_VERSION = 2  # 2: camera 0 drawn again while it sees under MIN_IN_VIEW of the scan

# T_cam_sensor of each rig (camera: OpenCV, x right, y down, z forward): (R rows, t in metres),
# rounded from the datasets' calibrations.
RIGS = {
    # KITTI's Velodyne (x forward, y left, z up), 0.27 m behind and 0.08 m above camera 2.
    "kitti": (((0, -1, 0), (0, 0, -1), (1, 0, 0)), (0.0, -0.08, -0.27)),
    # nuScenes' LIDAR_TOP (x right, y forward, z up), 0.76 m behind, 0.33 m above CAM_FRONT.
    "nuscenes": (((1, 0, 0), (0, 0, -1), (0, 1, 0)), (0.0, -0.33, -0.76)),
    # A Kinect-style RGB-D sensor: the depth camera 2.5 cm beside the colour camera.
    "rgbd": (((1, 0, 0), (0, 1, 0), (0, 0, 1)), (0.025, 0.0, 0.0)),
}


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
  kind: str = "mixed"  # "room", "street", or "mixed" (by seed parity)
  num_views: int = 2
  image_hw: tuple[int, int] = (224, 294)
  fov_deg: float = 70.0  # horizontal
  baseline: float = 0.6  # metres between view 0 and the others, at most
  scan: str = "auto"  # "lidar", "map", or "auto" (LiDAR in streets, a map cloud in rooms)
  lidar_beams: int = 32
  lidar_steps: int = 1024  # azimuth steps per revolution
  map_views: int = 4
  map_hw: tuple[int, int] = (90, 120)
  # The scan's sensor mount (a key of RIGS), or "auto": LiDAR sweeps alternate between the
  # KITTI and nuScenes mounts by seed, map clouds are in the RGB-D depth camera's frame.
  rig: str = "auto"

  def __post_init__(self):
    if self.rig != "auto" and self.rig not in RIGS:
      raise ValueError(f"rig must be 'auto' or one of {sorted(RIGS)}, got {self.rig!r}")


@dataclasses.dataclass
class Primitive:
  kind: str  # "box" or "cylinder"
  centre: np.ndarray  # [3]
  size: np.ndarray  # [3] box extents, or (radius, radius, height)
  yaw: float
  colour: np.ndarray  # [3] in [0, 1]
  texture: float  # checker cells per metre


def _box(rng, centre, size, yaw=0.0, textures=(0.0, 1.0, 2.0, 4.0)) -> Primitive:
  return Primitive("box", np.asarray(centre, float), np.asarray(size, float), yaw,
                   rng.uniform(0.2, 0.95, 3), float(rng.choice(textures)))


def _cylinder(rng, centre, radius, height) -> Primitive:
  return Primitive("cylinder", np.asarray(centre, float), np.array([radius, radius, height]), 0.0,
                   rng.uniform(0.2, 0.95, 3), float(rng.choice([0.0, 2.0, 4.0])))


def room(rng: np.random.Generator) -> list[Primitive]:
  w, d, h = rng.uniform(4, 8), rng.uniform(4, 8), rng.uniform(2.5, 3.2)
  t, tex = 0.1, (1.0, 2.0, 3.0)  # walls, floor and ceiling are always textured
  shell = [((0, 0, -t / 2), (w, d, t)), ((0, 0, h + t / 2), (w, d, t)),
           ((w / 2 + t / 2, 0, h / 2), (t, d, h)), ((-w / 2 - t / 2, 0, h / 2), (t, d, h)),
           ((0, d / 2 + t / 2, h / 2), (w, t, h)), ((0, -d / 2 - t / 2, h / 2), (w, t, h))]
  prims = [_box(rng, c, size, textures=tex) for c, size in shell]
  for _ in range(rng.integers(3, 7)):
    size = rng.uniform([0.4, 0.4, 0.4], [1.6, 1.2, 1.5])
    xy = rng.uniform([-w / 2 + 0.8, -d / 2 + 0.8], [w / 2 - 0.8, d / 2 - 0.8])
    prims.append(_box(rng, (*xy, size[2] / 2), size, rng.uniform(-np.pi, np.pi)))
  for _ in range(rng.integers(1, 4)):
    r, ch = rng.uniform(0.1, 0.35), rng.uniform(0.5, h)
    xy = rng.uniform([-w / 2 + 0.5, -d / 2 + 0.5], [w / 2 - 0.5, d / 2 - 0.5])
    prims.append(_cylinder(rng, (*xy, ch / 2), r, ch))
  return prims


def street(rng: np.random.Generator) -> list[Primitive]:
  length, half = 80.0, rng.uniform(6, 10)
  prims = [_box(rng, (0, 0, -0.05), (length, 4 * half, 0.1))]
  for side in (-1, 1):
    x = -length / 2
    while x < length / 2:
      bw = rng.uniform(6, 15)
      depth, height = rng.uniform(6, 12), rng.uniform(5, 20)
      prims.append(_box(rng, (x + bw / 2, side * (half + depth / 2), height / 2),
                        (bw - 0.5, depth, height)))
      x += bw
    for px in rng.uniform(-length / 2, length / 2, rng.integers(3, 7)):
      prims.append(_cylinder(rng, (px, side * (half - 0.5), 2.5), 0.12, 5.0))
  for _ in range(rng.integers(2, 6)):
    car = rng.uniform([3.8, 1.6, 1.3], [4.8, 1.9, 1.7])
    prims.append(_box(rng, (rng.uniform(-30, 30), rng.uniform(-half + 1.5, half - 1.5), car[2] / 2),
                      car, rng.choice([0.0, np.pi])))
  return prims


def _mesh(p: Primitive):
  o3d = import_open3d()
  if p.kind == "box":
    mesh = o3d.geometry.TriangleMesh.create_box(*p.size)
    mesh.translate(-p.size / 2)
  else:
    mesh = o3d.geometry.TriangleMesh.create_cylinder(p.size[0], p.size[2], 24)
  c, s = np.cos(p.yaw), np.sin(p.yaw)
  mesh.rotate(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), center=(0, 0, 0))
  mesh.translate(p.centre)
  return o3d.t.geometry.TriangleMesh.from_legacy(mesh)


def inside(point: np.ndarray, p: Primitive, margin: float = 0.3) -> bool:
  """Whether `point` is within `margin` of the primitive's solid."""
  local = point - p.centre
  c, s = np.cos(-p.yaw), np.sin(-p.yaw)
  local = np.array([c * local[0] - s * local[1], s * local[0] + c * local[1], local[2]])
  if p.kind == "box":
    return bool(np.all(np.abs(local) < p.size / 2 + margin))
  return bool(np.hypot(local[0], local[1]) < p.size[0] + margin and abs(local[2]) < p.size[2] / 2 + margin)


def free_position(rng: np.random.Generator, prims: list[Primitive], low, high) -> np.ndarray:
  """A uniform position in the box [low, high] outside every object but the room's shell."""
  for _ in range(100):
    pos = rng.uniform(low, high)
    if not any(inside(pos, p) for p in prims[6:]):
      return pos
  return pos


def look_at(position: np.ndarray, yaw: float, pitch: float = 0.0) -> np.ndarray:
  """T_world_cam [4, 4] of an OpenCV camera at `position` (z-up world) facing yaw/pitch."""
  f = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
  right = np.cross(f, [0.0, 0.0, 1.0])
  right /= np.linalg.norm(right)
  T = np.eye(4)
  T[:3, :3] = np.stack([right, np.cross(f, right), f], 1)
  T[:3, 3] = position
  return T


class Renderer:
  """One scene's ray caster."""

  def __init__(self, prims: list[Primitive], light: np.ndarray, falloff: float):
    o3d = import_open3d()
    self.o3d, self.prims, self.light, self.falloff = o3d, prims, light, falloff
    self.scene = o3d.t.geometry.RaycastingScene()
    for p in prims:
      self.scene.add_triangles(_mesh(p))

  def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
    """t_hit, geometry_ids and normals (world frame, flipped to face the ray's origin)."""
    rays = np.concatenate([origins, directions], -1).astype(np.float32)
    out = self.scene.cast_rays(self.o3d.core.Tensor(rays))
    hit = {k: out[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_normals")}
    n = hit.pop("primitive_normals")
    hit["normals"] = np.where(np.sum(n * directions, -1, keepdims=True) > 0, -n, n)
    return hit

  def view(self, T_world_cam: np.ndarray, K: np.ndarray, hw: tuple[int, int], shade: bool = True
           ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """(uint8 image [H, W, 3] or None if not shade, z-depth [H, W] (0 where nothing is hit),
    world normals [H, W, 3])."""
    origin, d_world = camera_rays(T_world_cam, K, hw)  # camera z = 1: t_hit is the z-depth
    v = np.mgrid[:hw[0], :hw[1]][0].astype(np.float32)
    hit = self.cast(np.broadcast_to(origin, d_world.shape), d_world)
    depth = np.where(np.isfinite(hit["t_hit"]), hit["t_hit"], np.float32(0.0))
    points = origin + d_world * depth[..., None]
    image = self._shade(hit, points, depth > 0, v) if shade else None
    return image, depth.astype(np.float32), hit["normals"]

  def _shade(self, hit, points, valid, rows) -> np.ndarray:
    ids = np.where(valid, hit["geometry_ids"], 0).astype(np.int64)
    colour = np.stack([p.colour for p in self.prims]).astype(np.float32)[ids]
    freq = np.array([p.texture for p in self.prims], np.float32)[ids]
    cells = np.floor(points * freq[..., None]).astype(np.int64).sum(-1) % 2
    texture = np.where(freq > 0, 0.65 + 0.35 * cells, 1.0)
    to_light = self.light.astype(np.float32) - points
    dist = np.linalg.norm(to_light, axis=-1, keepdims=True)
    lambert = np.abs(np.sum(hit["normals"] * to_light / np.maximum(dist, 1e-6), -1))
    lambert = lambert / (1.0 + (dist[..., 0] / self.falloff)**2)
    rgb = colour * texture[..., None] * (0.25 + 0.75 * lambert)[..., None]
    r = rows / max(rows.max(), 1.0)
    sky = np.stack([0.55 + 0.3 * r, 0.7 + 0.2 * r, np.full(rows.shape, 0.95, np.float32)], -1)
    return (np.clip(np.where(valid[..., None], rgb, sky), 0, 1) * 255).astype(np.uint8)

  def lidar(self, T_world_lidar: np.ndarray, beams: int, steps: int
            ) -> tuple[np.ndarray, np.ndarray]:
    """Hits of a spinning LiDAR and their normals, in its own frame: ([N, 3], [N, 3])."""
    elev = np.deg2rad(np.linspace(-25.0, 3.0, beams))[:, None]
    azim = np.linspace(-np.pi, np.pi, steps, endpoint=False)[None]
    d = np.stack(np.broadcast_arrays(np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim),
                                     np.sin(elev)), -1).reshape(-1, 3)
    hit = self.cast(np.broadcast_to(T_world_lidar[:3, 3], d.shape), d @ T_world_lidar[:3, :3].T)
    t = hit["t_hit"]
    keep = np.isfinite(t) & (t < 120.0)
    normals = hit["normals"][keep] @ T_world_lidar[:3, :3]  # world -> LiDAR frame
    return (d[keep] * t[keep, None]).astype(np.float32), normals.astype(np.float32)


def _intrinsics(hw: tuple[int, int], fov_deg: float) -> np.ndarray:
  h, w = hw
  f = (w / 2) / np.tan(np.deg2rad(fov_deg) / 2)
  return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])


def _camera_0(kind: str, prims: list[Primitive], rng: np.random.Generator) -> np.ndarray:
  if kind == "room":  # look at one of the objects, from somewhere in the middle of the room
    w, d = prims[0].size[:2]
    pos = free_position(rng, prims, (-w / 4, -d / 4, 1.2), (w / 4, d / 4, 1.8))
    target = prims[int(rng.integers(6, len(prims)))].centre
    yaw = np.arctan2(target[1] - pos[1], target[0] - pos[0]) + rng.uniform(-0.3, 0.3)
    return look_at(pos, yaw, rng.uniform(-0.35, -0.05))
  pos = np.array([rng.uniform(-15, 15), rng.uniform(-2, 2), 1.6])
  return look_at(pos, rng.choice([0.0, np.pi]) + rng.uniform(-0.5, 0.5), rng.uniform(-0.1, 0.05))


def _scene(seed: int, config: SyntheticConfig):
  """(kind, primitives, renderer, T_world_cam0, rng) of one seed, the rng where the views'
  draws begin."""
  rng = np.random.default_rng(seed)
  kind = config.kind if config.kind != "mixed" else ("room", "street")[seed % 2]
  prims = room(rng) if kind == "room" else street(rng)
  if kind == "room":  # a lamp under the ceiling, light falling off over a few metres
    w, d, h = prims[0].size[0], prims[0].size[1], prims[1].centre[2]
    r = Renderer(prims, np.array([rng.uniform(-w / 3, w / 3), rng.uniform(-d / 3, d / 3), h - 0.3]),
                 falloff=4.0)
  else:  # the sun
    r = Renderer(prims, 1e4 * np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 1.0]), np.inf)
  return kind, prims, r, _camera_0(kind, prims, rng), rng


def view0_geometry(seed: int, config: SyntheticConfig = SyntheticConfig()
                   ) -> tuple[np.ndarray, np.ndarray]:
  """View 0's z-depth [H, W] (0: nothing hit) and camera-frame normals [H, W, 3] of a seed,
  as `render_sample` renders them (the oracle features of align/oracle.py)."""
  _, _, r, T0, _ = _scene(seed, config)
  _, depth, normals = r.view(T0, _intrinsics(config.image_hw, config.fov_deg), config.image_hw,
                             shade=False)
  return depth, (normals @ T0[:3, :3]).astype(np.float32)


def render_sample(seed: int, config: SyntheticConfig = SyntheticConfig()) -> Sample:
  """The sample of one seed (deterministic). A camera 0 that sees less than MIN_IN_VIEW of
  the scan is drawn again (at most MAX_CAMERAS times; the scene's other draws follow it), so
  that no sample hands out a scan its camera hardly sees."""
  kind, prims, r, T0, rng = _scene(seed, config)
  for _ in range(MAX_CAMERAS):
    sample = _render(seed, config, kind, prims, r, T0, rng)
    if in_view_share(sample) >= MIN_IN_VIEW:
      break
    T0 = _camera_0(kind, prims, rng)
  return sample


MIN_IN_VIEW = 0.02  # share of the scan's points in camera 0's image at the truth
MAX_CAMERAS = 10


def in_view_share(sample: Sample) -> float:
  """The share of the scan's points that view 0 sees (in front, inside the image)."""
  T, K = sample.T_cam0_scan.astype(np.float64), sample.intrinsics[0].astype(np.float64)
  p = sample.points @ T[:3, :3].T + T[:3, 3]
  z = np.maximum(p[:, 2], 1e-6)
  u, v = p[:, 0] / z * K[0, 0] + K[0, 2], p[:, 1] / z * K[1, 1] + K[1, 2]
  h, w = sample.image_hw
  return float(np.mean((p[:, 2] > 1e-3) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5)
                       & (v <= h - 0.5)))


def _render(seed: int, config: SyntheticConfig, kind: str, prims, r: Renderer, T0: np.ndarray,
            rng: np.random.Generator) -> Sample:
  K = _intrinsics(config.image_hw, config.fov_deg)
  views = [r.view(T0, K, config.image_hw)]
  poses = [T0]
  for _ in range(config.num_views - 1):
    T, view = _covisible_view(r, kind, prims, T0, views[0][1], K, config, rng)
    views.append(view)
    poses.append(T)
  scan = config.scan if config.scan != "auto" else ("lidar" if kind == "street" else "map")
  T_world_scan = T0 @ mount(_rig(config.rig, scan, seed), rng)
  if scan == "lidar":
    points, normals = r.lidar(T_world_scan, config.lidar_beams, config.lidar_steps)
  else:
    world, world_normals = _map_cloud(r, prims, T0, rng, config)
    inv = np.linalg.inv(T_world_scan)
    points = (world @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)
    normals = (world_normals @ inv[:3, :3].T).astype(np.float32)
  return make_sample(
      images=np.stack([v[0] for v in views]), intrinsics=np.broadcast_to(K, (config.num_views, 3, 3)),
      T_cam0_cami=relative_to_view0(np.stack(poses)), points=points,
      T_cam0_scan=np.linalg.inv(T0) @ T_world_scan, is_metric=True, dataset=DATASET,
      scene=f"{kind}-{seed}", frames=tuple(str(i) for i in range(config.num_views)),
      scan_id=f"{kind}-{seed}", depth=np.stack([v[1] for v in views]), normals=normals)


def _covisible_view(r: Renderer, kind: str, prims, T0, depth0, K, config, rng, attempts=10):
  """A view near view 0 overlapping it by at least 25 % (else the best of `attempts`)."""
  best = None
  for _ in range(attempts):
    step = rng.uniform(-1, 1, 3) * np.array([1.0, 1.0, 0.2])
    pos = T0[:3, 3] + config.baseline * step / max(1.0, np.linalg.norm(step))
    if kind == "room" and any(inside(pos, p) for p in prims[6:]):
      continue
    yaw = np.arctan2(T0[1, 2], T0[0, 2]) + rng.uniform(-0.45, 0.45)
    T = look_at(pos, yaw, np.arcsin(np.clip(T0[2, 2], -1, 1)))
    view = r.view(T, K, config.image_hw)
    score = covisibility.overlap(view[1], K, T, depth0, K, T0)
    if best is None or score > best[0]:
      best = (score, T, view)
    if score >= covisibility.THRESHOLD:
      break
  if best is None:  # every position was inside furniture: repeat view 0
    return T0, r.view(T0, K, config.image_hw)
  return best[1], best[2]


def _rig(rig: str, scan: str, seed: int) -> str:
  if rig != "auto":
    return rig
  return ("kitti", "nuscenes")[(seed // 2) % 2] if scan == "lidar" else "rgbd"


def mount(rig: str, rng: np.random.Generator, max_deg: float = 2.0, max_m: float = 0.03
          ) -> np.ndarray:
  """T_cam_sensor [4, 4] of `rig` (RIGS), rotated about a random axis by up to max_deg and
  moved by up to max_m on each axis: no two scenes share an exact extrinsic."""
  from scipy.spatial.transform import Rotation  # noqa: PLC0415
  R, t = (np.asarray(x, np.float64) for x in RIGS[rig])
  axis = rng.normal(size=3)
  jitter = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(0, max_deg)))
  T = np.eye(4)
  T[:3, :3], T[:3, 3] = jitter.as_matrix() @ R, t + rng.uniform(-max_m, max_m, 3)
  return T


def _map_cloud(r: Renderer, prims, T0, rng, config) -> tuple[np.ndarray, np.ndarray]:
  """Back-projected depth of `map_views` viewpoints within 1.5 m of camera 0 looking all
  around: world points [N, 3] and normals [N, 3]."""
  K = _intrinsics(config.map_hw, 90.0)
  clouds, normals = [], []
  low, high = T0[:3, 3] - [1.5, 1.5, 0.2], T0[:3, 3] + [1.5, 1.5, 0.2]
  for yaw in np.linspace(-np.pi, np.pi, config.map_views, endpoint=False) + rng.uniform(0, 1):
    T = look_at(free_position(rng, prims, low, high), yaw, -0.2)
    _, depth, n = r.view(T, K, config.map_hw, shade=False)
    clouds.append(back_project(depth, K, T))
    normals.append(n[depth > 0])  # row-major, as back_project
  return np.concatenate(clouds), np.concatenate(normals)


class SyntheticScenes:
  """Random-access source: sample i is the scene of seed `first_seed + i`."""

  def __init__(self, config: SyntheticConfig = SyntheticConfig(), split: str = "train",
               size: int = 100_000):
    if split not in ("train", "heldout"):
      raise ValueError(f"split must be 'train' or 'heldout', got {split!r}")
    self.config, self.size = config, size
    self.first_seed = 0 if split == "train" else HELD_OUT_START
    if split == "train" and size > HELD_OUT_START:
      raise ValueError(f"the train split has at most {HELD_OUT_START} seeds")

  def __len__(self) -> int:
    return self.size

  def __getitem__(self, i: int) -> Sample:
    return render_sample(self.first_seed + int(i), self.config)
