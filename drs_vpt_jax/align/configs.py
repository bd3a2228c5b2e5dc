"""Build the alignment's static config objects from an ml_collections / dict config."""

from __future__ import annotations

from collections.abc import Mapping

from drs_vpt_jax.align.types import AlignConfig
from drs_vpt_jax.align.loss import ReprojectionLossConfig
from drs_vpt_jax.align.robust import RobustKernel


def configs_from_dict(cfg: Mapping) -> tuple[AlignConfig, ReprojectionLossConfig]:
  """`cfg.align` and `cfg.reprojection_loss` (see configs/align.py) -> frozen dataclasses.

  Unknown keys raise TypeError naming them, so a typo in a config cannot pass silently.
  """
  align = dict(cfg["align"])
  robust = RobustKernel(**dict(align.pop("robust")))
  return (AlignConfig(robust=robust, **align),
          ReprojectionLossConfig(**dict(cfg["reprojection_loss"])))
