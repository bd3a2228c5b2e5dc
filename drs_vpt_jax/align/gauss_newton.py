"""Unrolled Gauss-Newton at one pyramid level: a fixed number of iterations under lax.scan.

Each iteration linearises at the current pose, reweights with the robust kernel (IRLS),
solves the damped normal equations and updates on the left, T <- exp(xi) T (camera frame).
A fixed length keeps it reverse-differentiable and static-shaped; a batch element whose step
fails (fewer than `min_points` valid points, singular or non-finite system) keeps its pose for
the rest of the level and is flagged.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align.residuals import NormalEquations, linearize, normal_equations
from drs_vpt_jax.align.robust import RobustKernel
from drs_vpt_jax.align.solver import damped_step

Array = jax.Array


class LevelTrace(NamedTuple):
  """What one level did, per iteration (one element): cost and valid count before each step."""
  cost: Array  # [num_iters]
  num_valid: Array  # [num_iters] int32
  step_norm: Array  # [num_iters] |xi|


def gn_step(T: Array, points: Array, point_features: Array, point_weights: Array,
            image_map: Array, K: Array, damping: Array, *, robust: RobustKernel,
            border: float, min_depth: float, min_points: int, rcond: float
            ) -> tuple[Array, Array, NormalEquations]:
  """One IRLS Gauss-Newton step at T [4, 4]: (xi [6], ok, normal equations)."""
  lin = linearize(T, points, point_features, point_weights, image_map, K, border=border,
                  min_depth=min_depth)
  ne = normal_equations(lin, robust)
  xi, ok = damped_step(ne.H, ne.g, damping, rcond)
  return xi, ok & (ne.num_valid >= min_points), ne


def gauss_newton(T_init: Array, points: Array, point_features: Array, point_weights: Array,
                 image_map: Array, K: Array, damping: Array, *, num_iters: int,
                 robust: RobustKernel, border: float, min_depth: float, min_points: int,
                 rcond: float, remat: bool = False) -> tuple[Array, Array, LevelTrace]:
  """Run `num_iters` iterations at one level for one element. Returns (T, failed, trace)."""

  def body(carry, _):
    T, failed = carry
    xi, ok, ne = gn_step(T, points, point_features, point_weights, image_map, K, damping,
                         robust=robust, border=border, min_depth=min_depth,
                         min_points=min_points, rcond=rcond)
    failed = failed | ~ok
    xi = jnp.where(failed, 0.0, xi)
    trace = LevelTrace(ne.cost, ne.num_valid, jnp.sqrt(jnp.sum(xi**2)))
    return (geo.matmul(geo.se3_exp(xi), T), failed), jax.lax.stop_gradient(trace)

  if remat:
    body = jax.checkpoint(body)
  (T, failed), trace = jax.lax.scan(body, (T_init, jnp.zeros((), bool)), None, length=num_iters)
  return T, failed, trace
