"""Unrolled Gauss-Newton at one pyramid level: a fixed number of iterations under lax.scan.

Each iteration linearises at the current pose, reweights with the robust kernel (IRLS),
solves the damped normal equations and updates on the left, T <- exp(xi) T (camera frame).
A fixed length keeps it reverse-differentiable and static-shaped; a batch element whose step
fails (fewer than `min_points` valid points, singular or non-finite system) keeps its pose for
the rest of the level and is flagged. `shared_gauss_newton` is the same iteration for F frames
of one rig that share one correction (the classical mode's multi-frame calibration).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align import fused
from drs_vpt_jax.align.residuals import (NormalEquations, linearize, normal_equations,
                                         normalized_reductions)
from drs_vpt_jax.align.solver import damped_step
from drs_vpt_jax.align.types import AlignConfig, PyramidLevel
from drs_vpt_jax.utils.platform import by_platform

Array = jax.Array


class LevelTrace(NamedTuple):
  """What one level did, per iteration (one element): cost and valid count before each step."""
  cost: Array  # [num_iters]
  num_valid: Array  # [num_iters] int32
  step_norm: Array  # [num_iters] |xi|


def pad_points(points: Array, level: PyramidLevel, multiple: int
               ) -> tuple[Array, PyramidLevel]:
  """Pad the point axis (unbatched) to a multiple of `multiple` with zero-weight points."""
  pad = -points.shape[0] % multiple
  if not pad:
    return points, level
  padded = lambda x: jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))
  return padded(points), level._replace(point_features=padded(level.point_features),
                                        point_weights=padded(level.point_weights))


def accumulate_normal_equations(T: Array, points: Array, level: PyramidLevel, K: Array,
                                config: AlignConfig) -> NormalEquations:
  """The IRLS system of one level at T (one element): fused on CPU (align/fused.py), else
  summed over blocks of points."""
  reference = functools.partial(_blocked_normal_equations, config=config)
  if fused.applies(config, T, points, level, K):
    return fused.normal_equations(T, points, level, K, config, reference)
  return reference(T, points, level, K)


def _blocked_normal_equations(T: Array, points: Array, level: PyramidLevel, K: Array,
                              config: AlignConfig) -> NormalEquations:
  chunk = config.points_per_chunk(points.shape[0])
  points, level = pad_points(points, level, chunk)
  # One block (N <= the CPU block) is the same program on every platform: traced once.
  if config.chunk_size is None and chunk < points.shape[0]:
    return by_platform(
        T, points, level, K, cpu=functools.partial(_summed_blocks, chunk=chunk, config=config),
        default=functools.partial(_summed_blocks, chunk=points.shape[0], config=config))
  return _summed_blocks(T, points, level, K, chunk, config)


def _summed_blocks(T: Array, points: Array, level: PyramidLevel, K: Array, chunk: int,
                   config: AlignConfig) -> NormalEquations:
  def system(p, f, w):
    # Normalised features by their reductions from the raw rows (residuals.normalized_
    # reductions): the same system as linearize(normalize=True), at a fraction of the cost
    # of a training step's unrolled backward through the normalised [N, D] rows (RESULTS.md).
    lin = linearize(T, p, f, w, level.image_features, level.image_weights, K,
                    border=config.border, min_depth=config.min_depth)
    dots = normalized_reductions(lin, f) if config.normalize_features else None
    return normal_equations(lin, config.robust, dots)

  if chunk == points.shape[0]:
    return system(points, level.point_features, level.point_weights)
  blocks = lambda x: x.reshape((-1, chunk) + x.shape[1:])
  xs = (blocks(points), blocks(level.point_features), blocks(level.point_weights))
  zero = NormalEquations(jnp.zeros((6, 6), T.dtype), jnp.zeros(6, T.dtype),
                         jnp.zeros((), T.dtype), jnp.zeros((), jnp.int32))
  add = lambda acc, x: (jax.tree.map(jnp.add, acc, system(*x)), None)
  return jax.lax.scan(add, zero, xs)[0]


def batched(f, xs, config: AlignConfig):
  """f over the leading axis of every leaf of xs, by lax.map or vmap (`config.batch_mode`)."""
  return jax.lax.map(f, xs) if config.batch_mode == "map" else jax.vmap(f)(xs)


def _damped(ne: NormalEquations, damping: Array, config: AlignConfig
            ) -> tuple[Array, Array, NormalEquations]:
  xi, ok = damped_step(ne.H, ne.g, damping, config.rcond)
  return xi, ok & (ne.num_valid >= config.min_points), ne


def gn_step(T: Array, points: Array, level: PyramidLevel, K: Array, damping: Array,
            config: AlignConfig) -> tuple[Array, Array, NormalEquations]:
  """One IRLS Gauss-Newton step at T [4, 4] for one element: (xi [6], ok, normal equations)."""
  return _damped(accumulate_normal_equations(T, points, level, K, config), damping, config)


def _iterate(step, T_init: Array, config: AlignConfig) -> tuple[Array, Array, LevelTrace]:
  """`config.num_iters` left updates T <- exp(xi) T under lax.scan, step(T) -> (xi, ok, ne);
  after a failed step xi = 0 for the rest of the level."""
  def body(carry, _):
    T, failed = carry
    xi, ok, ne = step(T)
    failed = failed | ~ok
    xi = jnp.where(failed, 0.0, xi)
    trace = LevelTrace(ne.cost, ne.num_valid, jnp.sqrt(jnp.sum(xi**2)))
    return (geo.matmul(geo.se3_exp(xi), T), failed), jax.lax.stop_gradient(trace)

  if config.remat:
    body = jax.checkpoint(body)
  init = (T_init, jnp.zeros((), bool))
  (T, failed), trace = jax.lax.scan(body, init, None, length=config.num_iters)
  return T, failed, trace


def gauss_newton(T_init: Array, points: Array, level: PyramidLevel, K: Array, damping: Array,
                 config: AlignConfig) -> tuple[Array, Array, LevelTrace]:
  """`config.num_iters` iterations at one level for one element: (T, failed, trace).

  T_init [4, 4]; points [N, 3]; level unbatched; K [3, 3] of this level; damping [6].
  """
  points, level = pad_points(points, level, config.points_per_chunk(points.shape[0]))
  return _iterate(lambda T: gn_step(T, points, level, K, damping, config), T_init, config)


def shared_gauss_newton(T_init: Array, points: Array, level: PyramidLevel, K: Array,
                        damping: Array, config: AlignConfig) -> tuple[Array, Array, LevelTrace]:
  """`gauss_newton` for F frames of one rig that share one left correction: each step solves
  the frames' summed normal equations, so a frame counts by its information, and moves every
  frame by the same exp(xi): T_f <- exp(xi) T_f. (T [F, 4, 4], failed, trace of the sums).

  T_init [F, 4, 4] (one extrinsic guess per frame: equal for a rig with one calibration);
  points [F, N, 3]; level batched over frames [F, ...]; K [F, 3, 3] of this level; damping [6].
  """
  chunk = config.points_per_chunk(points.shape[1])
  points, level = jax.vmap(lambda p, l: pad_points(p, l, chunk))(points, level)
  frame = lambda args: accumulate_normal_equations(*args, config)

  def step(T):
    ne = batched(frame, (T, points, level, K), config)
    return _damped(jax.tree.map(lambda x: jnp.sum(x, 0), ne), damping, config)

  return _iterate(step, T_init, config)
