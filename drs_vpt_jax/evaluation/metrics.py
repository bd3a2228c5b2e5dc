"""Pose-error metrics, summaries and per-scene tables of the evaluation harness (NumPy, float64).

Poses are T_cam_scan [N, 4, 4] (scan points -> camera), estimated and ground truth. Per pair:

  trans_m            RTE of CorrI2P / VP2P / CoFiI2P / DeepI2P: |t(inv(T_est) T_gt)| in metres.
                     This is |t_est - t_gt|: the error of the scan origin seen from the camera.
                     The KITTI and nuScenes tables use it.
  center_m           Camera-centre distance |c_est - c_gt| in the scan frame, c = -R^T t (metres).
                     DSAC* / ACE compute this for relocalization (their poses are camera-to-world),
                     so the 7-Scenes and 12-Scenes tables use it.
  rot_deg            Geodesic angle of R_est^T R_gt in degrees, from atan2 (exact near 0 and
                     180). It is also DSAC*/ACE's |Rodrigues(R_est R_gt^T)| and TrafficLoc's
                     angle. It works on matrices, so it has no q / -q ambiguity.
  rot_euler_sum_deg  The RRE of CorrI2P / VP2P / CoFiI2P / DeepI2P: |a| + |b| + |c| of
                     scipy's Rotation.as_euler('xzy', degrees=True) of R_diff = R(inv(T_est) T_gt).
                     Lowercase means extrinsic: R_diff = Ry(c) Rz(b) Rx(a), b in [-90, 90].
                     At gimbal lock c is set to 0, as scipy does. This angle is never below
                     rot_deg, and it equals rot_deg for a rotation about one axis.

Failures: the solver reports them (`failed`), and a non-finite estimate is also a failure. A failure
gets an infinite error. It then counts as a miss in every accuracy or recall, and it counts in the
pair total N. In the mean, median and std over all pairs, a failure instead contributes its
*fallback* error: the error of T_init. By default T_init is the identity, which means the scan is
left where it was given. Under the wide-baseline protocol this is the initial misalignment (up to
14 m and 180 deg). Under relocalization it puts the camera at the map origin. Summaries also give
the mean, median and std over the successful pairs only (CoFiI2P / TrafficLoc report these), with
the failures excluded.
Medians are np.median. For an even N this averages the two middle values. DSAC* takes the upper
one (sorted[n // 2]).
Accuracy and recall are the fraction of all N pairs with t < t_max and r < r_max (strict, as the
baselines). They are computed for both rotation metrics.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

METRICS = ("trans_m", "center_m", "rot_deg", "rot_euler_sum_deg")
ROTATIONS = ("rot_deg", "rot_euler_sum_deg")
TRANSLATIONS = ("trans_m", "center_m")
STATS = ("mean", "median", "std", "mean_success", "median_success", "std_success")
_RIGID_ATOL = 1e-3


def _check_poses(T: np.ndarray, name: str, n: int | None = None) -> np.ndarray:
  T = np.asarray(T, np.float64)
  if T.ndim != 3 or T.shape[1:] != (4, 4):
    raise ValueError(f"{name} must be [N, 4, 4], got shape {T.shape}")
  if n is not None and len(T) != n:
    raise ValueError(f"{name} has {len(T)} poses, expected {n}")
  return T


def _rigid(T: np.ndarray) -> np.ndarray:
  """[N] bool: finite, orthonormal R with det +1 and bottom row (0, 0, 0, 1)."""
  finite = np.all(np.isfinite(T), axis=(1, 2))
  T = np.where(finite[:, None, None], T, np.eye(4))
  R = T[:, :3, :3]
  ortho = np.all(np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)) < _RIGID_ATOL, axis=(1, 2))
  bottom = np.all(np.abs(T[:, 3] - [0.0, 0.0, 0.0, 1.0]) < _RIGID_ATOL, axis=1)
  return finite & ortho & bottom & (np.linalg.det(R) > 0)


def _inverse(T: np.ndarray) -> np.ndarray:
  Rt = np.swapaxes(T[:, :3, :3], 1, 2)
  out = np.tile(np.eye(4), (len(T), 1, 1))
  out[:, :3, :3] = Rt
  out[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
  return out


def geodesic_deg(R: np.ndarray) -> np.ndarray:
  """Rotation angle in degrees of R [..., 3, 3], in [0, 180]."""
  vee = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], -1)
  cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
  return np.degrees(np.arctan2(0.5 * np.linalg.norm(vee, axis=-1), cos))


def euler_xzy_deg(R: np.ndarray, gimbal_eps: float = 1e-9) -> np.ndarray:
  """[..., 3] angles (a, b, c) in degrees with R = Ry(c) Rz(b) Rx(a). This is scipy's
  as_euler('xzy', degrees=True), extrinsic. b is in [-90, 90]; at gimbal lock c = 0."""
  R = np.asarray(R, np.float64)
  cos_b = np.hypot(R[..., 0, 0], R[..., 2, 0])
  b = np.arctan2(R[..., 1, 0], cos_b)
  lock = cos_b < gimbal_eps
  a = np.where(lock, np.arctan2(R[..., 2, 1], R[..., 2, 2]),
               np.arctan2(-R[..., 1, 2], R[..., 1, 1]))
  c = np.where(lock, 0.0, np.arctan2(-R[..., 2, 0], R[..., 0, 0]))
  return np.degrees(np.stack([a, b, c], -1))


def _errors(T_est: np.ndarray, T_gt: np.ndarray) -> dict[str, np.ndarray]:
  D = _inverse(T_est) @ T_gt  # P_diff of the baselines
  centre = lambda T: _inverse(T)[:, :3, 3]
  return {"trans_m": np.linalg.norm(D[:, :3, 3], axis=-1),
          "center_m": np.linalg.norm(centre(T_est) - centre(T_gt), axis=-1),
          "rot_deg": geodesic_deg(D[:, :3, :3]),
          "rot_euler_sum_deg": np.abs(euler_xzy_deg(D[:, :3, :3])).sum(-1)}


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray, failed: np.ndarray | None = None,
                T_init: np.ndarray | None = None) -> dict[str, np.ndarray]:
  """Per-pair errors of estimated vs ground-truth T_cam_scan [N, 4, 4].

  failed: [N] bool, the solver's own failure flags. A non-finite T_est also counts as a failure.
  T_init: [N, 4, 4], the pose scored in place of a failure (default, and where T_init is not
  finite: the identity).
  Returns [N] float64 arrays: trans_m, center_m, rot_deg and rot_euler_sum_deg (inf where
  failed); failed [N] bool; and fallback_<metric>, the errors of T_init.
  A finite T_est that is not rigid raises ValueError, because that is a bug, not a failure.
  """
  T_gt = _check_poses(T_gt, "T_gt")
  n = len(T_gt)
  T_est = _check_poses(T_est, "T_est", n)
  if not np.all(_rigid(T_gt)):
    raise ValueError(f"T_gt: {int(np.sum(~_rigid(T_gt)))} poses are not finite rigid transforms")
  finite = np.all(np.isfinite(T_est), axis=(1, 2))
  if not np.all(_rigid(T_est) | ~finite):
    raise ValueError("T_est: finite poses must be rigid (orthonormal R, det +1, last row 0 0 0 1)")
  bad = ~finite if failed is None else ~finite | _check_failed(failed, n)
  T_init = np.tile(np.eye(4), (n, 1, 1)) if T_init is None else _check_poses(T_init, "T_init", n)
  init_finite = np.all(np.isfinite(T_init), axis=(1, 2))
  if not np.all(_rigid(T_init) | ~init_finite):
    raise ValueError("T_init: finite poses must be rigid transforms")
  T_init = np.where(init_finite[:, None, None], T_init, np.eye(4))
  out = _errors(np.where(bad[:, None, None], np.eye(4), T_est), T_gt)
  out = {k: np.where(bad, np.inf, v) for k, v in out.items()}
  out["failed"] = bad
  out.update({f"fallback_{k}": v for k, v in _errors(T_init, T_gt).items()})
  return out


def _check_failed(failed: np.ndarray, n: int) -> np.ndarray:
  failed = np.asarray(failed)
  if failed.shape != (n,) or failed.dtype != bool:
    raise ValueError(f"failed must be a bool [{n}] array, got {failed.dtype} {failed.shape}")
  return failed


def pool_errors(errors: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
  """Concatenate pose_errors dicts, e.g. the rooms of a building or all KITTI splits."""
  if not errors:
    raise ValueError("errors: nothing to pool")
  keys = set(errors[0])
  if any(set(e) != keys for e in errors):
    raise ValueError("errors: the dicts to pool have different keys")
  return {k: np.concatenate([np.asarray(e[k]) for e in errors]) for k in errors[0]}


def threshold_key(t_max: float, r_max: float) -> str:
  """The recall key of a threshold pair, e.g. '2m_5deg' or '0.05m_5deg'."""
  return f"{t_max:g}m_{r_max:g}deg"


def _stats(all_pairs: np.ndarray, success: np.ndarray) -> dict[str, float]:
  nan = float("nan")
  ok = lambda f: float(f(success)) if len(success) else nan
  std = float(np.std(all_pairs)) if np.all(np.isfinite(all_pairs)) else float("inf")
  return {"mean": float(np.mean(all_pairs)), "median": float(np.median(all_pairs)),
          "std": std, "mean_success": ok(np.mean),
          "median_success": ok(np.median), "std_success": ok(np.std)}


def summarize(errors: Mapping[str, np.ndarray], failed: np.ndarray | None,
              thresholds: Sequence[Sequence[float]] = ((2.0, 5.0), (5.0, 10.0)),
              translation: str = "trans_m") -> dict:
  """Statistics of one set of pairs.

  errors: from pose_errors (or pool_errors). failed: [N] bool, combined (OR) with errors["failed"]
  and with non-finite errors. thresholds: (t_max [m], r_max [deg]) pairs, e.g. (2, 5) and
  (5, 10) outdoors, or (0.05, 5) indoors. translation: the metric they apply to (trans_m or
  center_m).
  Returns num_pairs, num_failed, translation, thresholds, and one dict per metric with STATS. The
  all-pairs stats use the fallback error for failures, or inf if the errors have no fallback. The
  *_success stats use only the successful pairs (NaN when there are none). Also recall[key][rot]
  (a fraction of all pairs) and hits[key][rot] (a count), where key = threshold_key(t_max, r_max)
  and rot is rot_deg or rot_euler_sum_deg.
  """
  if translation not in TRANSLATIONS:
    raise ValueError(f"translation must be one of {TRANSLATIONS}, got {translation!r}")
  missing = [k for k in METRICS if k not in errors]
  if missing:
    raise ValueError(f"errors lacks {missing}")
  values = {k: np.asarray(errors[k], np.float64) for k in METRICS}
  n = len(values["trans_m"])
  if n == 0 or any(v.shape != (n,) for v in values.values()):
    shapes = [v.shape for v in values.values()]
    raise ValueError(f"errors must hold non-empty [N] arrays, got {shapes}")
  bad = ~np.all([np.isfinite(v) for v in values.values()], axis=0)
  for extra in (errors.get("failed"), failed):
    if extra is not None:
      bad |= _check_failed(extra, n)
  out = {"num_pairs": n, "num_failed": int(bad.sum()), "translation": translation,
         "thresholds": tuple((float(t), float(r)) for t, r in thresholds)}
  for k, v in values.items():
    fallback = np.asarray(errors.get(f"fallback_{k}", np.full(n, np.inf)), np.float64)
    out[k] = _stats(np.where(bad, fallback, v), v[~bad])
  out["recall"], out["hits"] = {}, {}
  for t_max, r_max in out["thresholds"]:
    key = threshold_key(t_max, r_max)
    hits = {r: int(np.sum(~bad & (values[translation] < t_max) & (values[r] < r_max)))
            for r in ROTATIONS}
    out["hits"][key] = hits
    out["recall"][key] = {r: h / n for r, h in hits.items()}
  return out


def _mean_row(rows: list[dict]) -> dict:
  """The unweighted mean over scenes of every per-scene statistic and recall."""
  out = _totals(rows)
  for k in METRICS:
    out[k] = {s: float(np.mean([r[k][s] for r in rows])) for s in STATS}
  out["recall"] = {key: {rot: float(np.mean([r["recall"][key][rot] for r in rows]))
                         for rot in ROTATIONS} for key in rows[0]["recall"]}
  return out


def _weighted(values: list[float], weights: list[int]) -> float:
  w = np.asarray(weights, np.float64)
  if w.sum() == 0:
    return float("nan")
  v = np.where(w > 0, np.asarray(values, np.float64), 0.0)
  return float(np.sum(w * v) / w.sum())


def _pooled_stats(rows: list[dict], k: str) -> dict[str, float | None]:
  n = [r["num_pairs"] for r in rows]
  n_ok = [r["num_pairs"] - r["num_failed"] for r in rows]
  out = {"median": None, "median_success": None}  # not recoverable from per-scene summaries
  for suffix, w in (("", n), ("_success", n_ok)):
    mean = _weighted([r[k]["mean" + suffix] for r in rows], w)
    second = _weighted([r[k]["std" + suffix]**2 + r[k]["mean" + suffix]**2 for r in rows], w)
    out["mean" + suffix] = mean
    out["std" + suffix] = float(np.sqrt(max(second - mean**2, 0.0))) if np.isfinite(mean) else mean
  return out


def _totals(rows: list[dict]) -> dict:
  return {"num_pairs": sum(r["num_pairs"] for r in rows),
          "num_failed": sum(r["num_failed"] for r in rows),
          "translation": rows[0]["translation"], "thresholds": rows[0]["thresholds"]}


def _pooled_row(rows: list[dict]) -> dict:
  """All pairs together: exact weighted means and stds and hit counts; medians None."""
  out = _totals(rows)
  for k in METRICS:
    out[k] = _pooled_stats(rows, k)
  out["hits"] = {key: {rot: sum(r["hits"][key][rot] for r in rows) for rot in ROTATIONS}
                 for key in rows[0]["hits"]}
  out["recall"] = {key: {rot: h / out["num_pairs"] for rot, h in hits.items()}
                   for key, hits in out["hits"].items()}
  return out


def per_scene_table(results: Mapping[str, dict], pooled: dict | None = None) -> dict:
  """Rows per scene plus two aggregate rows.

  results: {scene: summarize(...)}, all with the same thresholds and translation metric.
  pooled: optionally, summarize() of the pooled errors (pool_errors). Pass it to get exact pooled
  medians; without it the pooled row's medians are None.
  Returns {"scenes": results, "mean_over_scenes": the unweighted mean of each per-scene statistic
  (the relocalization papers' "average" recall), "pooled": all pairs together (means and stds
  weighted by pairs, recall = total hits / total pairs)}.
  """
  rows = list(results.values())
  if not rows:
    raise ValueError("results: no scenes")
  if len({(r["thresholds"], r["translation"]) for r in rows}) > 1:
    raise ValueError("results: scenes were summarized with different thresholds or translation")
  return {"scenes": dict(results), "mean_over_scenes": _mean_row(rows),
          "pooled": dict(pooled) if pooled is not None else _pooled_row(rows)}


# Markdown -----------------------------------------------------------------------------------

LAYOUTS = ("wide_baseline", "relocalization")


def _num(x: float | None, digits: int) -> str:
  if x is None or np.isnan(x):
    return "–"
  return "inf" if np.isinf(x) else f"{x:.{digits}f}"


def _t_label(t_max: float, cm: bool) -> str:
  return f"{t_max * 100:g} cm" if cm else f"{t_max:g} m"


def _wide_baseline(table: dict) -> str:
  first = next(iter(table["scenes"].values()))
  t = first["translation"]
  head = ["", f"t [m] mean / median ({t})", "r [°] mean / median (geodesic)",
          "r [°] mean / median (Euler-sum xzy)"]
  for t_max, r_max in first["thresholds"]:
    head.append(f"Acc t<{_t_label(t_max, False)}, r<{r_max:g}° [%] (geodesic / Euler-sum)")
  head.append("Failed / N")
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  rows = dict(table["scenes"]) | {"mean over splits": table["mean_over_scenes"],
                                  "all pairs": table["pooled"]}
  for name, s in rows.items():
    pair = lambda k: f"{_num(s[k]['mean'], 2)} / {_num(s[k]['median'], 2)}"
    cells = [name, pair(t), pair("rot_deg"), pair("rot_euler_sum_deg")]
    for t_max, r_max in first["thresholds"]:
      rec = s["recall"][threshold_key(t_max, r_max)]
      cells.append(f"{100 * rec['rot_deg']:.2f} / {100 * rec['rot_euler_sum_deg']:.2f}")
    cells.append(f"{s['num_failed']} / {s['num_pairs']}")
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def _relocalization(table: dict) -> str:
  first = next(iter(table["scenes"].values()))
  t = first["translation"]
  cols = dict(table["scenes"]) | {"mean over scenes": table["mean_over_scenes"],
                                  "pooled": table["pooled"]}
  lines = ["| | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
  med = lambda s: (f"{_num(None if s[t]['median'] is None else 100 * s[t]['median'], 1)} / "
                   f"{_num(s['rot_deg']['median'], 2)}")
  lines.append(f"| median t [cm] / r [°] ({t}, geodesic) | "
               + " | ".join(med(s) for s in cols.values()) + " |")
  for t_max, r_max in first["thresholds"]:
    key = threshold_key(t_max, r_max)
    cells = [f"{100 * s['recall'][key]['rot_deg']:.1f}" for s in cols.values()]
    lines.append(f"| Recall t<{_t_label(t_max, True)}, r<{r_max:g}° [%] | "
                 + " | ".join(cells) + " |")
  lines.append("| Failed / N | " + " | ".join(f"{s['num_failed']} / {s['num_pairs']}"
                                            for s in cols.values()) + " |")
  return "\n".join(lines)


def markdown_table(table: dict, layout: str, title: str | None = None) -> str:
  """A per_scene_table as markdown.

  wide_baseline (the KITTI and nuScenes tables): one row per split, then the mean over splits
  and all pairs. Columns are t and r as mean / median over all pairs, with r both geodesic and
  Euler-sum, then Acc per threshold, then failures.
  relocalization (the 7-Scenes and 12-Scenes tables): one column per scene, then the mean over
  scenes and pooled. Rows are median t [cm] / r [°], recall per threshold, and failures.
  """
  if layout not in LAYOUTS:
    raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
  body = _wide_baseline(table) if layout == "wide_baseline" else _relocalization(table)
  return (f"**{title}**\n\n" if title else "") + body + "\n"
