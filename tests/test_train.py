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

from conftest import CHEAP_CODEGEN, HANG_GUARD_S

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.path.expanduser(os.environ.get("DRS_VPT_JAX_CACHE", "~/.cache/drs_vpt_jax/xla"))
# A small synthetic run: one 56 x 70 view, 300 points, no evaluation, no FLOP count.
SMALL = ["--config.data.sources.synthetic.scenes.image_hw=(56, 70)",
         "--config.data.pipeline.image_hw=(56, 70)", "--config.data.pipeline.point_budget=300",
         "--config.eval.batches=0", "--config.train.log_every=1",
         "--config.train.count_flops=False"]


def _env(**extra):
  # Every run that is compared compiles with the same flags (conftest.CHEAP_CODEGEN).
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1",
             JAX_COMPILATION_CACHE_DIR=CACHE, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5",
             PYTHONPATH=ROOT, XLA_FLAGS=CHEAP_CODEGEN)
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
  steps, every, kill_at = 8, 2, 4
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
  from jax.sharding import PartitionSpec as P
  sys.path.insert(0, "tests")
  from small_train import hosts_batch, small_setup, summary
  from drs_vpt_jax import parallel, train
  from drs_vpt_jax.optim import OptimConfig, make_optimizer
  from drs_vpt_jax.utils.config import replace_nested
  # Both hosts' batches of the two-process run (4 each): the one-device reference of all three.
  rules = [(r"^trunk/pairs_.*kernel$", "fsdp"), (r"^dense_head/.*kernel$", "fsdp")]
  cfg, model_config, state, step = small_setup(batch_size=4, rules=rules)
  batch = hosts_batch(cfg, model_config, [0, 1])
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
  tx, _ = make_optimizer(replace_nested(OptimConfig(), cfg.optim), state["params"],
                         separate=[regex for regex, _ in rules])
  shard = train.state_shardings(state, tx, mesh, rules)  # Adam's moments sharded as their params
  sharded_params = sum(s.spec != P() for s in jax.tree.leaves(shard["params"]))
  sharded_moments = sum(s.spec != P() for s in jax.tree.leaves(shard["opt_state"]))
  with jax.set_mesh(mesh):
    s8, m8 = jax.jit(step, out_shardings=(shard, None))(jax.device_put(state, shard),
                                                         parallel.global_batch(batch, mesh))
  diff = max(float(np.abs(np.asarray(a) - np.asarray(b)).max() / (np.abs(np.asarray(a)).max() + 1e-12))
             for a, b in zip(jax.tree.leaves(s1["params"]), jax.tree.leaves(s8["params"])))
  print(json.dumps({"loss_1": float(m1["loss"]), "loss_8": float(m8["loss"]), "param_rel": diff,
                    "grad_1": float(m1["grad_norm"]), "grad_8": float(m8["grad_norm"]),
                    "sharded_params": int(sharded_params), "ok": bool(m1["update_ok"]),
                    "sharded_moments": int(sharded_moments),
                    "nan_ok": bool(m_nan["update_ok"]), "nan_grad": float(m_nan["grad_norm"]),
                    "nan_unchanged": unchanged, "nan_step": int(s_nan["step"]),
                    "one_device": summary(m1["loss"], m1["grad_norm"], s1["params"])}))
""")

MULTIPROCESS = textwrap.dedent("""
  import json, sys
  import jax
  from drs_vpt_jax import parallel
  # Joins the two processes (gloo; JAX_COORDINATOR_ADDRESS is set). The heartbeat timeout is
  # a hang guard: at jax's 100 s a CI run aborted both after 93 s (both "stopped sending
  # heartbeats", so early that a suspended machine or a wall-clock step is the likely cause).
  parallel.initialize(heartbeat_timeout_s=int(sys.argv[1]))
  sys.path.insert(0, "tests")
  from small_train import small_setup, two_process_step
  cfg, model_config, state, step = small_setup(batch_size=4)
  print(json.dumps(two_process_step(state, step, cfg, model_config)))
""")


def _last_json(out: str) -> dict:
  return json.loads(out.strip().splitlines()[-1])


def test_sharded_and_two_process_steps_equal_one_device_and_nan_guard():
  """Three properties from three processes, against one reference: the train step on one
  device over both hosts' batches. On an 8-device data x FSDP mesh it equals the reference;
  two processes of one device each (gloo), each reading its own data shard, equal it; the NaN
  guard skips a poisoned batch."""
  with socket.socket() as s:  # a free port for the coordinator
    s.bind(("127.0.0.1", 0))
    port = str(s.getsockname()[1])
  pair = [subprocess.Popen(
      [sys.executable, "-c", MULTIPROCESS, str(HANG_GUARD_S)], cwd=ROOT, stdout=subprocess.PIPE,
      stderr=subprocess.PIPE, text=True,
      env=_env(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
               JAX_PROCESS_ID=str(k))) for k in (0, 1)]
  runs = [p.communicate(timeout=HANG_GUARD_S) for p in pair]
  # Both processes' logs: the first to die names the cause, the other only its consequence.
  assert all(p.returncode == 0 for p in pair), "\n".join(
      f"process {k}, exit {p.returncode}:\n{err[-2000:]}"
      for k, (p, (_, err)) in enumerate(zip(pair, runs)))
  two = [_last_json(out) for out, _ in runs]
  # After the pair, so that the three do not compete for the cores.
  run = subprocess.run([sys.executable, "-c", SHARDED], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=HANG_GUARD_S)
  assert run.returncode == 0, run.stderr[-3000:]
  r = _last_json(run.stdout)
  assert r["sharded_params"] > 0 and r["sharded_moments"] == 2 * r["sharded_params"]
  # Sums over the batch and the FSDP gathers reorder float32 additions: 1e-5 relative.
  assert abs(r["loss_1"] - r["loss_8"]) <= 1e-5 * abs(r["loss_1"])
  assert abs(r["grad_1"] - r["grad_8"]) <= 1e-5 * abs(r["grad_1"])
  assert r["param_rel"] < 1e-5
  # The NaN guard on an injected NaN batch: the update is skipped, the state kept, the step counted.
  assert r["ok"] and not r["nan_ok"] and not np.isfinite(r["nan_grad"])
  assert r["nan_unchanged"] and r["nan_step"] == 1
  assert (two[0]["processes"], two[0]["devices"]) == (2, 2)
  # One SPMD program: both processes hold the same replicated result.
  assert two[0]["loss"] == two[1]["loss"] and two[0]["params"] == two[1]["params"]
  # Against one device: the batch mean and gloo's all-reduce reorder float32 additions. A
  # process that read the other's shard, or a gradient missing the all-reduce, is far outside.
  # (The first step's learning rate is 0: the params check the state's round trip; a step
  # that moved them would not do: Adam's first update, lr * g / |g|, turns float32 rounding of
  # near-zero gradients into differences of lr.)
  one = r["one_device"]
  for key in ("loss", "grad_norm"):
    assert abs(two[0][key] - one[key]) <= 1e-5 * abs(one[key]), key
  assert two[0]["params"] == one["params"]
