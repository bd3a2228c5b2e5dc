"""Training: exact resume after SIGKILL, the console, corrupt checkpoints, sharded and 2-process
steps equal to one device, the NaN guard."""

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from conftest import HANG_GUARD_S

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.path.expanduser(os.environ.get("DRS_VPT_JAX_CACHE", "~/.cache/drs_vpt_jax/xla"))
# A small synthetic run: one 56 x 70 view, 300 points, no evaluation, no FLOP count.
SMALL = ["--config.data.sources.synthetic.scenes.image_hw=(56, 70)",
         "--config.data.pipeline.image_hw=(56, 70)", "--config.data.pipeline.point_budget=300",
         "--config.eval.batches=0", "--config.train.log_every=1",
         "--config.train.count_flops=False"]


def _env(**extra):
  # The training subprocesses test equalities, not speed: LLVM's cheaper codegen without its
  # expensive passes compiles their steps in half the time (every run that is compared uses the
  # same flags).
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1",
             JAX_COMPILATION_CACHE_DIR=CACHE, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5",
             PYTHONPATH=ROOT, XLA_FLAGS="--xla_backend_optimization_level=0 "
                                        "--xla_llvm_disable_expensive_passes=true")
  return env | extra


def _train(workdir, steps, every, extra=()):
  cmd = [sys.executable, "-m", "drs_vpt_jax.train", "--config", "configs/mix.py:synthetic",
         "--workdir", str(workdir), f"--config.train.steps={steps}",
         f"--config.train.checkpoint_every={every}", *SMALL, *extra]
  return subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)


def _params(workdir, step):
  import orbax.checkpoint as ocp
  path = os.path.join(workdir, "checkpoints", str(step), "state")
  return ocp.StandardCheckpointer().restore(path)["params"]


def _losses(workdir, after: int = 0):
  """{step: loss} of the metrics.jsonl rows after the first `after` loss rows."""
  rows = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
  return {r["step"]: r["loss"] for r in [r for r in rows if "loss" in r][after:]}


def _committed(workdir):
  ckpt = os.path.join(workdir, "checkpoints")
  return sorted(int(d) for d in os.listdir(ckpt) if d.isdigit()) if os.path.isdir(ckpt) else []


def _check_console(out: str, steps: int) -> None:
  """What a user watching the run reads: what is being compiled, step/total with an ETA on
  every progress line, and no INFO lines of absl-logging libraries (Orbax)."""
  lines = out.splitlines()
  assert any(line.startswith("compiling the train step: tiny preset") for line in lines), out
  progress = [line for line in lines if line.startswith("step ")]
  assert progress and all(f"/{steps} " in line and " ETA " in line for line in progress), progress
  assert not [line for line in lines if re.match(r"I\d{4} ", line)], "INFO lines printed"


def test_killed_run_resumes_and_retraces_the_uninterrupted_run(tmp_path):
  """A run SIGKILLed mid-training resumes from its latest committed checkpoint and retraces the
  uninterrupted run bit for bit. The reference is the victim's own trajectory before the kill:
  its later checkpoints are set aside, so that the resumed run starts from the first one and
  recomputes them. Two training processes; the victim's console is checked as a user reads it."""
  steps, every, kill_at = 10, 2, 6
  victim = _train(tmp_path, steps, every, ["--config.train.keep=10"])
  printed = []
  for line in victim.stdout:
    printed.append(line)
    if line.startswith("step") and kill_at in _committed(tmp_path):
      os.kill(victim.pid, signal.SIGKILL)
      break
  victim.wait(timeout=HANG_GUARD_S)
  assert victim.returncode == -signal.SIGKILL, "".join(printed)[-3000:]
  _check_console("".join(printed), steps)
  first, *later = _committed(tmp_path)
  assert later and later[-1] < steps
  reference = {step: _params(tmp_path, step) for step in later}
  victim_losses = _losses(tmp_path)
  for step in later:
    shutil.move(tmp_path / "checkpoints" / str(step), tmp_path / f"reference_{step}")
  resumed = _train(tmp_path, steps, every, ["--config.train.keep=10"])
  out, _ = resumed.communicate(timeout=HANG_GUARD_S)
  assert resumed.returncode == 0, out[-3000:]
  assert f"resumed from step {first}" in out and steps in _committed(tmp_path)
  import jax
  for step, want in reference.items():
    for x, y in zip(jax.tree.leaves(_params(tmp_path, step)), jax.tree.leaves(want)):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # bit-identical on CPU
  resumed_losses = _losses(tmp_path, after=len(victim_losses))
  retraced = range(first + 1, max(victim_losses) + 1)
  assert all(resumed_losses[s] == victim_losses[s] for s in retraced)  # the same batches


