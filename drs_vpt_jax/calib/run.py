"""The classical mode as its entry points run it (`register --mode classical`, `make demo`):
calibrate, self-check, and for `register` each frame's `registration.Result` (the pictures'
frame carrying the chamfer maps)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from drs_vpt_jax.calib.check import CheckConfig, Verdict, check
from drs_vpt_jax.calib.config import ClassicalConfig
from drs_vpt_jax.calib.image_edges import edge_strength, grayscale
from drs_vpt_jax.calib.solve import Calibration, Frame, calibrate
from drs_vpt_jax.registration import Result


def checked(frames: Sequence[Frame], rules: CheckConfig,
            config: ClassicalConfig = ClassicalConfig()) -> tuple[Calibration, Verdict]:
  """The frames calibrated jointly and the result judged by `rules`: the verdict's
  T_cam_scan is what an entry point reports (the start where it is rejected)."""
  c = calibrate(frames, config)
  return c, check(c, frames, rules)


def run(frames: Sequence[Frame], rules: CheckConfig) -> tuple[list[Result], int]:
  """`checked`, as `register` writes it: (each frame's Result, the frame whose pictures are
  drawn: the first one used; only it carries the feature maps)."""
  config = ClassicalConfig()
  c, v = checked(frames, rules, config)
  if not c.used.any():
    counts = ", ".join(str(len(e.points)) for e in c.edges)
    raise ValueError(f"--mode classical: {counts} scan depth-edge points in view under the "
                     f"initial guess, fewer than the {config.min_edge_points} it needs in at "
                     "least one frame (a scan with few depth discontinuities, or one that barely "
                     "overlaps the image)")
  verdict = {k: x for k, x in v._asdict().items() if k not in ("T_cam_scan", "weak")} | {
      "unconstrained": list(v.weak), "frames_used": c.used.tolist()}
  shown = int(np.argmax(c.used))
  results = [Result(f.image, f.K, e.points, f.T_init, v.T_cam_scan[k], c.T_stages[:, k],
                    v.status == "rejected", [], [], {}, verdict)
             for k, (f, e) in enumerate(zip(frames, c.edges))]
  f, e = frames[shown], c.edges[shown]
  h, w = f.image.shape[:2]
  maps = [m[:h * m.shape[0] // c.canvas[0], :w * m.shape[1] // c.canvas[1], :1]
          for m in e.image_features]  # the chamfer maps
  # An edge point's target value on the chamfer map is 0 (on an edge).
  targets = [np.zeros((len(e.points), 1), np.float32) for _ in maps]
  confidences = {f"chamfer map level {i}": m[..., 0] for i, m in enumerate(maps)} | {
      "edge map (full resolution)": edge_strength(grayscale(f.image), 1.0)}
  results[shown] = results[shown]._replace(image_features=maps, point_features=targets,
                                           confidences=confidences)
  return results, shown
