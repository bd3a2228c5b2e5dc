"""Multi-head dot-product attention, its kernel chosen by the platform a program is compiled for.

q, k, v are [B, T, heads, head_dim] (the layout of jax.nn.dot_product_attention); an optional
key mask [B, S] marks real (True) vs padded (False) keys. A query whose keys are all padded gets
a finite, unspecified row (every caller zeroes such rows).

Implementations (`implementation=`):
  - "auto" (the default): the branch of the platform compiled for (`utils.platform.by_platform`:
    the mesh's devices while tracing, else `lax.platform_dependent` at lowering), so a CPU
    host compiling for a TPU topology gets the TPU kernel:
      tpu:   "splash", else "xla" where the batch does not divide over the mesh;
      cuda:  "cudnn" for bf16/fp16 inputs with head_dim <= 128 where cuDNN is present, else "xla";
      cpu:   "fused" for float32 where its C++ handler builds, else "blocked" when there are
             more than `query_block` queries, else "xla";
  - "xla": jax.nn.dot_product_attention's XLA path;
  - "fused": on CPU, one XLA FFI call per attention (`models/fused_attention.py`): the logits
    of a block of queries stay in cache, 2.4-3.2x faster than "blocked" per ViT layer (the
    Sonata encoder 2.3-2.5x) and about on par with torch's fused CPU kernel
    (benchmarks/RESULTS.md); derivatives are those of the
    path it replaces ("blocked" or "xla"), so a train step's program has no custom call;
  - "cudnn": cuDNN's fused flash attention (NVIDIA GPUs, bf16/fp16);
  - "splash": the Pallas TPU splash-attention kernel (`splash_attention`), the key mask given as
    segment ids; sequences padded to its 128-row blocks; `interpret=True` runs it on CPU;
  - "blocked": the same math over blocks of `query_block` queries under lax.map, so each
    block's [heads, block, S] logits stay in cache: 2.6x faster than XLA's attention for ViT-S
    at 518 x 518 on the 2-core development machine (benchmarks/RESULTS.md).

Sharding. A Mosaic (Pallas TPU) kernel cannot be partitioned by XLA, so under a mesh
(`jax.set_mesh`) the kernel runs inside `jax.shard_map` over the batch axes ("data", "fsdp").
`batch_sharded=False` says the caller is inside a `vmap(spmd_axis_name=...)` over the sharded
batch (Sonata, one cloud per call), so the arrays seen here are per example and replicated.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec as P

from drs_vpt_jax.models import fused_attention
from drs_vpt_jax.utils.platform import by_platform, cpu_kernel_or_reference

Array = jax.Array
IMPLEMENTATIONS = ("auto", "xla", "cudnn", "splash", "blocked", "fused")
BATCH_AXES = ("data", "fsdp")  # the mesh axes of the batch (parallel.make_mesh)
SPLASH_BLOCK = 128  # splash attention's sequence block


def _xla(q: Array, k: Array, v: Array, key_mask: Array | None) -> Array:
  mask = None if key_mask is None else key_mask[:, None, None, :]
  return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="xla")


def _cudnn(q: Array, k: Array, v: Array, key_mask: Array | None) -> Array:
  mask = None if key_mask is None else key_mask[:, None, None, :]
  return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="cudnn")


def _blocked(q: Array, k: Array, v: Array, key_mask: Array | None, block: int) -> Array:
  b, t, n, h = q.shape
  pad = -t % block
  q = jnp.pad(q * jnp.asarray(h**-0.5, q.dtype), ((0, 0), (0, pad), (0, 0), (0, 0)))
  blocks = jnp.moveaxis(q.reshape(b, -1, block, n, h), 1, 0)  # [nb, B, block, heads, h]
  bias = None
  if key_mask is not None:
    bias = jnp.where(key_mask, 0.0, jnp.finfo(jnp.float32).min)[:, None, None, :]

  def one(qb):
    logits = jnp.einsum("bqnh,bsnh->bnqs", qb, k, preferred_element_type=jnp.float32)
    if bias is not None:
      logits = logits + bias
    e = jnp.exp(logits - jnp.max(logits, -1, keepdims=True))
    out = jnp.einsum("bnqs,bsnh->bqnh", e.astype(v.dtype), v,
                     preferred_element_type=jnp.float32)
    return (out / jnp.moveaxis(jnp.sum(e, -1), 1, 2)[..., None]).astype(q.dtype)

  out = jnp.moveaxis(jax.lax.map(one, blocks), 0, 1).reshape(b, t + pad, n, h)
  return out[:, :t]


def splash_attention(q: Array, k: Array, v: Array, key_mask: Array | None = None,
                     interpret: bool = False) -> Array:
  """The Pallas TPU splash kernel on [B, T, heads, d]; padded keys through segment ids.

  Queries and keys are padded to multiples of 128 rows (the padding keys are masked), q is
  pre-scaled by 1/sqrt(d), and the kernel (one example: [heads, T, d]) is vmapped over B.
  """
  from jax.experimental.pallas.ops.tpu.splash_attention import (  # noqa: PLC0415
      splash_attention_kernel as sk, splash_attention_mask as sm)
  b, t, n, h = q.shape
  s = k.shape[1]
  tp, sp = -(-t // SPLASH_BLOCK) * SPLASH_BLOCK, -(-s // SPLASH_BLOCK) * SPLASH_BLOCK
  heads_major = lambda x, rows: jnp.moveaxis(
      jnp.pad(x, ((0, 0), (0, rows - x.shape[1]), (0, 0), (0, 0))), 2, 1)
  key_mask = jnp.ones((b, s), bool) if key_mask is None else key_mask
  segments = sk.SegmentIds(q=jnp.ones((b, tp), jnp.int32),
                           kv=jnp.pad(key_mask, ((0, 0), (0, sp - s))).astype(jnp.int32))
  mask = sm.MultiHeadMask([sm.FullMask((tp, sp)) for _ in range(n)])
  kernel = sk.make_splash_mha(mask, head_shards=1, q_seq_shards=1, interpret=interpret,
                              block_sizes=sk.BlockSizes.get_default())
  out = jax.vmap(kernel)(heads_major(q * jnp.asarray(h**-0.5, q.dtype), tp),
                         heads_major(k, sp), heads_major(v, sp), segment_ids=segments)
  return jnp.moveaxis(out, 1, 2)[:, :t].astype(q.dtype)


def mesh_batch_axes(batch: int) -> tuple[str, ...]:
  """The batch axes of the mesh being traced under (`jax.set_mesh`) when `batch` divides over
  them; () without a mesh or when it does not divide."""
  mesh = jax.sharding.get_abstract_mesh()
  axes = () if mesh.empty else tuple(a for a in BATCH_AXES if a in mesh.axis_names)
  return axes if axes and batch % math.prod(mesh.shape[a] for a in axes) == 0 else ()


def _on_mesh(kernel, q: Array, k: Array, v: Array, key_mask: Array | None,
             batch_sharded: bool) -> Array:
  """kernel(q, k, v, key_mask) per shard of the batch (shard_map), or XLA's attention where
  the batch does not divide over the mesh."""
  mesh = jax.sharding.get_abstract_mesh()
  if mesh.empty or mesh.size == 1:
    return kernel(q, k, v, key_mask)
  if key_mask is None:
    key_mask = jnp.ones(k.shape[:2], bool)
  if not batch_sharded:  # per example, inside a vmap over the sharded batch: replicated here
    spec = P()
  elif axes := mesh_batch_axes(q.shape[0]):
    spec = P(axes)
  else:  # the batch does not divide over the mesh: XLA partitions its own attention
    return _xla(q, k, v, key_mask)
  sharded = jax.shard_map(kernel, mesh=mesh, in_specs=(spec, spec, spec, spec),
                          out_specs=spec, check_vma=False)
  return sharded(q, k, v, key_mask)


@functools.cache
def _cudnn_present() -> bool:
  try:
    from jax._src.cudnn.fused_attention_stablehlo import check_cudnn_version  # noqa: PLC0415
    check_cudnn_version()
    return True
  except Exception:  # noqa: BLE001 (no CUDA plugin, no cuDNN: the XLA path)
    return False


def _cuda_auto(q: Array, k: Array, v: Array, key_mask: Array | None) -> Array:
  fused = q.dtype in (jnp.bfloat16, jnp.float16) and q.shape[-1] <= 128 and _cudnn_present()
  return (_cudnn if fused else _xla)(q, k, v, key_mask)


def dot_product_attention(q: Array, k: Array, v: Array, key_mask: Array | None = None,
                          query_block: int = 256, implementation: str = "auto",
                          batch_sharded: bool = True) -> Array:
  """softmax(q k^T / sqrt(d)) v per head: [B, T, heads, d] -> [B, T, heads, d]."""
  if implementation not in IMPLEMENTATIONS:
    raise ValueError(f"attention implementation must be one of {IMPLEMENTATIONS}, "
                     f"got {implementation!r}")
  blocked = (functools.partial(_blocked, block=query_block) if q.shape[1] > query_block
             else _xla)
  fused = lambda *a: _on_mesh(cpu_kernel_or_reference(fused_attention.attention_cpu, blocked),
                              *a, batch_sharded=batch_sharded)
  splash = lambda *a: _on_mesh(splash_attention, *a, batch_sharded=batch_sharded)
  fusable = implementation in ("auto", "fused") and fused_attention.applies(q, k, v)
  if implementation == "fused" and not fusable:
    raise ValueError("attention implementation 'fused' needs float32 q, k, v and its C++ "
                     f"handler built (got {q.dtype}; a build failure warns once)")
  if implementation == "auto":
    cpu = fused if fusable else blocked
    return by_platform(q, k, v, key_mask, cpu=cpu, tpu=splash, cuda=_cuda_auto, default=_xla)
  chosen = {"xla": _xla, "cudnn": _cudnn, "splash": splash, "blocked": blocked,
            "fused": fused}[implementation]
  return chosen(q, k, v, key_mask)
