"""Plots of a training run and of a refinement's basin (matplotlib, headless, PNG).

  training_curves(metrics.jsonl) -> curves.png: the loss terms per logged step, and the
      held-out median errors (prior, head, each level) per evaluation;
  success_curves(basin) -> basin.png: PixLoc-style, the share of scenes that end within the
      success thresholds against the start error, one line per method.
"""

from __future__ import annotations

import json
import os

import numpy as np

LOSS_TERMS = ("loss", "pointmap", "rays", "rot", "translation", "depth", "lpm", "scale", "reproj")


def _pyplot():
  import matplotlib  # noqa: PLC0415
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # noqa: PLC0415
  return plt


def read_metrics(path: str) -> list[dict]:
  """The records of a metrics.jsonl (a restarted run appends: later records of a step win)."""
  records = {}
  with open(path) as f:
    for line in f:
      if line.strip():
        r = json.loads(line)
        records.setdefault(r["step"], {}).update(r)
  return [records[s] for s in sorted(records)]


def _series(records: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
  pts = [(r["step"], r[key]) for r in records if key in r and np.isfinite(r[key])]
  return tuple(np.array(x) for x in zip(*pts)) if pts else (np.array([]), np.array([]))


def eval_series(records: list[dict], key: str) -> tuple[tuple[np.ndarray, np.ndarray],
                                                       tuple[np.ndarray, np.ndarray]]:
  """(steps, values) of evaluation `key` over the end-to-end steps, and those of the
  evaluations after a head refit (records with `head_refit_steps`), placed at the end-to-end
  step the refit followed (its own steps would stretch the axis)."""
  refit = [dict(r, step=r["step"] - r["head_refit_steps"]) for r in records
           if "head_refit_steps" in r]
  return _series([r for r in records if "head_refit_steps" not in r], key), _series(refit, key)


def training_curves(metrics_path: str, out_path: str) -> str:
  """curves.png of a run's metrics.jsonl: loss terms (log scale), then per held-out source the
  median rotation and translation error of every pose (log scale, the prior dashed: the
  no-learning reference; stars: after the head refit)."""
  plt = _pyplot()
  records = read_metrics(metrics_path)
  eval_keys = sorted({k for r in records for k in r if k.startswith("eval/") and
                      k.endswith(("rot_deg_median", "trans_m_median"))})
  sources = sorted({k.split("/")[1] for k in eval_keys})
  refitted = any("head_refit_steps" in r for r in records)
  fig, axes = plt.subplots(1, 1 + 2 * len(sources), figsize=(5 * (1 + 2 * len(sources)), 4),
                           squeeze=False)
  ax = axes[0, 0]
  for term in LOSS_TERMS:
    steps, values = _series(records, term)
    if len(steps) and np.all(values > 0):
      ax.plot(steps, values, label=term, lw=1.5 if term == "loss" else 1.0)
  ax.set(yscale="log", xlabel="step", title="train loss terms")
  ax.legend(fontsize=7, ncol=2)
  for k, source in enumerate(sources):
    for j, (metric, unit) in enumerate((("rot_deg", "deg"), ("trans_m", "m"))):
      ax = axes[0, 1 + 2 * k + j]
      for key in (x for x in eval_keys if x.split("/")[1] == source and metric in x):
        pose = key.split("/")[2]
        (steps, values), (refit_steps, refit_values) = eval_series(records, key)
        line, = ax.plot(steps, values, "--s" if pose == "prior" else "-o", ms=3, label=pose)
        if len(refit_steps) and pose != "prior":
          ax.plot(refit_steps, refit_values, "*", ms=10, color=line.get_color())
      if refitted:
        ax.plot([], [], "*", ms=10, color="k", label="after the head refit")
      # Log axis: the untrained model's 150 deg would flatten the 1-12 deg that matter.
      ax.set(xlabel="step", ylabel=unit, yscale="log",
             title=f"{source}: median {metric.split('_')[0]} error")
      ax.legend(fontsize=7)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
  fig.savefig(out_path, dpi=100)
  plt.close(fig)
  return out_path


def success_curves(basin: dict, out_path: str) -> str:
  """basin.png from a basin record ({"rot_deg": [...], "trans_m": [...], "success": {method:
  [[share per translation] per rotation]}, "thresholds": ...}): the share of successes against
  the start rotation, one panel per start translation."""
  plt = _pyplot()
  rot, trans = np.asarray(basin["rot_deg"]), np.asarray(basin["trans_m"])
  fig, axes = plt.subplots(1, len(trans), figsize=(3.2 * len(trans), 3.2), sharey=True,
                           squeeze=False)
  for j, t in enumerate(trans):
    ax = axes[0, j]
    for method, grid in basin["success"].items():
      ax.plot(rot, 100 * np.asarray(grid)[:, j], "-o", ms=3, label=method)
    ax.set(xlabel="start rotation error [deg]", title=f"start translation {t:g} m", ylim=(0, 100))
  axes[0, 0].set_ylabel(f"success [%] (< {basin['thresholds']['rot_deg']:g} deg, "
                        f"< {basin['thresholds']['trans_m']:g} m)")
  axes[0, -1].legend(fontsize=7)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
  fig.savefig(out_path, dpi=100)
  plt.close(fig)
  return out_path
