"""Multi-head attention on CPU in one fused pass: the C++ handler of `kernels/attention.cc`.

`attention_cpu(q, k, v, key_mask)` is one XLA FFI custom call. Per head and block of queries it
keeps the logits in cache (GEMM, softmax, GEMM), where XLA:CPU streams the [heads, T, S]
logits through memory. `models/attention.py` takes it on CPU for float32 where the handler
builds, through `utils.platform.cpu_kernel_or_reference`: derivatives stay the XLA path's.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp

from drs_vpt_jax.utils import cpp_extension

Array = jax.Array

SOURCE = os.path.join(cpp_extension.KERNELS, "attention.cc")
TARGET = "drs_vpt_attention"


def available() -> bool:
  """Whether the CPU handler is built and registered with XLA (built on the first call)."""
  return cpp_extension.register_cpu_targets(SOURCE, ((TARGET, "DrsVptAttention"),))


def applies(q: Array, k: Array, v: Array) -> bool:
  """Whether the fused kernel can take these q, k, v: all float32, and the handler built."""
  return all(x.dtype == jnp.float32 for x in (q, k, v)) and available()


def attention_cpu(q: Array, k: Array, v: Array, key_mask: Array | None = None) -> Array:
  """softmax(q k^T / sqrt(d)) v over the valid keys: q [B, T, heads, d], k, v [B, S, heads, d]
  float32, key_mask [B, S] (True: real) -> [B, T, heads, d]; zero rows where no key is valid.
  Batched by vmap."""
  if key_mask is None:
    key_mask = jnp.ones(k.shape[:-2], bool)
  out = jax.ShapeDtypeStruct(q.shape, jnp.float32)
  # Under vmap, unbatched inputs keep size-1 batch dimensions: no copies.
  return jax.ffi.ffi_call(TARGET, out, vmap_method="expand_dims")(q, k, v, key_mask.astype(bool))
