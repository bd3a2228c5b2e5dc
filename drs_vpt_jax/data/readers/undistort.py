"""Distorted camera images to pinhole ones (OpenCV), so that no reader hands over a fisheye or
radially distorted image as a pinhole one.

  - fisheye ("equidistant" in Kalibr / ROS, OPENCV_FISHEYE in COLMAP: k1..k4): cv2.fisheye, the
    new K from estimateNewCameraMatrixForUndistortRectify at `balance` (0: no black border);
  - radial-tangential ("plumb_bob" / "radtan" in ROS, OPENCV in COLMAP: k1 k2 p1 p2 [k3]):
    cv2.initUndistortRectifyMap, the new K from getOptimalNewCameraMatrix at alpha = `balance`;
  - "pinhole" / "none": the image as it is.
The output keeps the input's size.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from drs_vpt_jax.data.io import require

FISHEYE = ("equidistant", "opencv_fisheye", "fisheye", "kannala_brandt")
RADTAN = ("plumb_bob", "radtan", "opencv", "rational_polynomial")
PINHOLE = ("pinhole", "none", "")


@dataclasses.dataclass(frozen=True)
class Undistortion:
  """Pixel maps from a distorted camera to the pinhole camera `K` of the same size."""
  map_x: np.ndarray | None  # [H, W] float32 (None: pinhole input)
  map_y: np.ndarray | None
  K: np.ndarray  # [3, 3]

  def __call__(self, image: np.ndarray) -> np.ndarray:
    if self.map_x is None:
      return image
    cv2 = require("cv2", "undistort")
    return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT)


def undistortion(model: str, K: np.ndarray, D, hw: tuple[int, int], balance: float = 0.0
                 ) -> Undistortion:
  """The Undistortion of a camera model (module docstring) with K [3, 3], coefficients D."""
  kind, D = model.lower(), np.asarray(D, np.float64).reshape(-1)
  K, size = np.asarray(K, np.float64), (int(hw[1]), int(hw[0]))
  if kind in PINHOLE and np.any(D):
    raise ValueError(f"camera model {model!r} with non-zero distortion {D.tolist()}: the "
                     "images are distorted and their model is unknown")
  if kind in PINHOLE or (kind in RADTAN and not np.any(D)):
    return Undistortion(None, None, K)
  cv2 = require("cv2", "undistort")
  if kind in FISHEYE:
    if D.size != 4:
      raise ValueError(f"a {model} camera has 4 coefficients (k1..k4), got {D.size}")
    K_new = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, D, size, np.eye(3),
                                                                   balance=balance)
    maps = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K_new, size, cv2.CV_32FC1)
  elif kind in RADTAN:
    K_new = cv2.getOptimalNewCameraMatrix(K, D, size, balance)[0]
    maps = cv2.initUndistortRectifyMap(K, D, np.eye(3), K_new, size, cv2.CV_32FC1)
  else:
    raise ValueError(f"unknown camera model {model!r}: expected one of "
                     f"{FISHEYE + RADTAN + PINHOLE[:2]}")
  # Own copies: the new K is kept (memoised by the readers) and must not share a buffer with
  # OpenCV (one clean-clone run saw a memoised K turn non-finite after later OpenCV calls).
  K_new = np.array(K_new, np.float64, copy=True)
  if not np.all(np.isfinite(K_new)):
    raise ValueError(f"OpenCV gave a non-finite pinhole K for the {model} camera {K.tolist()}, "
                     f"{D.tolist()}")
  return Undistortion(np.array(maps[0], copy=True), np.array(maps[1], copy=True), K_new)
