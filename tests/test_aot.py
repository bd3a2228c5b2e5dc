"""Ahead-of-time compilation for a TPU slice from this CPU host (drs_vpt_jax.aot): the tiny
preset's train step, as train.py builds it, on a v5e 2x2 mesh with FSDP rules."""

import importlib.util
import math

import jax
import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("libtpu") is None,
                                reason="libtpu is not installed (pip install -e .[tpu])")
RULES = ((r"^trunk/pairs_.*kernel$", "fsdp"), (r"^encoder/blocks_.*kernel$", "fsdp"))


def _config():
  import small_config
  cfg = small_config.get_config()
  cfg.data.pipeline.point_budget = 600
  cfg.mesh.fsdp, cfg.mesh.rules = 2, RULES
  return cfg


def _expected_shard(path: str, shape: tuple[int, ...]) -> tuple[int, ...]:
  """A rule's param: its largest dimension divisible by fsdp = 2 is halved; others whole."""
  import re
  if not any(re.search(rx, path) for rx, _ in RULES):
    return shape
  for d in sorted(range(len(shape)), key=lambda d: -shape[d]):
    if shape[d] % 2 == 0:
      return shape[:d] + (shape[d] // 2,) + shape[d + 1:]
  return shape


@pytest.fixture
def low_effort():
  """XLA:TPU at its lowest execution-time effort: what is checked here (shardings, memory
  accounting, kernels) does not depend on the schedule's quality, and the compile takes 70-100 s
  instead of 104-133 (benchmarks/RESULTS.md, "Test suite"). `python -m drs_vpt_jax.aot` keeps the
  default effort."""
  before = jax.config.jax_exec_time_optimization_effort
  jax.config.update("jax_exec_time_optimization_effort", -1.0)
  yield
  jax.config.update("jax_exec_time_optimization_effort", before)


@pytest.mark.filterwarnings("error:Error reading persistent compilation cache")  # aot.uncached
def test_tiny_train_step_compiles_for_v5e_with_fsdp_and_fits(low_effort):
  from drs_vpt_jax import aot
  from drs_vpt_jax.optim import param_path
  devices, hbm = aot.topology("v5e:2x2")
  compiled, state, mesh = aot.compile_train(_config(), devices, per_device_batch=1, views=1)
  assert dict(mesh.shape) == {"data": 2, "fsdp": 2}
  params_in = compiled.input_shardings[0][0]["params"]  # what the TPU executable takes
  flat = jax.tree_util.tree_flatten_with_path(state["params"])[0]
  sharded = 0
  for (path, leaf), sharding in zip(flat, jax.tree.leaves(params_in)):
    want = _expected_shard(param_path(path), leaf.shape)
    assert sharding.shard_shape(leaf.shape) == want, param_path(path)
    sharded += want != leaf.shape
  assert sharded >= 8  # the trunk's scanned kernels and the encoder's
  # Adam's two moments follow their params (every param trains in this config): per device,
  # the optimizer state holds exactly twice the params' elements, plus scalar counters.
  local = lambda tree: sum(math.prod(x.sharding.shard_shape(x.shape))
                           for x in jax.tree.leaves(tree) if x.ndim)
  assert local(state["opt_state"]) == 2 * local(state["params"])
  row = aot.analyse(compiled, hbm, 0.0)
  assert row["fits"] and 0 < row["peak_gib"] < row["hbm_gib"]
  assert row["tpu_custom_calls"] > 0 and row["pallas_kernels"]  # the splash kernel is in it
