"""The xCPE convolution over existing neighbours (models/sparse_conv.py, kernels/subm_conv.cc)
against the dense [N, 27 C] form: values, batching, the module's derivatives, platforms."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drs_vpt_jax.models import ptv3, sparse_conv
from drs_vpt_jax.models.ptv3_host import structure as st

pytestmark = pytest.mark.skipif(not sparse_conv.available(),
                                reason="the sparse convolution kernel did not build")


def _table(n: int, cap: int, density: float, seed: int) -> np.ndarray:
  """A [cap, 27] neighbour table of n real rows (sentinel cap), about density * 27 per row."""
  rng = np.random.default_rng(seed)
  table = rng.integers(0, n, (cap, 27)).astype(np.int32)
  table[rng.random((cap, 27)) > density] = cap
  table[:n, 13] = np.arange(n)  # the centre
  table[n:] = cap
  return table


def _args(n, cap, c, c_out, seed=0, density=0.3):
  rng = np.random.default_rng(seed)
  x = np.zeros((cap, c), np.float32)
  x[:n] = rng.normal(size=(n, c))
  kernel = (rng.normal(size=(27 * c, c_out)) / np.sqrt(27 * c)).astype(np.float32)
  return x, _table(n, cap, density, seed), kernel, rng.normal(size=c_out).astype(np.float32)


def _assert_close(a, b):
  # float32 sums in another order: the dense dot over 27 C against 27 per-offset dots over C.
  np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=2e-6 * np.abs(b).max())


@pytest.mark.parametrize("n,cap,c,c_out", [(500, 512, 48, 48), (300, 320, 16, 40),
                                           (100, 128, 24, 7), (1000, 1024, 64, 96)])
def test_equals_the_dense_form(n, cap, c, c_out):
  args = _args(n, cap, c, c_out)
  out = jax.jit(sparse_conv.subm_conv_cpu)(*args)
  _assert_close(out, jax.jit(ptv3._conv_as_one_matmul)(*args))
  np.testing.assert_array_equal(np.asarray(out[n:]), np.broadcast_to(args[3], (cap - n, c_out)))


def test_on_a_real_clouds_tables_and_under_vmap():
  rng = np.random.default_rng(0)
  points = rng.uniform(0, 1, (3000, 3)) * [4.0, 3.0, 1.0]
  s = st.build_structure(points, 0.1, st.order_permutations(0))
  padded = st.pad_structure(s, st.choose_bucket(s), len(points))
  x, _, kernel, bias = _args(s.stages[0].size, len(padded["neighbours_0"]), 32, 32)
  tables = np.stack([padded["neighbours_0"], padded["neighbours_0"]])
  xs = np.stack([x, -x])
  shared = jax.jit(jax.vmap(sparse_conv.subm_conv_cpu, (0, 0, None, None)))(xs, tables, kernel, bias)
  dense = jax.jit(jax.vmap(ptv3._conv_as_one_matmul, (0, 0, None, None)))(xs, tables, kernel, bias)
  _assert_close(shared, dense)
  kernels, biases = np.stack([kernel, 2 * kernel]), np.stack([bias, -bias])
  own = jax.jit(jax.vmap(sparse_conv.subm_conv_cpu))(xs, tables, kernels, biases)
  _assert_close(own, jax.jit(jax.vmap(ptv3._conv_as_one_matmul))(xs, tables, kernels, biases))


def test_module_values_derivatives_and_platforms():
  """SubmConv takes the kernel on CPU; its gradients are the dense form's, bit for bit; GPU and
  TPU programs lower without it."""
  x, table, _, _ = _args(200, 256, 16, 16)
  modules = [ptv3.SubmConv(16, sparse_cpe=flag) for flag in (True, False)]
  params = modules[1].init(jax.random.key(0), x, table)
  outs = [jax.jit(m.apply)(params, x, table) for m in modules]
  _assert_close(outs[0], outs[1])
  loss = lambda m, p, x: jnp.sum(jnp.sin(m.apply(p, x, table)))
  grads = [jax.jit(jax.grad(lambda p, x, m=m: loss(m, p, x), (0, 1)))(params, x) for m in modules]
  for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  traced = jax.jit(modules[0].apply).trace(params, x, table)
  assert sparse_conv.TARGET in traced.lower(lowering_platforms=("cpu",)).as_text()
  for platform in ("cuda", "tpu"):
    assert sparse_conv.TARGET not in traced.lower(lowering_platforms=(platform,)).as_text()


def test_sonata_encoder_sparse_equals_dense():
  rng = np.random.default_rng(1)
  points = rng.uniform(0, 1, (2000, 3)) * [3.0, 3.0, 1.0]
  s = st.build_structure(points, 0.08, st.order_permutations(0))
  caps = st.choose_bucket(s)
  padded = jax.tree.map(jnp.asarray, st.pad_structure(s, caps, len(points)))
  feat = jnp.asarray(rng.normal(size=(caps[0], 9)), jnp.float32)
  config = ptv3.PTv3Config(channels=(16, 16, 32, 32, 32), depths=(1, 1, 1, 1, 1),
                           heads=(1, 1, 2, 2, 2), drop_path=0.0, out_dim=32)
  models = [ptv3.Sonata(dataclasses.replace(config, sparse_cpe=f)) for f in (True, False)]
  params = jax.jit(models[1].init)(jax.random.key(0), feat, padded)
  sparse, dense = (jax.jit(m.apply)(params, feat, padded)[0] for m in models)
  np.testing.assert_allclose(np.asarray(sparse), np.asarray(dense), rtol=0,
                             atol=1e-5 * float(jnp.abs(dense).max()))


def test_cpe_flops_counts_the_existing_neighbours():
  tables = [_table(90, 100, 0.3, 0), _table(20, 32, 0.5, 1)]
  dense, existing = sparse_conv.cpe_flops(tables, (8, 16), (2, 3))
  assert dense == 2 * (2 * 100 * 27 * 64 + 3 * 32 * 27 * 256)
  pairs = [int((t < len(t)).sum()) for t in tables]
  assert existing == 2 * (2 * pairs[0] * 64 + 3 * pairs[1] * 256) and existing < dense / 2
