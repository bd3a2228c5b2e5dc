"""Training: exact resume after SIGKILL, the console, corrupt checkpoints, a two-process data x
FSDP step equal to one device, the NaN guard."""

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
# tests/small_config.py's run: no evaluation, no FLOP count, no head refit.
SMALL = ["--config.eval.batches=0", "--config.train.log_every=1",
         "--config.train.count_flops=False", "--config.train.head_refit.examples=0"]


def _env(**extra):
  # Every run that is compared compiles with the same flags (conftest.CHEAP_CODEGEN); the
  # compile cache comes with os.environ (conftest).
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1", PYTHONPATH=ROOT,
             XLA_FLAGS=CHEAP_CODEGEN)
  return env | extra


def _train(workdir, steps, every, extra=()):
  cmd = [sys.executable, "-m", "drs_vpt_jax.train", "--config", "tests/small_config.py",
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
  recomputes them, then refits the scan-pose head (train.head_refit). Two training processes;
  the victim's console is checked as a user reads it. A third continues the run under
  `train.time_limit_s`."""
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
  # The resumed run ends with a head refit: only the scan-pose head changes, and the step
  # counter moves on by the refit's steps.
  refit = ["--config.train.head_refit.examples=4", "--config.train.head_refit.steps=3",
           "--config.train.head_refit.batch=2"]
  resumed = _train(tmp_path, steps, every, ["--config.train.keep=10", *refit])
  out, _ = resumed.communicate(timeout=HANG_GUARD_S)
  assert resumed.returncode == 0, out[-3000:]
  assert f"resumed from step {first}" in out and "head refit: loss" in out, out[-3000:]
  assert steps in _committed(tmp_path) and _committed(tmp_path)[-1] == steps + 3
  import jax
  for step, want in reference.items():
    for x, y in zip(jax.tree.leaves(_params(tmp_path, step)), jax.tree.leaves(want)):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # bit-identical on CPU
  resumed_losses = _losses(tmp_path, after=len(victim_losses))
  retraced = range(first + 1, max(victim_losses) + 1)
  assert all(resumed_losses[s] == victim_losses[s] for s in retraced)  # the same batches
  before, after = _params(tmp_path, steps), _params(tmp_path, steps + 3)
  changed = {k for k in before if not all(np.array_equal(x, y) for x, y in zip(
      jax.tree.leaves(before[k]), jax.tree.leaves(after[k])))}
  assert changed == {"scan_pose_head"}, changed
  # Rerun for more steps with a time limit of 0: one step, then it ends as if at its last
  # (logged and saved), and exits 0.
  limited = _train(tmp_path, steps + 6, every, ["--config.train.keep=10",
                                                 "--config.train.time_limit_s=0"])
  out, _ = limited.communicate(timeout=HANG_GUARD_S)
  assert limited.returncode == 0, out[-3000:]
  assert f"train.time_limit_s=0 reached at step {steps + 4}: stopping" in out, out[-3000:]
  assert _committed(tmp_path)[-1] == steps + 4 and max(_losses(tmp_path)) == steps + 4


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


MULTIPROCESS = textwrap.dedent("""
  import json, os, sys
  os.environ["XLA_FLAGS"] += " --xla_force_host_platform_device_count=4"
  from drs_vpt_jax import parallel
  # Joins the two processes (gloo; JAX_COORDINATOR_ADDRESS is set). The heartbeat timeout is
  # a hang guard: at jax's 100 s a CI run aborted both after 93 s (both "stopped sending
  # heartbeats", so early that a suspended machine or a wall-clock step is the likely cause).
  parallel.initialize(heartbeat_timeout_s=int(sys.argv[1]))
  sys.path.insert(0, "tests")
  import small_train
  print(json.dumps(small_train.run()))
""")


def _last_json(out: str) -> dict:
  return json.loads(out.strip().splitlines()[-1])


def test_two_processes_with_fsdp_equal_one_device_and_nan_guard(tmp_path):
  """The train step of train.py on a data=4 x fsdp=2 mesh over two processes of four devices
  each (gloo), each process reading its own data shard, equals the step on one device over
  both hosts' batches; the NaN guard skips a poisoned batch (tests/small_train.py). Two
  processes: the first computes the reference while the second compiles."""
  with socket.socket() as s:  # a free port for the coordinator
    s.bind(("127.0.0.1", 0))
    port = str(s.getsockname()[1])
  # Output to files, not pipes: a process blocked on a full pipe stalls the other at a barrier.
  log = lambda k, stream: tmp_path / f"process_{k}.{stream}"
  pair = []
  for k in (0, 1):
    with open(log(k, "out"), "w") as out, open(log(k, "err"), "w") as err:
      pair.append(subprocess.Popen(
          [sys.executable, "-c", MULTIPROCESS, str(HANG_GUARD_S)], cwd=ROOT, stdout=out,
          stderr=err, env=_env(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                               JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(k))))
  for p in pair:
    p.wait(timeout=HANG_GUARD_S)
  runs = [(log(k, "out").read_text(), log(k, "err").read_text()) for k in (0, 1)]
  # Both processes' logs: the first to die names the cause, the other only its consequence.
  assert all(p.returncode == 0 for p in pair), "\n".join(
      f"process {k}, exit {p.returncode}:\n{err[-2000:]}"
      for k, (p, (_, err)) in enumerate(zip(pair, runs)))
  two = [_last_json(out) for out, _ in runs]
  assert (two[0]["processes"], two[0]["devices"]) == (2, 8)
  # One SPMD program: both processes hold the same result.
  assert all(two[0][k] == two[1][k] for k in ("loss", "grad_norm", "sums"))
  # Adam's moments are sharded as their params.
  assert two[0]["sharded_params"] > 0
  assert two[0]["sharded_moments"] == 2 * two[0]["sharded_params"]
  # Against one device: the batch mean, the FSDP gathers and gloo's all-reduce reorder float32
  # additions (1e-5 relative). A process that read the other's shard, or a gradient missing
  # a reduction, is far outside. The first step's learning rate is 0: the params check the
  # state's round trip exactly, Adam's moments ((1 - b1) g, (1 - b2) g^2) each leaf's gradient.
  one = two[0]["reference"]
  for key in ("loss", "grad_norm"):
    assert abs(two[0][key] - one[key]) <= 1e-5 * abs(one[key]), key
  assert two[0]["params_equal"] and two[0]["moments_rel"] < 1e-4, two[0]["moments_rel"]
  # The NaN guard on an injected NaN batch: the update is skipped, the state kept, the step counted.
  assert one["ok"] and not one["nan_ok"] and not np.isfinite(one["nan_grad"])
  assert one["nan_unchanged"] and one["nan_step"] == 1


def _events(path: str) -> list:
  """The Event protos of a TensorBoard event file (TFRecord framing: length, CRC, data, CRC),
  read here because tensorboardX only writes them and tensorboard is not a dependency."""
  import struct
  from tensorboardX.proto import event_pb2
  data, events, at = open(path, "rb").read(), [], 0
  while at < len(data):
    (length,) = struct.unpack("<Q", data[at:at + 8])
    events.append(event_pb2.Event.FromString(data[at + 12:at + 12 + length]))
    at += 12 + length + 4
  return events


def test_metric_writer_writes_jsonl_and_tensorboard_events(tmp_path):
  from drs_vpt_jax import train
  torch_before = sys.modules.get("torch")
  writer = train.MetricWriter(str(tmp_path))
  assert writer.tb is not None and sys.modules.get("torch") is torch_before
  writer.write(3, {"loss": 1.5, "grad_norm": 0.25})
  writer.close()
  assert json.loads(open(tmp_path / "metrics.jsonl").read()) == {
      "step": 3, "loss": 1.5, "grad_norm": 0.25}
  [path] = os.listdir(tmp_path / "tb")
  scalars = {(v.tag, e.step): v.simple_value for e in _events(str(tmp_path / "tb" / path))
             for v in e.summary.value}
  assert scalars == {("loss", 3): 1.5, ("grad_norm", 3): 0.25}
