"""Differentiable direct image-scan alignment: robust IRLS Gauss-Newton, coarse to fine."""

from drs_vpt_jax.align.configs import configs_from_dict
from drs_vpt_jax.align.gauss_newton import (LevelTrace, accumulate_normal_equations, gauss_newton,
                                            gn_step, pad_points)
from drs_vpt_jax.align.loss import ReprojectionLossConfig, reprojection_loss
from drs_vpt_jax.align.refine import RefineResult, initial_pose, level_intrinsics, refine
from drs_vpt_jax.align.residuals import (Linearization, NormalEquations, jacobian, linearize,
                                         normal_equations, uv_jacobian)
from drs_vpt_jax.align.robust import RobustKernel
from drs_vpt_jax.align.solver import damped_step, damping_from_logit
from drs_vpt_jax.align.types import AlignConfig, PyramidLevel
