"""Reading the file formats the readers meet: scans, images, depth maps, small text tables.

Every reader fails with `BadSample` naming the dataset and the path (missing file, truncated
binary, unreadable image), never with a bare OSError or a silently wrong array.
"""

from __future__ import annotations

import importlib
import json
import os
import types

import numpy as np

from drs_vpt_jax.data.sample import BadSample


def require(module: str, dataset: str) -> types.ModuleType:
  """The module a reader's format needs, or ImportError naming the extra that installs it."""
  try:
    return importlib.import_module(module)
  except ImportError as e:
    raise ImportError(f"{dataset}: reading this dataset needs {module.split('.')[0]!r} "
                      f"(pip install -e '.[data]'): {e}") from e


def need(path: str, dataset: str) -> str:
  """`path` if it is a file, else BadSample naming the dataset and path."""
  if not os.path.isfile(path):
    raise BadSample(f"{dataset}: missing file {path}")
  return path


# float32 columns of the binary sweeps the readers meet, by the file's name.
BIN_LAYOUTS = {4: "x y z intensity (KITTI .bin)", 5: "x y z intensity ring (nuScenes .pcd.bin)"}
# A sweep's points come in scan order, each near the one before: read with the wrong column
# count, the rows mix coordinates with intensities and ring numbers and jump by metres. A
# column count whose rows step this many times less far than the assumed one's is the layout.
_SMOOTHER = 4.0


def bin_columns(path: str) -> int:
  """The float32 columns of a binary sweep by its name: 5 for nuScenes' `*.pcd.bin`, else 4."""
  return 5 if path.lower().endswith(".pcd.bin") else 4


def _median_step(raw: np.ndarray, columns: int, rows: int = 20_000) -> float:
  """Median distance between consecutive points when `raw` is read as `columns` columns."""
  xyz = raw[:rows * columns].reshape(-1, columns)[:, :3].astype(np.float64)
  step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
  step = step[np.isfinite(step)]
  return float(np.median(step)) if step.size else np.inf


def _check_layout(raw: np.ndarray, columns: int, path: str, dataset: str) -> None:
  """BadSample when `raw` read as `columns` columns gives implausible points, naming the
  assumed layout and the one the values look like."""
  assumed = f"{columns} float32 columns ({BIN_LAYOUTS.get(columns, 'x y z, then others')})"
  fix = "give the column count (register --scan-columns, scene.json \"scan_columns\")"
  xyz = raw.reshape(-1, columns)[:, :3]
  if not np.all(np.isfinite(xyz)):
    raise BadSample(f"{dataset}: {path} read as {assumed} has non-finite coordinates; "
                    f"another layout? {fix}")
  here = _median_step(raw, columns)
  for other in (3, 4, 5, 6):
    if other != columns and raw.size % other == 0 and _median_step(raw, other) * _SMOOTHER < here:
      raise BadSample(
          f"{dataset}: {path} was read as {assumed}, but its values look like {other} columns "
          f"({BIN_LAYOUTS.get(other, 'x y z, then others')}): consecutive points lie a median "
          f"{here:.2f} m apart as read, {_median_step(raw, other):.2f} m with {other}; {fix}")


