"""Attention: the CPU query-blocked path and the Pallas TPU splash kernel (interpret mode) equal
XLA's attention with key masks; "auto" compiles the kernel into TPU programs only."""

import functools
import importlib.util
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding, PartitionSpec as P

from drs_vpt_jax.models.attention import dot_product_attention, splash_attention

needs_libtpu = pytest.mark.skipif(importlib.util.find_spec("libtpu") is None,
                                  reason="libtpu is not installed (pip install -e .[tpu])")


def _qkv(shape, seed=0):
  rng = np.random.default_rng(seed)
  q, k, v = (jnp.asarray(rng.normal(size=shape), jnp.float32) for _ in range(3))
  return q, k, v, jnp.asarray(rng.uniform(size=shape[:2]) > 0.3)


def _xla(q, k, v, mask):
  return jax.nn.dot_product_attention(q, k, v, mask=None if mask is None else mask[:, None, None])


def test_blocked_attention_matches_xla_with_and_without_mask():
  q, k, v, key_mask = _qkv((2, 37, 3, 8))
  for mask in (None, key_mask):
    ref = _xla(q, k, v, mask)
    got = dot_product_attention(q, k, v, mask, query_block=8)  # 37 = 4 blocks of 8 + padding
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=2e-6)
    whole = dot_product_attention(q, k, v, mask, query_block=64)  # the XLA path
    np.testing.assert_allclose(np.asarray(whole), np.asarray(ref), atol=2e-6)


def test_splash_kernel_matches_xla_values_and_gradients():
  """fp32, 37 queries (padded to one 128-row block) and 150 keys (two blocks), a padded key
  mask, and one element whose keys are all padded (its rows are unspecified: not compared).
  Tolerance 2e-5: both are fp32 softmax attention, the kernel with an online softmax."""
  q, k, v, mask = _qkv((3, 150, 2, 16))
  q = q[:, :37]
  mask = mask.at[2].set(False)
  kernel = functools.partial(splash_attention, interpret=True)
  np.testing.assert_allclose(np.asarray(kernel(q, k, v, mask)[:2]),
                             np.asarray(_xla(q, k, v, mask)[:2]), atol=2e-5)
  weights = jnp.asarray(np.random.default_rng(1).normal(size=q.shape), jnp.float32)[:2]
  loss = lambda f: lambda q, k, v: jnp.sum(f(q, k, v, mask)[:2] * weights)
  got = jax.grad(loss(kernel), argnums=(0, 1, 2))(q, k, v)
  ref = jax.grad(loss(_xla), argnums=(0, 1, 2))(q, k, v)
  for g, r in zip(got, ref):
    np.testing.assert_allclose(np.asarray(g), np.asarray(r), atol=2e-5)


def _custom_calls(compiled) -> int:
  return len(re.findall(r'custom_call_target="tpu_custom_call"', compiled.as_text()))


@needs_libtpu
@pytest.mark.filterwarnings("error:Error reading persistent compilation cache")  # aot.uncached
def test_auto_compiles_the_tpu_kernel_for_a_tpu_mesh_and_xla_on_cpu():
  """On a v5e 2x2 mesh compiled from this CPU host: the kernel in shard_map over the batch,
  also inside a vmap over the sharded batch (Sonata's layout); none in the CPU program."""
  from drs_vpt_jax import aot
  devices = aot.topology("v5e:2x2")[0]
  mesh = jax.sharding.Mesh(np.asarray(devices).reshape(2, 2), ("data", "fsdp"))
  batch = NamedSharding(mesh, P(("data", "fsdp")))
  spec = lambda shape, dtype=jnp.bfloat16: jax.ShapeDtypeStruct(shape, dtype, sharding=batch)
  flat = lambda q, k, v, m: dot_product_attention(q, k, v, m)
  per_cloud = jax.vmap(lambda q, k, v, m: dot_product_attention(q, k, v, m, batch_sharded=False),
                       spmd_axis_name=("data", "fsdp"))
  with jax.set_mesh(mesh), aot.uncached():
    for fn, shape in ((flat, (8, 200, 2, 64)), (per_cloud, (4, 3, 128, 2, 16))):
      args = [spec(shape)] * 3 + [spec(shape[:-2], jnp.bool_)]
      assert _custom_calls(jax.jit(fn).lower(*args).compile()) >= 1
  cpu = jax.jit(flat).lower(*(jax.ShapeDtypeStruct((2, 200, 2, 64), jnp.float32),) * 3,
                            jax.ShapeDtypeStruct((2, 200), jnp.bool_)).compile()
  assert _custom_calls(cpu) == 0


def test_unknown_implementation_is_refused():
  q, k, v, mask = _qkv((1, 4, 1, 8))
  with pytest.raises(ValueError, match="attention implementation"):
    dot_product_attention(q, k, v, mask, implementation="flash")
