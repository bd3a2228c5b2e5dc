"""Sonata's submanifold 3x3x3 convolution on CPU over the neighbours that exist.

`subm_conv_cpu(x, neighbours, kernel, bias)` is one XLA FFI custom call to the C++ handler in
`kernels/subm_conv.cc`: per offset, only the rows that have that neighbour are gathered and
multiplied, where the dense form (`ptv3._conv_as_one_matmul`) multiplies all 27 slots of every
row. `ptv3.SubmConv` takes it on CPU for float32 where the handler builds (through
`utils.platform.cpu_kernel_or_reference`: derivatives stay the dense path's).
"""

from __future__ import annotations

import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax.utils import cpp_extension

Array = jax.Array

SOURCE = os.path.join(cpp_extension.KERNELS, "subm_conv.cc")
TARGET = "drs_vpt_subm_conv"


def available() -> bool:
  """Whether the CPU handler is built and registered with XLA (built on the first call)."""
  return cpp_extension.register_cpu_targets(SOURCE, ((TARGET, "DrsVptSubmConv"),))


def subm_conv_cpu(x: Array, neighbours: Array, kernel: Array, bias: Array) -> Array:
  """x [N, C] float32, neighbours [N, 27] (outside [0, N): none), kernel [27 C, C_out],
  bias [C_out] -> [N, C_out]; batched by vmap."""
  out = jax.ShapeDtypeStruct(x.shape[:-1] + kernel.shape[-1:], jnp.float32)
  # Under vmap, unbatched inputs (the weights) keep size-1 batch dimensions: no copies.
  return jax.ffi.ffi_call(TARGET, out, vmap_method="expand_dims")(
      x, neighbours.astype(jnp.int32), kernel, bias)


def cpe_flops(neighbours: Sequence[np.ndarray], channels: Sequence[int], depths: Sequence[int]
              ) -> tuple[float, float]:
  """FLOPs of one Sonata forward's xCPE convolutions: (dense form, existing neighbours only),
  from each stage's padded neighbour table [N_s, 27] (sentinel N_s), width and block count."""
  dense = existing = 0.0
  for table, c, depth in zip(neighbours, channels, depths):
    dense += 2.0 * depth * table.size * c * c
    existing += 2.0 * depth * np.count_nonzero(table < len(table)) * c * c
  return dense, existing
