"""The normal equations of one level in one fused pass over the points, on CPU.

`normal_equations(T, points, level, K, config, reference)` equals `reference` (the XLA path:
`residuals.linearize` then `residuals.normal_equations`, summed over point blocks) to float32
rounding. On CPU it is one XLA FFI custom call to the C++ handler in `kernels/normal_equations.cc`,
which reads each point's four feature taps once and keeps only the 21 + 6 sums of H and g, the
cost and the count: no [N, D] intermediate, no per-operation launches. On other platforms, and
where the handler cannot be built (no C++ compiler; a warning says so once), it is `reference`.

Derivatives are `reference`'s (`utils.platform.cpu_kernel_or_reference`), so forward and
reverse mode (the unrolled refinement's training gradient) are unchanged; only evaluations
that are not differentiated take the fused pass.
"""

from __future__ import annotations

import functools
import os
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax.align.residuals import NormalEquations
from drs_vpt_jax.align.types import AlignConfig, PyramidLevel
from drs_vpt_jax.utils import cpp_extension
from drs_vpt_jax.utils.platform import cpu_kernel_or_reference


Array = jax.Array

SOURCE = os.path.join(cpp_extension.KERNELS, "normal_equations.cc")
TARGET = "drs_vpt_normal_equations"
ROBUST_KINDS = {"l2": 0, "cauchy": 1, "barron": 2, "huber": 3}  # normal_equations.cc's enum


def available() -> bool:
  """Whether the CPU handler is built and registered with XLA (built on the first call)."""
  return cpp_extension.register_cpu_targets(SOURCE, ((TARGET, "DrsVptNormalEquations"),))


def applies(config: AlignConfig, *operands) -> bool:
  """Whether `normal_equations` can take the fused pass: every operand float32, enabled, built."""
  return (config.fused_cpu and all(x.dtype == jnp.float32 for x in jax.tree.leaves(operands))
          and available())


def _ffi_normal_equations(T: Array, points: Array, level: PyramidLevel, K: Array,
                          config: AlignConfig) -> NormalEquations:
  batch = points.shape[:-2]
  f32 = lambda *shape: jax.ShapeDtypeStruct(batch + shape, jnp.float32)
  call = jax.ffi.ffi_call(TARGET, (f32(6, 6), f32(6), f32(), jax.ShapeDtypeStruct(batch, jnp.int32)),
                          vmap_method="expand_dims")  # shared maps are not copied
  robust = config.robust
  H, g, cost, count = call(
      T, points, level.point_features, level.point_weights, level.image_features,
      level.image_weights, K, border=np.float32(config.border),
      min_depth=np.float32(config.min_depth), normalize=np.int32(config.normalize_features),
      robust_kind=np.int32(ROBUST_KINDS[robust.name]),
      robust_scale=np.float32(robust.scale), robust_alpha=np.float32(robust.alpha))
  return NormalEquations(H, g, cost, count)


def normal_equations(T: Array, points: Array, level: PyramidLevel, K: Array,
                     config: AlignConfig, reference: Callable[..., NormalEquations]
                     ) -> NormalEquations:
  """The IRLS system of one level at T (one element; shapes as `reference(T, points, level,
  K)`), fused on CPU; derivatives and other platforms by `reference`."""
  cpu = functools.partial(_ffi_normal_equations, config=config)
  return cpu_kernel_or_reference(cpu, reference)(T, points, level, K)