def test_corrupt_newest_checkpoint_is_skipped_and_set_aside(tmp_path, capsys):
  import grain
  import jax.numpy as jnp
  from drs_vpt_jax.checkpoint import Checkpointer
  data = lambda: iter(grain.MapDataset.range(100).to_iter_dataset())
  ckpt = Checkpointer(str(tmp_path), keep=3)
  it = data()
  for step in (1, 2):
    next(it)
    ckpt.save(step, {"w": jnp.full(3, float(step))}, it, {"step": step})
  ckpt.close()
  for root, _, files in os.walk(tmp_path / "checkpoints" / "2" / "state"):
    for f in files:
      open(os.path.join(root, f), "wb").write(b"garbage")
  fresh = data()
  step, state, config = Checkpointer(str(tmp_path)).restore_latest(
      {"w": jnp.zeros(3)}, fresh)
  assert step == 1 and config == {"step": 1} and float(state["w"][0]) == 1.0
  assert next(fresh) == 1  # the iterator continues after the one element consumed by step 1
  assert "cannot be restored" in capsys.readouterr().out
  assert any(d.startswith("2.corrupt-") for d in os.listdir(tmp_path / "checkpoints"))


SHARDED = textwrap.dedent("""
  import os, json, sys
  os.environ["XLA_FLAGS"] += " --xla_force_host_platform_device_count=8"
  import jax, jax.numpy as jnp, numpy as np
  from jax.sharding import NamedSharding, PartitionSpec as P
  sys.path.insert(0, "tests")
  from small_train import small_setup
  from drs_vpt_jax import parallel, train
  from drs_vpt_jax.optim import OptimConfig, make_optimizer
  from drs_vpt_jax.utils.config import replace_nested
  cfg, _, batch, state, step = small_setup(batch_size=8)
  one_step = jax.jit(step)
  one = jax.device_put((state, jax.tree.map(jnp.asarray, batch)), jax.devices()[0])
  with jax.set_mesh(parallel.make_mesh(devices=jax.devices()[:1])):  # traced as train.py does
    s1, m1 = one_step(*one)
  # The NaN guard, on the same compiled step: a poisoned batch must leave the state alone.
  poisoned = dict(one[1], intrinsics=one[1]["intrinsics"].at[0, 0, 0, 0].set(jnp.nan))
  with jax.set_mesh(parallel.make_mesh(devices=jax.devices()[:1])):
    s_nan, m_nan = one_step(one[0], poisoned)
  unchanged = all(bool(jnp.array_equal(a, b)) for a, b in
                  zip(jax.tree.leaves(s_nan["params"]), jax.tree.leaves(state["params"])))
  mesh = parallel.make_mesh(data=4, fsdp=2)
  rules = [(r"^trunk/pairs_.*kernel$", "fsdp"), (r"^dense_head/.*kernel$", "fsdp")]
  tx, _ = make_optimizer(replace_nested(OptimConfig(), cfg.optim), state["params"])
  shard = train.state_shardings(state, tx, mesh, rules)  # Adam's moments sharded as their params
  sharded_params = sum(s.spec != P() for s in jax.tree.leaves(shard["params"]))
  sharded_moments = sum(s.spec != P() for s in jax.tree.leaves(shard["opt_state"]))
  with jax.set_mesh(mesh):
    s8, m8 = jax.jit(step, out_shardings=(shard, None))(jax.device_put(state, shard),
                                                         parallel.global_batch(batch, mesh))
  diff = max(float(np.abs(np.asarray(a) - np.asarray(b)).max() / (np.abs(np.asarray(a)).max() + 1e-12))
             for a, b in zip(jax.tree.leaves(s1["params"]), jax.tree.leaves(s8["params"])))
  print(json.dumps({"loss_1": float(m1["loss"]), "loss_8": float(m8["loss"]), "param_rel": diff,
                    "sharded_params": int(sharded_params), "ok": bool(m1["update_ok"]),
                    "sharded_moments": int(sharded_moments),
                    "nan_ok": bool(m_nan["update_ok"]), "nan_grad": float(m_nan["grad_norm"]),
                    "nan_unchanged": unchanged, "nan_step": int(s_nan["step"])}))
""")


