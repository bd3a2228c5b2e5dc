"""Evaluation harness: pose-error metrics, summaries and tables (`metrics`), and the benchmark
protocols, i.e. per-sample perturbations, point budgets and image preparation (`protocols`).
Host-side NumPy only. The benchmarks are configured in configs/eval/*.py."""

from drs_vpt_jax.evaluation.metrics import (
    markdown_table, per_scene_table, pool_errors, pose_errors, summarize)
from drs_vpt_jax.evaluation.protocols import (
    Protocol, perturbation, prepare_image, prepare_sample, protocol_from_config, scan_motion)

__all__ = ["Protocol", "markdown_table", "per_scene_table", "perturbation", "pool_errors",
           "pose_errors", "prepare_image", "prepare_sample", "protocol_from_config",
           "scan_motion", "summarize"]
