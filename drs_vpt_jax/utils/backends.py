"""No libtpu start-up noise on a machine without a TPU.

An environment with `jax[tpu]` (this project's test venv has it, for the ahead-of-time TPU
compiles) initialises libtpu on the first JAX call, which on a host without a TPU prints
TPU_WORKER_HOSTNAMES warnings and an INVALID_ARGUMENT line before falling back to the CPU.
`skip_absent_tpu()` runs when the package is imported: if JAX_PLATFORMS is unset, libtpu is
installed and the host has no TPU device (/dev/accel*, /dev/vfio/<n>), it sets JAX_PLATFORMS to
the platforms that are there ("cuda,cpu" with a CUDA plugin installed, else "cpu"). Compiling
for a TPU topology (drs_vpt_jax.aot) needs no TPU platform and is unaffected.
"""

import glob
import importlib.util
import os


def _has_tpu_device() -> bool:
  return bool(glob.glob("/dev/accel*") or [p for p in glob.glob("/dev/vfio/*")
                                           if os.path.basename(p).isdigit()])


def _has_cuda_plugin() -> bool:
  return any(importlib.util.find_spec(name) is not None
             for name in ("jax_cuda13_plugin", "jax_cuda12_plugin"))


def skip_absent_tpu() -> None:
  if "JAX_PLATFORMS" in os.environ or importlib.util.find_spec("libtpu") is None:
    return
  if not _has_tpu_device():
    os.environ["JAX_PLATFORMS"] = "cuda,cpu" if _has_cuda_plugin() else "cpu"
