"""Test set-up: CPU only, a persistent compile cache, and a float64 helper."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# TPU programs are compiled (not run) by several test workers at once: no libtpu lockfile.
os.environ.setdefault("ALLOW_MULTIPLE_LIBTPU_LOAD", "1")
os.environ.setdefault("TPU_SKIP_MDS_QUERY", "1")
# The tests check values and equalities, not speed: LLVM without its optimisation passes
# compiles the CPU programs in about half the time (a cold run of test_model, test_align_refine
# and test_registrar: 6:46 -> 5:08; warm 3:31 -> 3:38, benchmarks/RESULTS.md, "Test suite").
# Set before jax starts, for this process and every subprocess that inherits its environment.
CHEAP_CODEGEN = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if CHEAP_CODEGEN not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {CHEAP_CODEGEN}".strip()
# For a test whose time is running its programs (a training loop), not compiling them:
# `jax.jit(f, compiler_options=OPTIMISED_CODEGEN)` compiles with LLVM's defaults again.
OPTIMISED_CODEGEN = {"xla_backend_optimization_level": 3,
                     "xla_llvm_disable_expensive_passes": False}

# The persistent compile cache (DRS_VPT_JAX_CACHE moves it), in the environment before jax
# starts, so that the training runs and CLIs the tests start as subprocesses share it. Every
# program is cached, however fast it compiles: the tests compile some 4,000 programs under 0.5 s
# each (191 s of `make test-fast`'s 2 x 6.5 minutes, measured with jax's compile events), and
# loading them beats compiling them again: `make test-fast`, warm, 395 -> 319 s side by side;
# the first run after a change pays about a minute more to write them (benchmarks/RESULTS.md,
# "Test suite").
CACHE_DIR = os.path.expanduser(os.environ.get("DRS_VPT_JAX_CACHE", "~/.cache/drs_vpt_jax/xla"))
os.environ["JAX_COMPILATION_CACHE_DIR"] = CACHE_DIR
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"

import jax  # noqa: E402
import pytest  # noqa: E402


# The real frames (../shared/realdata beside the checkout; its README says what they are):
# CI has them, a user's clone may not, and the tests that read them then skip, naming the
# folder. DRS_VPT_JAX_REALDATA points elsewhere (a missing folder: those tests skip).
REALDATA = os.path.abspath(os.environ.get(
    "DRS_VPT_JAX_REALDATA", os.path.join(os.path.dirname(__file__), "..", "..", "shared",
                                         "realdata")))


def realdata(*parts: str) -> str:
  """The path of a shared real-data folder or file (it may be missing)."""
  return os.path.join(REALDATA, *parts)


def _missing(path: str) -> str:
  return (f"the shared real data is missing: {path} (../shared/realdata beside the checkout, "
          "or DRS_VPT_JAX_REALDATA; CI has it)")


def needs_realdata(*parts: str):
  """A skipif mark for tests that read `realdata(*parts)`."""
  path = realdata(*parts)
  return pytest.mark.skipif(not os.path.exists(path), reason=_missing(path))


def require_realdata(*parts: str) -> str:
  """`realdata(*parts)`, or skip the calling test (or fixture) naming what is missing."""
  path = realdata(*parts)
  if not os.path.exists(path):
    pytest.skip(_missing(path))
  return path


# The hang guard of every test that waits on a subprocess: an hour. The longest such wait
# (the killed-run test's first training run) takes about 1 minute on a quiet 2-core machine
# and about 3 at load 5; only a hang comes near an hour, and then the guard names what hung.
HANG_GUARD_S = 3600


def traced_as_training():
  """A one-device CPU mesh to trace a gradient under, as train.py traces its step: each
  `utils.platform.by_platform` then traces its CPU branch only (without a mesh, autodiff
  linearises every platform's branch: the tiny model's gradient traces in 17 s, not 8)."""
  from drs_vpt_jax import parallel
  return jax.set_mesh(parallel.make_mesh(devices=jax.devices()[:1]))


# The scan pose head's output of the tiny checkpoint: KITTI's Velodyne mount (x forward, z up;
# quaternion x, y, z, w of R_cam_velo) 0.27 m behind the camera, at scale 1. An untrained head
# points anywhere, and where it puts the KITTI sweep out of view `register` rightly refuses.
KITTI_MOUNT_QUAT = (0.5, -0.5, 0.5, 0.5)
KITTI_MOUNT_T = (0.0, -0.08, -0.27)


def _tiny_checkpoint(workdir: str) -> str:
  """A training workdir as train.py writes it (state, data iterator, config) holding the
  untrained tiny model of configs/mix.py:synthetic at 56 x 70, its scan pose head set to
  output the KITTI mount (KITTI_MOUNT_*)."""
  import json
  import sys

  import grain
  import jax.numpy as jnp

  from drs_vpt_jax import train
  from drs_vpt_jax.checkpoint import Checkpointer
  from drs_vpt_jax.models import drs_vpt
  from drs_vpt_jax.optim import OptimConfig, make_optimizer
  from drs_vpt_jax.utils.config import replace_nested
  sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "configs"))
  import mix
  cfg = mix.get_config("synthetic")
  cfg.data.sources.synthetic.scenes.image_hw = (56, 70)
  cfg.data.pipeline.image_hw = (56, 70)
  model_config = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  params = drs_vpt.init_params(model_config, jax.random.key(0))["params"]
  head = params["scan_pose_head"]
  for name, bias in (("fc_rot", KITTI_MOUNT_QUAT), ("fc_t", KITTI_MOUNT_T)):
    head[name] = {"kernel": jnp.zeros_like(head[name]["kernel"]), "bias": jnp.asarray(bias)}
  params["scale_head"]["output_proj"]["bias"] = jnp.zeros((1,))
  tx, _ = make_optimizer(replace_nested(OptimConfig(), cfg.optim), params)
  state = train.make_state(params, tx, jax.random.key(1)) | {"step": jnp.ones((), jnp.int32)}
  ckpt = Checkpointer(workdir, async_save=False)
  ckpt.save(1, state, iter(grain.MapDataset.range(4).to_iter_dataset()),
            json.loads(cfg.to_json()))
  ckpt.close()
  return workdir


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> str:
  return _tiny_checkpoint(str(tmp_path_factory.mktemp("tiny_checkpoint")))


# Minutes each: the training subprocesses and the TPU ahead-of-time compile; then the in-process
# tests that compile the whole tiny model's gradient or train it (20-70 s each on 2 cores).
# `make test-fast` leaves them out (-m "not slow"); they run first in `make test`, so that with
# `--dist worksteal` one worker starts them while the other takes everything else.
SLOW = ("tests/test_train.py", "tests/test_aot.py",
        "tests/test_learning.py",
        "tests/test_model.py::test_every_trainable_param_gets_a_gradient",
        "tests/test_model.py::test_jit_same_bucket_does_not_recompile",
        "tests/test_trunk.py::test_remat_policies_give_the_same_gradient",
        "tests/test_ptv3.py::test_remat_and_1088_variants_run",
        "tests/test_align_refine.py::test_gradients_through_unrolled_coarse_to_fine_refinement",
        "tests/test_evaluate.py")


def pytest_configure(config):
  config.addinivalue_line("markers", "slow: a training subprocess, a TPU compile or a whole-model "
                                     "gradient (tens of seconds to minutes)")


def pytest_collection_modifyitems(items):
  """Mark the SLOW tests and run them first."""
  for item in items:
    if item.nodeid.startswith(SLOW):
      item.add_marker(pytest.mark.slow)
  items.sort(key=lambda item: not item.nodeid.startswith(SLOW))
