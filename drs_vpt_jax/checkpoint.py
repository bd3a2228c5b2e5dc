"""Checkpoints: Orbax CheckpointManager with the train state, the Grain iterator and the config.

One step directory holds `state` (params, optimizer state, step; sharded arrays restored into
whatever sharding the abstract target asks for), `data` (the Grain iterator's state, per
process) and `config` (JSON). Saving is asynchronous. Kept: the last `keep` steps and the
`keep_best` best by `best_metric` (lower is better), whichever is more. `restore_latest` walks
back from the newest step; a step directory that cannot be read is skipped with a warning and
renamed `<step>.corrupt-<unix time>` (so a later save of that step can proceed). A run killed
mid-write leaves only an uncommitted temporary directory, which Orbax ignores and cleans up.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import grain
import jax
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies

log = logging.getLogger(__name__)


class Checkpointer:
  def __init__(self, workdir: str, keep: int = 3, keep_best: int = 1,
               best_metric: str | None = None, async_save: bool = True):
    keep_policies = [policies.LatestN(keep)]
    if best_metric:
      keep_policies.append(policies.BestN(get_metric_fn=lambda m: m[best_metric], reverse=True,
                                          n=keep_best))
    options = ocp.CheckpointManagerOptions(
        preservation_policy=policies.AnyPreservationPolicy(keep_policies),
        enable_async_checkpointing=async_save, cleanup_tmp_directories=True)
    self.directory = os.path.join(os.path.abspath(workdir), "checkpoints")
    self.manager = ocp.CheckpointManager(self.directory, options=options)

  def save(self, step: int, state: Any, data_iterator: Any, config: dict,
           metrics: dict | None = None) -> None:
    args = ocp.args.Composite(state=ocp.args.StandardSave(state),
                              data=grain.checkpoint.CheckpointSave(data_iterator),
                              config=ocp.args.JsonSave(config))
    self.manager.save(step, args=args, metrics=metrics)

  def steps(self) -> list[int]:
    return sorted(self.manager.all_steps())

  def restore(self, step: int, abstract_state: Any, data_iterator: Any) -> tuple[Any, dict]:
    """(state, config) of `step`; the data iterator is restored in place."""
    args = ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state),
                              data=grain.checkpoint.CheckpointRestore(data_iterator),
                              config=ocp.args.JsonRestore())
    out = self.manager.restore(step, args=args)
    return out.state, out.config

  def read_config(self, step: int | None = None) -> tuple[int, dict]:
    """(step, config) of `step`, default the newest; FileNotFoundError if there is none."""
    steps = self.steps()
    if not steps or (step is not None and step not in steps):
      raise FileNotFoundError(f"checkpoint: no step {'' if step is None else step} in "
                              f"{self.directory} (steps: {steps})")
    step = steps[-1] if step is None else step
    out = self.manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
    return step, out.config

  def restore_params(self, step: int, abstract_params: Any) -> Any:
    """Only the params of `step` (no optimizer state, no data state), e.g. for inference."""
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    item = {"params": jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                                  sharding=device),
                                   abstract_params)}
    args = ocp.args.PyTreeRestore(item, ocp.checkpoint_utils.construct_restore_args(item),
                                  partial_restore=True)
    return self.manager.restore(step, args=ocp.args.Composite(state=args)).state["params"]

  def restore_latest(self, abstract_state: Any, data_iterator: Any
                     ) -> tuple[int, Any, dict] | None:
    """The newest readable step as (step, state, config), or None if there is none."""
    for step in reversed(self.steps()):
      try:
        state, config = self.restore(step, abstract_state, data_iterator)
        return step, state, config
      except Exception as e:  # noqa: BLE001 - any unreadable step is skipped, loudly
        message = (f"checkpoint step {step} in {self.directory} cannot be restored "
                   f"({type(e).__name__}: {str(e)[:200]}); trying an older one")
        log.warning(message)
        print(f"warning: {message}", flush=True)
        self._set_aside(step)
    return None

  def _set_aside(self, step: int) -> None:
    if jax.process_index() == 0:
      path = os.path.join(self.directory, str(step))
      if os.path.isdir(path):
        os.rename(path, f"{path}.corrupt-{int(time.time())}")
    self.manager.reload()

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()
