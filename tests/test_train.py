"""Training: the NaN guard, sharded steps equal to one device, and exact resume after SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.path.expanduser(os.environ.get("DRS_VPT_JAX_CACHE", "~/.cache/drs_vpt_jax/xla"))
# A small synthetic run: one 56 x 70 view, 300 points, no evaluation.
SMALL = ["--config.data.sources.synthetic.scenes.image_hw=(56, 70)",
         "--config.data.pipeline.image_hw=(56, 70)", "--config.data.pipeline.point_budget=300",
         "--config.eval.batches=0", "--config.train.log_every=1"]


def _env(**extra):
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1",
             JAX_COMPILATION_CACHE_DIR=CACHE, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5",
             PYTHONPATH=ROOT)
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


def _losses(workdir):
  rows = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
  return {r["step"]: r["loss"] for r in rows if "loss" in r}


def _committed(workdir):
  ckpt = os.path.join(workdir, "checkpoints")
  return sorted(int(d) for d in os.listdir(ckpt) if d.isdigit()) if os.path.isdir(ckpt) else []


def test_killed_run_resumes_and_matches_an_uninterrupted_one(tmp_path):
  steps, every = 16, 4
  straight = _train(tmp_path / "a", steps, every)
  out_a, _ = straight.communicate(timeout=900)
  assert straight.returncode == 0, out_a[-3000:]
  # The same run, SIGKILLed mid-training once a checkpoint has been committed.
  victim = _train(tmp_path / "b", steps, every)
  for line in victim.stdout:
    if line.startswith("step") and _committed(tmp_path / "b"):
      os.kill(victim.pid, signal.SIGKILL)
      break
  victim.wait(timeout=120)
  assert victim.returncode == -signal.SIGKILL
  last = _committed(tmp_path / "b")[-1]
  assert last < steps
  resumed = _train(tmp_path / "b", steps, every)
  out_b, _ = resumed.communicate(timeout=900)
  assert resumed.returncode == 0, out_b[-3000:]
  assert f"resumed from step {last}" in out_b
  a, b = _params(tmp_path / "a", steps), _params(tmp_path / "b", steps)
  import jax
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # bit-identical on CPU
  la, lb = _losses(tmp_path / "a"), _losses(tmp_path / "b")
  assert all(la[s] == lb[s] for s in range(last + 1, steps + 1))  # the same batches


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
  os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=8"
  import jax, jax.numpy as jnp, numpy as np
  from jax.sharding import NamedSharding, PartitionSpec as P
  sys.path.insert(0, "configs")
  import mix
  from drs_vpt_jax import losses, parallel, train
  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.optim import OptimConfig, make_optimizer
  from drs_vpt_jax.utils.config import replace_nested
  cfg = mix.get_config("synthetic")
  cfg.data.sources.synthetic.scenes.image_hw = (56, 70)
  cfg.data.pipeline.image_hw = (56, 70)
  cfg.data.pipeline.point_budget = 300
  cfg.data.pipeline.batch_size = 8
  mc = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  data, _ = train.build_pipelines(cfg, mc)
  batch = next(iter(data))
  params = drs_vpt.init_params(mc, jax.random.key(0))["params"]
  tx, sched = make_optimizer(replace_nested(OptimConfig(), cfg.optim), params)
  state = {"step": jnp.zeros((), jnp.int32), "params": params, "opt_state": tx.init(params),
           "rng": jax.random.key_data(jax.random.key(1))}
  step = train.make_train_step(drs_vpt.DRSVPT(mc), tx, sched["default"], losses.LossConfig())
  one = jax.device_put((state, jax.tree.map(jnp.asarray, batch)), jax.devices()[0])
  s1, m1 = jax.jit(step)(*one)
  mesh = parallel.make_mesh(data=4, fsdp=2)
  rules = [(r"^trunk/pairs_.*kernel$", "fsdp"), (r"^dense_head/.*kernel$", "fsdp")]
  shard = {"step": NamedSharding(mesh, P()), "rng": NamedSharding(mesh, P()),
           "params": parallel.param_sharding(params, mesh, rules),
           "opt_state": jax.tree.map(lambda _: NamedSharding(mesh, P()), state["opt_state"])}
  sharded_params = sum(s.spec != P() for s in jax.tree.leaves(shard["params"]))
  s8, m8 = jax.jit(step, out_shardings=(shard, None))(jax.device_put(state, shard),
                                                       parallel.global_batch(batch, mesh))
  diff = max(float(np.abs(np.asarray(a) - np.asarray(b)).max() / (np.abs(np.asarray(a)).max() + 1e-12))
             for a, b in zip(jax.tree.leaves(s1["params"]), jax.tree.leaves(s8["params"])))
  print(json.dumps({"loss_1": float(m1["loss"]), "loss_8": float(m8["loss"]), "param_rel": diff,
                    "sharded_params": int(sharded_params)}))
""")


def test_sharded_step_equals_one_device():
  run = subprocess.run([sys.executable, "-c", SHARDED], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=900)
  assert run.returncode == 0, run.stderr[-3000:]
  r = json.loads(run.stdout.strip().splitlines()[-1])
  assert r["sharded_params"] > 0
  # Sums over the batch and the FSDP gathers reorder float32 additions: 1e-5 relative.
  assert abs(r["loss_1"] - r["loss_8"]) <= 1e-5 * abs(r["loss_1"])
  assert r["param_rel"] < 1e-5


def test_nan_batch_is_skipped():
  import jax
  import jax.numpy as jnp
  sys.path.insert(0, os.path.join(ROOT, "configs"))
  import mix
  from drs_vpt_jax import losses, train
  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.optim import OptimConfig, make_optimizer
  from drs_vpt_jax.utils.config import replace_nested
  cfg = mix.get_config("synthetic")
  cfg.data.sources.synthetic.scenes.image_hw = (56, 70)
  cfg.data.pipeline.image_hw = (56, 70)
  cfg.data.pipeline.point_budget = 300
  mc = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  data, _ = train.build_pipelines(cfg, mc)
  batch = jax.tree.map(jnp.asarray, next(iter(data)))
  params = drs_vpt.init_params(mc, jax.random.key(0))["params"]
  tx, sched = make_optimizer(replace_nested(OptimConfig(), cfg.optim), params)
  state = {"step": jnp.zeros((), jnp.int32), "params": params, "opt_state": tx.init(params),
           "rng": jax.random.key_data(jax.random.key(1))}
  step = jax.jit(train.make_train_step(drs_vpt.DRSVPT(mc), tx, sched["default"],
                                       losses.LossConfig()))
  poisoned = dict(batch, intrinsics=batch["intrinsics"].at[0, 0, 0, 0].set(jnp.nan))
  new, metrics = step(state, poisoned)
  assert not bool(metrics["update_ok"]) and not np.isfinite(float(metrics["grad_norm"]))
  for x, y in zip(jax.tree.leaves(new["params"]), jax.tree.leaves(state["params"])):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert int(new["step"]) == 1
  good, metrics = step(state, batch)
  assert bool(metrics["update_ok"])
