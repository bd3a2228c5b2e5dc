"""The config-file entry points' --help: every field of the config with its value, exit 0."""

import importlib.util
import os
import subprocess
import sys

import pytest

from conftest import HANG_GUARD_S

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("module, field", [
    ("drs_vpt_jax.train", "--config.train.steps=1500"),
    ("drs_vpt_jax.evaluate", "--config.protocol.scan_frame=\"sensor\""),
    ("drs_vpt_jax.align.demo", "--config.align.num_iters=5"),
])
@pytest.mark.parametrize("where", ["root", "elsewhere"])
def test_help_lists_the_config_and_exits_0(module, field, where, tmp_path):
  """From the repository root, and from any other folder: a relative config that is not
  there is the project's (configs/), and the command says which file it used."""
  run = subprocess.run([sys.executable, "-m", module, "--help"],
                       cwd=ROOT if where == "root" else tmp_path, capture_output=True,
                       text=True, timeout=HANG_GUARD_S, env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert run.returncode == 0, run.stderr[-3000:]
  assert field in run.stdout and "Example:" in run.stdout and "--verbosity=0" in run.stdout
  assert ("using " + os.path.join(ROOT, "configs") in run.stderr) == (where == "elsewhere")


def test_help_with_a_missing_config_file_exits_2():
  run = subprocess.run([sys.executable, "-m", "drs_vpt_jax.train", "--config=nowhere.py", "-h"],
                       cwd=ROOT, capture_output=True, text=True, timeout=HANG_GUARD_S,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert run.returncode == 2 and "no config file nowhere.py" in run.stderr
  assert "nor in the project's" in run.stderr


def test_no_libtpu_noise_without_a_tpu():
  """With libtpu installed (this venv) and no TPU here, importing the package first keeps JAX
  off the TPU platform: none of libtpu's start-up warnings, the CPU as the device."""
  from drs_vpt_jax.utils import backends
  if importlib.util.find_spec("libtpu") is None or backends._has_tpu_device():
    pytest.skip("needs libtpu installed on a host without a TPU")
  env = {k: v for k, v in os.environ.items() if k != "JAX_PLATFORMS"}
  run = subprocess.run([sys.executable, "-c", "import drs_vpt_jax, jax, os; "
                        "print(jax.devices()[0].platform, os.environ['JAX_PLATFORMS'])"],
                       capture_output=True, text=True, timeout=HANG_GUARD_S, env=env)
  assert run.returncode == 0, run.stderr[-2000:]
  assert run.stdout.split() == ["cpu", "cpu"]
  assert "TPU_WORKER_HOSTNAMES" not in run.stderr and "INVALID_ARGUMENT" not in run.stderr
