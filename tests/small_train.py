"""The two-process training test's body (tests/test_train.py): a small synthetic set-up built
as train.py builds it, its step on a data x FSDP mesh over both processes, and the reference."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

import small_config
from drs_vpt_jax import parallel, train
from drs_vpt_jax.models import drs_vpt

# The rules that shard params over the FSDP axis (a trunk and a head kernel family).
RULES = ((r"^trunk/pairs_.*kernel$", "fsdp"), (r"^dense_head/.*kernel$", "fsdp"))


def config_and_model():
  """tests/small_config.py at 4 examples per host, and its model config."""
  cfg = small_config.get_config()
  cfg.data.pipeline.batch_size = 4
  cfg.mesh.rules = RULES
  return cfg, drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())


def hosts_batch(cfg, model_config, shards) -> dict:
  """The first training batches (NumPy) of the given hosts' data shards out of two,
  concatenated: what a data-parallel step over those hosts sees as its global batch."""
  batches = []
  for k in shards:
    data, _ = train.build_pipelines(cfg, model_config, k, 2)
    batches.append(next(iter(data)))
  return jax.tree.map(lambda *x: np.concatenate(x), *batches)


def _host(tree) -> dict:
  """Every leaf as one NumPy array (a leaf of a multi-process sharding gathered first)."""
  leaves = jax.tree.leaves(tree)
  if any(not x.is_fully_addressable or not x.is_fully_replicated for x in leaves):
    mesh = leaves[0].sharding.mesh
    tree = jax.jit(lambda t: t, out_shardings=NamedSharding(mesh, P()))(tree)
  return jax.tree.map(lambda x: np.asarray(x.addressable_data(0)), tree)


def _equal(a, b) -> bool:
  """Whether two trees of NumPy arrays are bit-identical leaf by leaf."""
  return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def one_device_reference(cfg, model_config, params) -> dict:
  """The step on one device over both hosts' batches (the reference), and the NaN guard on
  the same compiled step: a poisoned batch must leave the state alone and count the step."""
  mesh = parallel.make_mesh(devices=jax.devices()[:1])
  batch = jax.tree.map(jnp.asarray, hosts_batch(cfg, model_config, [0, 1]))
  with jax.set_mesh(mesh):
    state, shardings, step = train.build_training(cfg, model_config, mesh, params)
    start = _host(state)
    fresh = lambda: jax.device_put(start, shardings)  # the step donates its state
    step = step.lower(fresh(), batch).compile()
    new, metrics = step(fresh(), batch)
    poisoned = dict(batch, intrinsics=batch["intrinsics"].at[0, 0, 0, 0].set(jnp.nan))
    kept, nan_metrics = step(fresh(), poisoned)
  kept = _host(kept)
  return {"state": _host(new), "loss": float(metrics["loss"]),
          "grad_norm": float(metrics["grad_norm"]), "ok": bool(metrics["update_ok"]),
          "nan_ok": bool(nan_metrics["update_ok"]), "nan_grad": float(nan_metrics["grad_norm"]),
          "nan_unchanged": _equal(kept["params"], start["params"])
          and _equal(kept["opt_state"], start["opt_state"]), "nan_step": int(kept["step"])}


def sharded_step(cfg, model_config, params) -> dict:
  """The step on a data=4 x fsdp=2 mesh over every process's devices, each process reading
  its own data shard, compiled as train.py compiles it (`train.compile_step`: every process
  compiles, waits for the others, then runs). The state's shardings, the metrics and the new
  state (gathered: NumPy)."""
  mesh = parallel.make_mesh(data=4, fsdp=2)
  batch = hosts_batch(cfg, model_config, [jax.process_index()])
  with jax.set_mesh(mesh):
    state, shardings, step = train.build_training(cfg, model_config, mesh, params)
    abstract = lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s)
    batch_in = parallel.batch_sharding(mesh)
    global_batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(
        (x.shape[0] * jax.process_count(),) + x.shape[1:], x.dtype, sharding=batch_in), batch)
    # Compiled from shapes, so that each process compiles before the first collective.
    step = train.compile_step(step, jax.tree.map(abstract, state, shardings), global_batch, cfg)
    # device_put onto a mesh of both processes checks that the value is the same on each.
    new, metrics = step(jax.device_put(state, shardings), parallel.global_batch(batch, mesh))
  count = lambda tree: sum(s.spec != P() for s in jax.tree.leaves(tree))
  return {"processes": jax.process_count(), "devices": len(mesh.devices.flat),
          "sharded_params": count(shardings["params"]),
          "sharded_moments": count(shardings["opt_state"]),
          "loss": float(metrics["loss"].addressable_data(0)),
          "grad_norm": float(metrics["grad_norm"].addressable_data(0)), "state": _host(new)}


def one_cache_key_for_all_processes() -> None:
  """Key the persistent compile cache by the global devices' kinds, as both processes see
  them, not by the CPU topology's fingerprint, which each process's client computes from its
  own view (measured: 8125800540313536787 in process 0, 13232234525524522537 in process 1, the
  same 2 x 2 devices). Only process 0 writes the cache, so with jax's key process 1 never found
  the step process 0 compiled and compiled it cold on every run (about 100 s, benchmarks/
  RESULTS.md "Test suite"). jax on GPU shares one executable between processes the same way
  (its key strips the device assignment there). What process 1 then runs is checked as before:
  both processes' results equal each other and the one-device reference."""
  from jax._src import cache_key  # noqa: PLC0415
  cache_key._hash_accelerator_config = cache_key._hash_devices


def every_process_writes_the_cache() -> None:
  """Let every process write the persistent compile cache, not only process 0 (jax's rule):
  process 1's one-device programs (its init, on its own first device) have keys of their own,
  which it compiled cold on every run (19 s of compiles, cProfile), and on a cold cache the
  process that compiles the sharded step first leaves it for the other (benchmarks/RESULTS.md,
  "Test suite, session 28")."""
  from jax._src import compiler, distributed  # noqa: PLC0415
  write = compiler._cache_write

  def as_process_0(*args, **kwargs):
    process_id, distributed.global_state.process_id = distributed.global_state.process_id, 0
    try:
      return write(*args, **kwargs)
    finally:
      distributed.global_state.process_id = process_id

  compiler._cache_write = as_process_0


def run() -> dict:
  """This process's side of the two-process test. Process 0 computes the reference first
  (the other compiles its step meanwhile) and compares; both report their state's per-leaf
  sums, which one SPMD program makes equal."""
  one_cache_key_for_all_processes()
  every_process_writes_the_cache()
  cfg, model_config = config_and_model()
  params = train.init_params(cfg, model_config, jax.random.key(cfg.seed))
  reference = one_device_reference(cfg, model_config, params) if jax.process_index() == 0 else {}
  result = sharded_step(cfg, model_config, params)
  state = result.pop("state")
  result["sums"] = [float(np.abs(x).sum()) for x in jax.tree.leaves(state)]
  if reference:
    want = reference.pop("state")
    result["params_equal"] = _equal(state["params"], want["params"])
    # Adam's moments after one step are (1 - b1) g and (1 - b2) g^2: per-leaf gradients.
    moments = zip(jax.tree.leaves(state["opt_state"]), jax.tree.leaves(want["opt_state"]))
    result["moments_rel"] = max(float(np.abs(x - y).max() / (np.abs(y).max() + 1e-30))
                                for x, y in moments if y.size)
    result["reference"] = reference
  return result