def test_sharded_step_equals_one_device_and_nan_guard():
  # One subprocess (one compile of each step) for both: 8 fake devices.
  run = subprocess.run([sys.executable, "-c", SHARDED], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=HANG_GUARD_S)
  assert run.returncode == 0, run.stderr[-3000:]
  r = json.loads(run.stdout.strip().splitlines()[-1])
  assert r["sharded_params"] > 0 and r["sharded_moments"] == 2 * r["sharded_params"]
  # Sums over the batch and the FSDP gathers reorder float32 additions: 1e-5 relative.
  assert abs(r["loss_1"] - r["loss_8"]) <= 1e-5 * abs(r["loss_1"])
  assert r["param_rel"] < 1e-5
  # The NaN guard on an injected NaN batch: the update is skipped, the state kept, the step counted.
  assert r["ok"] and not r["nan_ok"] and not np.isfinite(r["nan_grad"])
  assert r["nan_unchanged"] and r["nan_step"] == 1


MULTIPROCESS = textwrap.dedent("""
  import os, json, sys
  if sys.argv[1] == "one":  # one process holding both devices
    os.environ["XLA_FLAGS"] += " --xla_force_host_platform_device_count=2"
  import jax, jax.numpy as jnp, numpy as np
  from jax.sharding import NamedSharding, PartitionSpec as P
  from drs_vpt_jax import parallel
  parallel.initialize()  # joins the two processes (gloo) when JAX_COORDINATOR_ADDRESS is set
  sys.path.insert(0, "tests")
  from small_train import small_batch, small_setup
  cfg, model_config, _, state, step = small_setup(batch_size=1)
  # The global batch: the first sample of each of two hosts' data shards. Two processes
  # read their own shard; one process reads both.
  shards = [jax.process_index()] if jax.process_count() == 2 else [0, 1]
  halves = [small_batch(cfg, model_config, k, 2) for k in shards]
  batch = jax.tree.map(lambda *x: np.concatenate(x), *halves)
  mesh = parallel.make_mesh(data=2)
  parallel.barrier("batch_ready")
  replicated = NamedSharding(mesh, P())
  with jax.set_mesh(mesh):  # traced as train.py does
    new, metrics = jax.jit(step, out_shardings=(replicated, replicated))(
        jax.device_put(state, replicated), parallel.global_batch(batch, mesh))
  leaves = [np.asarray(x.addressable_data(0)) for x in jax.tree.leaves(new["params"])]
  print(json.dumps({"processes": jax.process_count(), "devices": jax.device_count(),
                    "loss": float(metrics["loss"].addressable_data(0)),
                    "params": [float(np.abs(x).sum()) for x in leaves]}))
""")


def test_two_processes_equal_one_process_with_two_devices():
  run = lambda mode, **env: subprocess.Popen(
      [sys.executable, "-c", MULTIPROCESS, mode], cwd=ROOT, env=_env(**env),
      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  with socket.socket() as s:  # a free port for the coordinator
    s.bind(("127.0.0.1", 0))
    port = str(s.getsockname()[1])
  procs = [run("two", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
               JAX_PROCESS_ID=str(k)) for k in (0, 1)]
  results = []
  for p in procs + [None]:
    p = p or run("one")  # after the pair, so that the three do not compete for the cores
    out, err = p.communicate(timeout=HANG_GUARD_S)
    assert p.returncode == 0, err[-3000:]
    results.append(json.loads(out.strip().splitlines()[-1]))
  two_0, two_1, one = results
  assert (two_0["processes"], one["processes"], two_0["devices"], one["devices"]) == (2, 1, 2, 2)
  # The same program over the same 2-device mesh; gloo's all-reduce of two addends is exact.
  assert two_0["loss"] == two_1["loss"] == one["loss"]
  assert two_0["params"] == two_1["params"] == one["params"]