def read_bin_scan(path: str, dataset: str, columns: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
  """A float32 binary sweep, x y z intensity then any other columns (None: by its name,
  `bin_columns`): (points [N, 3], intensity [N]). A layout the values contradict raises."""
  columns = columns or bin_columns(path)
  if columns < 4:
    raise BadSample(f"{dataset}: {path}: a binary sweep needs >= 4 columns (x y z intensity), "
                    f"got {columns}")
  raw = np.fromfile(need(path, dataset), np.float32)
  layout = BIN_LAYOUTS.get(columns, "x y z intensity, then others")
  if raw.size == 0 or raw.size % columns:
    raise BadSample(f"{dataset}: {path} holds {raw.size} float32 values, not a positive multiple "
                    f"of {columns} ({layout}): truncated, or another layout")
  _check_layout(raw, columns, path, dataset)
  raw = raw.reshape(-1, columns)
  return raw[:, :3].copy(), raw[:, 3].copy()


def read_scan(path: str, dataset: str = "scan", columns: int | None = None
              ) -> tuple[np.ndarray, np.ndarray | None]:
  """A scan file by extension: .bin (float32 columns: `columns`, or by name as in
  `read_bin_scan`), .npy ([N, >=3]), .ply / .pcd (open3d).
  Returns (points [N, 3] float32, intensity [N] or None)."""
  ext = os.path.splitext(path)[1].lower()
  if ext == ".bin":
    return read_bin_scan(path, dataset, columns)
  if ext == ".npy":
    try:
      arr = np.load(need(path, dataset), allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
      raise BadSample(f"{dataset}: {path} is not a NumPy array file ({e})") from None
    if arr.ndim != 2 or arr.shape[1] < 3:
      raise BadSample(f"{dataset}: {path} holds an array of shape {arr.shape}, expected [N, >=3]")
    return arr[:, :3].astype(np.float32), (arr[:, 3].astype(np.float32) if arr.shape[1] > 3 else None)
  if ext in (".ply", ".pcd"):
    from drs_vpt_jax.utils.o3d import import_open3d  # noqa: PLC0415
    declared = declared_points(need(path, dataset), dataset)
    points = np.asarray(import_open3d().io.read_point_cloud(path).points, np.float32)
    if len(points) == 0:
      raise BadSample(f"{dataset}: {path} holds no points (or is not a point cloud)")
    if len(points) != declared:
      raise BadSample(f"{dataset}: {path} declares {declared} points, {len(points)} were read "
                      "(truncated?)")
    return points, None
  raise BadSample(f"{dataset}: unsupported scan format {path!r} (expected .bin, .npy, .ply, .pcd)")


def _header(path: str, end: bytes) -> tuple[list[bytes], int] | None:
  """(header lines, header bytes) up to and including the line starting with `end`."""
  with open(path, "rb") as f:
    head = f.read(1 << 16)
  lines, size = [], 0
  for line in head.splitlines(keepends=True):
    lines.append(line.strip())
    size += len(line)
    if line.startswith(end):
      return lines, size
  return None


def declared_points(path: str, dataset: str) -> int:
  """The point count a .pcd / .ply header declares; BadSample for an incomplete header or a
  binary body shorter than it declares. open3d reads a truncated file, even one cut inside
  its header, without a word (measured: 31 points of garbage from a 120-byte PCD)."""
  ext = os.path.splitext(path)[1].lower()
  header = _header(path, b"DATA" if ext == ".pcd" else b"end_header")
  if header is None:
    raise BadSample(f"{dataset}: {path} has no complete {ext} header (truncated?)")
  lines, size = header
  field = lambda key: next((l.split()[1:] for l in lines if l.split()[:len(key.split())] ==
                            key.encode().split()), None)
  declared = field("POINTS") if ext == ".pcd" else (field("element vertex") or [None])[1:]
  if not declared:
    raise BadSample(f"{dataset}: {path}: its header declares no point count")
  declared = int(declared[0])
  record = None
  if ext == ".pcd" and field("DATA") == [b"binary"]:
    sizes = field("SIZE")
    if not sizes:
      raise BadSample(f"{dataset}: {path}: a binary PCD header needs a SIZE line")
    counts = field("COUNT") or [b"1"] * len(sizes)  # COUNT is optional (1 each)
    record = sum(int(a) * int(b) for a, b in zip(sizes, counts))
  elif ext == ".ply" and (field("format") or [b""])[0].startswith(b"binary"):
    record = _ply_vertex_bytes(lines)
  if record is not None and os.path.getsize(path) - size < declared * record:
    raise BadSample(f"{dataset}: {path} holds {os.path.getsize(path) - size} data bytes, "
                    f"its header declares {declared} points of {record} bytes (truncated)")
  ascii_body = (field("DATA") == [b"ascii"] if ext == ".pcd"
                else (field("format") or [b""])[0] == b"ascii")
  if ascii_body:  # open3d fills the missing rows of a short ASCII body with garbage (measured)
    with open(path, "rb") as f:
      f.seek(size)
      rows = sum(1 for line in f if line.strip())
    if rows < declared:
      raise BadSample(f"{dataset}: {path} holds {rows} data rows, its header declares "
                      f"{declared} points (truncated)")
  return declared


_PLY_BYTES = {b"char": 1, b"uchar": 1, b"int8": 1, b"uint8": 1, b"short": 2, b"ushort": 2,
              b"int16": 2, b"uint16": 2, b"int": 4, b"uint": 4, b"int32": 4, b"uint32": 4,
              b"float": 4, b"float32": 4, b"double": 8, b"float64": 8}


def _ply_vertex_bytes(lines: list[bytes]) -> int | None:
  """Bytes per vertex of a binary PLY header (None when a vertex property is a list)."""
  record, in_vertex = 0, False
  for line in lines:
    words = line.split()
    if words[:1] == [b"element"]:
      in_vertex = words[1:2] == [b"vertex"]
    elif in_vertex and words[:1] == [b"property"]:
      if words[1] == b"list":
        return None
      record += _PLY_BYTES[words[1]]
  return record


def read_image(path: str, dataset: str) -> np.ndarray:
  """uint8 [H, W, 3] RGB."""
  from PIL import Image, UnidentifiedImageError  # noqa: PLC0415
  try:
    with Image.open(need(path, dataset)) as im:
      return np.asarray(im.convert("RGB"))
  except (UnidentifiedImageError, OSError) as e:
    raise BadSample(f"{dataset}: cannot read image {path}: {e}") from e


def read_image_hw(path: str, dataset: str) -> tuple[int, int]:
  """(H, W) of an image from its header (no pixels decoded)."""
  from PIL import Image, UnidentifiedImageError  # noqa: PLC0415
  try:
    with Image.open(need(path, dataset)) as im:
      return im.height, im.width
  except (UnidentifiedImageError, OSError) as e:
    raise BadSample(f"{dataset}: cannot read image {path}: {e}") from e


def read_depth_png(path: str, dataset: str, scale: float = 1000.0,
                   invalid: tuple[int, ...] = (0, 65535)) -> np.ndarray:
  """uint16 depth PNG -> float32 metres [H, W], 0 where invalid."""
  from PIL import Image, UnidentifiedImageError  # noqa: PLC0415
  try:
    with Image.open(need(path, dataset)) as im:
      raw = np.asarray(im).astype(np.int64)
  except (UnidentifiedImageError, OSError) as e:
    raise BadSample(f"{dataset}: cannot read depth {path}: {e}") from e
  if raw.ndim != 2:
    raise BadSample(f"{dataset}: depth {path} has shape {raw.shape}, expected [H, W]")
  depth = raw.astype(np.float32) / scale
  depth[np.isin(raw, invalid)] = 0.0
  return depth


def read_depth_exr(path: str, dataset: str) -> np.ndarray:
  """A single-channel EXR depth map (WAI: z in metres, float16 or float32) -> float32 [H, W],
  through the OpenEXR library; negative (MapAnything's "ambiguous") and non-finite values -> 0."""
  openexr = require("OpenEXR", dataset)
  try:
    with openexr.File(need(path, dataset)) as f:
      channels = f.channels()
      if len(channels) != 1:
        raise ValueError(f"expected one channel, got {sorted(channels)}")
      depth = np.asarray(next(iter(channels.values())).pixels, np.float32)
  except (OSError, RuntimeError, ValueError) as e:
    raise BadSample(f"{dataset}: cannot read depth {path}: {e}") from e
  if depth.ndim != 2:
    raise BadSample(f"{dataset}: depth {path} has shape {depth.shape}, expected [H, W]")
  return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def read_matrix(path: str, dataset: str, shape: tuple[int, int] = (4, 4)) -> np.ndarray:
  """A whitespace-separated matrix (e.g. a 4x4 pose.txt) as float64; 'INF'/'nan' rows raise."""
  try:
    values = np.loadtxt(need(path, dataset), dtype=np.float64)
  except ValueError as e:
    raise BadSample(f"{dataset}: cannot parse {path}: {e}") from e
  if values.size != shape[0] * shape[1]:
    raise BadSample(f"{dataset}: {path} holds {values.size} numbers, expected {shape}")
  values = values.reshape(shape)
  if not np.all(np.isfinite(values)):
    raise BadSample(f"{dataset}: {path} holds non-finite values")
  return values


def read_json(path: str, dataset: str):
  """A JSON file's value; BadSample naming a missing or unparsable file."""
  try:
    with open(need(path, dataset)) as f:
      return json.load(f)
  except ValueError as e:
    raise BadSample(f"{dataset}: cannot parse {path}: {e}") from e


def read_key_values(path: str, dataset: str, text_keys: tuple[str, ...] = ()
                    ) -> dict[str, np.ndarray]:
  """'KEY: v1 v2 ...' lines (KITTI calib files) -> {KEY: float64 values}; `text_keys` (e.g. the
  raw release's calib_time) are skipped."""
  out = {}
  try:
    with open(need(path, dataset), encoding="utf-8") as f:
      lines = f.readlines()
  except UnicodeDecodeError:
    raise BadSample(f"{dataset}: {path} is not a text file of 'KEY: values' lines (a binary "
                    "file given as a calibration?)") from None
  for line in lines:
    if ":" not in line:
      continue
    key, values = line.split(":", 1)
    if key.strip() in text_keys:
      continue
    try:
      out[key.strip()] = np.array(values.split(), np.float64)
    except ValueError as e:
      raise BadSample(f"{dataset}: cannot parse {key.strip()!r} in {path}: {e}") from e
  return out
