"""Distribution: start-up, one mesh, parameter sharding by regex rules, global batches.

  - `initialize()`: jax.distributed.initialize() when the environment is multi-process (SLURM
    with several tasks, a TPU pod slice, or JAX_COORDINATOR_ADDRESS / DRS_JAX_DISTRIBUTED=1);
    a no-op otherwise. On CPU it selects the gloo collectives first. Call before any JAX op.
  - `make_mesh(data, fsdp, axis_type)`: a 2-D mesh ("data", "fsdp"), -1 fills; the axis types are
    given explicitly and default to Auto (XLA propagates shardings). Under AxisType.Explicit
    JAX asks for an out_sharding at every reshape that merges the sharded batch axis with
    another (e.g. [B, V, ...] -> [B * V, ...] before the encoder, or Sonata's patch reshapes):
    tried, it fails there, so Explicit is left for code written with those annotations.
  - `param_sharding(params, mesh, rules)`: FSDP-style: the first (regex, axis) rule that matches
    a param's path shards its largest dimension divisible by the axis size over that mesh
    axis; everything else is replicated.
  - `barrier(name)`: wait for every process on the coordination service. Gloo sets up its
    context at the first collective and gives up after 30 s, so processes that reach it far
    apart (one still compiling or rendering its first batch) must meet here first.
  - `batch_sharding(mesh)`: the leading batch axis over ("data", "fsdp").
  - `global_batch(local, mesh)`: per-host batches -> global arrays
    (jax.make_array_from_process_local_data).
"""

from __future__ import annotations

import logging
import os
import re
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

from drs_vpt_jax.models.attention import BATCH_AXES
from drs_vpt_jax.optim import param_path

log = logging.getLogger(__name__)


def _multi_process_env() -> bool:
  env = os.environ
  return (int(env.get("SLURM_NTASKS", "1")) > 1 or "JAX_COORDINATOR_ADDRESS" in env
          or env.get("DRS_JAX_DISTRIBUTED") == "1" or "TPU_WORKER_HOSTNAMES" in env
          and "," in env.get("TPU_WORKER_HOSTNAMES", ""))


def initialize(timeout_s: int = 300, heartbeat_timeout_s: int = 100) -> None:
  """Start jax.distributed where the environment asks for several processes.

  timeout_s bounds the wait for all processes to join; a process whose heartbeat the
  coordinator misses for heartbeat_timeout_s is declared dead and every process aborts (a
  suspended VM or a wall-clock step looks the same: raise it where that can happen).
  """
  if not _multi_process_env() or jax.distributed.is_initialized():
    return
  if os.environ.get("JAX_PLATFORMS", "").startswith("cpu"):
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
  kwargs = {}
  if "JAX_COORDINATOR_ADDRESS" in os.environ:  # explicit (local multi-process, custom clusters)
    kwargs = {"coordinator_address": os.environ["JAX_COORDINATOR_ADDRESS"],
              "num_processes": int(os.environ["JAX_NUM_PROCESSES"]),
              "process_id": int(os.environ["JAX_PROCESS_ID"])}
  jax.distributed.initialize(initialization_timeout=timeout_s,
                             heartbeat_timeout_seconds=heartbeat_timeout_s, **kwargs)
  log.info("process %d of %d, %d local / %d global devices", jax.process_index(),
           jax.process_count(), jax.local_device_count(), jax.device_count())


def barrier(name: str, timeout_s: int = 900) -> None:
  """Block until every process has called barrier(name); a no-op in a single process."""
  if jax.process_count() == 1:
    return
  from jax._src import distributed  # noqa: PLC0415 - the coordination client has no public handle
  distributed.global_state.client.wait_at_barrier(name, timeout_in_ms=timeout_s * 1000)


def make_mesh(data: int = -1, fsdp: int = 1, devices: Sequence | None = None,
              axis_type: AxisType = AxisType.Auto) -> Mesh:
  """A ("data", "fsdp") mesh over all devices; one of the sizes may be -1 (fill)."""
  devices = list(devices if devices is not None else jax.devices())
  n = len(devices)
  if data == -1:
    data = n // fsdp
  elif fsdp == -1:
    fsdp = n // data
  if data * fsdp != n:
    raise ValueError(f"mesh data={data} x fsdp={fsdp} does not cover {n} devices")
  return Mesh(np.asarray(devices).reshape(data, fsdp), BATCH_AXES,
              axis_types=(axis_type, axis_type))


def _spec(shape: tuple[int, ...], axis: str, size: int) -> P:
  dims = sorted(range(len(shape)), key=lambda d: -shape[d])
  for d in dims:
    if shape[d] % size == 0 and shape[d] >= size:
      spec = [None] * len(shape)
      spec[d] = axis
      return P(*spec)
  return P()


def param_sharding(params: Any, mesh: Mesh, rules: Sequence[tuple[str, str]]) -> Any:
  """NamedSharding per param: the first matching (regex, mesh axis) rule, else replicated."""
  compiled = [(re.compile(r), axis) for r, axis in rules]

  def one(path, leaf):
    p = param_path(path)
    axis = next((a for rx, a in compiled if rx.search(p)), None)
    if axis is None or mesh.shape[axis] == 1:
      return NamedSharding(mesh, P())
    return NamedSharding(mesh, _spec(tuple(leaf.shape), axis, mesh.shape[axis]))

  return jax.tree_util.tree_map_with_path(one, params)


def batch_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P(BATCH_AXES))


def global_batch(local: Any, mesh: Mesh) -> Any:
  """This host's batch (numpy, leading axis = local batch) -> global jax arrays."""
  sharding = batch_sharding(mesh)
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)),
                      local)
