"""Lazy, dependable import of open3d (data side only; never inside jit).

open3d's wheels link `libusb-1.0.so.0`, which minimal Linux images lack. The `libusb-package`
wheel (a declared dependency) ships that library; it is loaded with RTLD_GLOBAL before open3d
so the dynamic linker resolves it without a system package or LD_LIBRARY_PATH.
"""

from __future__ import annotations

import ctypes
import functools
import types


@functools.cache
def import_open3d() -> types.ModuleType:
  """Returns the open3d module, preloading libusb from `libusb-package` when needed."""
  try:
    import libusb_package  # noqa: PLC0415
    path = libusb_package.get_library_path()
    if path is not None:
      ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
  except ImportError:
    pass  # fall back to a system libusb
  try:
    import open3d  # noqa: PLC0415
  except ImportError as e:
    raise ImportError(
        "open3d could not be imported (it is needed for point-cloud IO, normals and ray "
        f"casting): {e}. Install the package's dependencies (`pip install -e .`), or the "
        "system library libusb-1.0-0 if libusb-package is unavailable.") from e
  return open3d
